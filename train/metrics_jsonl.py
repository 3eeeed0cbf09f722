"""The ``RUN/metrics.jsonl`` format: writing it (:class:`MetricsLog`) and reading it
(:func:`read_metrics`).

The file holds one JSON object per line, every value the loop logs: training records
``{"kind": "train", "step", "loss", <loss terms>, "s_x", "s_q", "lr", "position_error",
"orientation_error", "images_per_s", "time"}`` and validation records ``{"kind": "val",
"step", "score", "scene_accuracy", "scenes": {"dataset/scene": {...medians...}}}``. Each line
is flushed when written, so a killed run leaves a readable log; a resumed run first drops the
lines after the checkpoint's step so the file reads as one uninterrupted run. Every line is
strict JSON: a value that is not finite is written as ``null``. Under
``data.on_error="skip"`` training records also hold ``skipped`` (samples skipped so far) and
each step that skipped samples adds ``{"kind": "skipped", "step", "shards": {shard: n},
"total", "last"}`` (rank 0's stream). A run that fits its scene temperature at the end
(``train.fit_temperature``) adds one ``{"kind": "temperature", "step", "stage", "checkpoint"
("last.pt" or "best.pt"), "scene_temperature", "held_out" (frames fitted on)}`` per final
checkpoint.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, TextIO

from msapr.storage import atomic


class MetricsLog:
    """Append-only JSON-lines log, one flushed line per record."""

    def __init__(self, path: Path, *, resume_step: int | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume_step is None:
            atomic.write_text(self.path, "")
        else:
            self._truncate_after(resume_step)
        self._file: TextIO = open(self.path, "a", encoding="utf-8")

    def _truncate_after(self, step: int) -> None:
        """Keep the records up to ``step`` (a killed run may have logged beyond its checkpoint
        and may have left a half-written last line)."""
        kept = []
        if self.path.exists():
            for line in self.path.read_text(encoding="utf-8").splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(record, dict) and record.get("step", math.inf) <= step:
                    kept.append(line)
        atomic.write_text(self.path, "".join(f"{line}\n" for line in kept))

    def write(self, record: dict[str, Any]) -> None:
        """Append ``record`` as one line of strict JSON (a non-finite value, which Python
        would write as ``NaN``, becomes ``null``)."""
        try:
            self._file.write(json.dumps(atomic.json_safe(record), allow_nan=False) + "\n")
            self._file.flush()
        except OSError as e:
            full = atomic.disk_full(e, self.path, intact=f"the records before this one in "
                                    f"{self.path.name} are intact")
            if full is None:
                raise
            raise full from None

    def close(self) -> None:
        self._file.close()


def read_metrics(path: Path, kind: str | None = None) -> list[dict[str, Any]]:
    """The records of a ``metrics.jsonl`` (optionally only one ``kind``)."""
    out = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if line.strip():
            record = json.loads(line)
            if kind is None or record.get("kind") == kind:
                out.append(record)
    return out
