"""What a run reports while it trains: ``RUN/metrics.jsonl`` and a progress display.

``metrics.jsonl`` holds one JSON object per line, every value the loop logs: training records
``{"kind": "train", "step", "loss", <loss terms>, "s_x", "s_q", "lr", "position_error",
"orientation_error", "images_per_s", "time"}`` and validation records ``{"kind": "val",
"step", "score", "scene_accuracy", "scenes": {"dataset/scene": {...medians...}}}``. Each line
is flushed when written, so a killed run leaves a readable log; a resumed run first drops the
lines after the checkpoint's step so the file reads as one uninterrupted run. Every line is
strict JSON: a value that is not finite is written as ``null``. Under
``data.on_error="skip"`` training records also hold ``skipped`` (samples skipped so far) and
each step that skipped samples adds ``{"kind": "skipped", "step", "shards": {shard: n},
"total", "last"}`` (rank 0's stream).

The display is :class:`msapr.console.Progress`: a rich bar on a terminal, plain lines at log
steps otherwise (log files, CI), both with step, loss, position/orientation error, images/s
and the time left.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, TextIO

from msapr.console.progress import INTERVAL
from msapr.console.progress import Progress as ConsoleProgress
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


class Progress:
    """The run's display (:class:`msapr.console.Progress`, counting steps); silent when
    ``enabled`` is false (ranks > 0, ``--quiet``). On a terminal a rich bar with the newest
    logging window's values; in a log a line at a log step at most every ``interval``
    seconds (and at the end), each with the step, the window's values and the time left."""

    def __init__(self, total: int, start: int = 0, *, enabled: bool = True,
                 stream: TextIO | None = None, interval: float = INTERVAL):
        self._p = ConsoleProgress("training", total, unit="steps", start=start,
                                  enabled=enabled, stream=stream, interval=interval)
        self.total, self.start, self.enabled = total, start, enabled

    def elapsed(self) -> float:
        return self._p.elapsed()

    def update(self, step: int, summary: dict[str, Any] | None = None) -> None:
        """Advance to ``step``; with ``summary`` (a log step) show its values."""
        self._p.update(step, info=self._format(summary) if summary else None,
                       due=summary is not None)

    def message(self, text: str) -> None:
        self._p.message(text)

    def close(self) -> None:
        self._p.close()

    @staticmethod
    def _format(s: dict[str, Any]) -> str:
        parts = [f"loss {s['loss']:.4g}"]
        if "position_error" in s:
            parts.append(f"pos {s['position_error']:.3g} m")
        if "orientation_error" in s:
            parts.append(f"ori {s['orientation_error']:.3g} deg")
        if "images_per_s" in s:
            parts.append(f"{s['images_per_s']:.3g} img/s")
        return " ".join(parts)
