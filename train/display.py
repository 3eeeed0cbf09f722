"""What a training run shows while it runs: :class:`TrainingDisplay`, over
:class:`msapr.console.Progress` (a rich bar on a terminal, plain lines at log steps otherwise:
log files, CI), with step, loss, position/orientation error, images/s and the time left."""

from __future__ import annotations

from typing import Any, TextIO

from msapr.console.progress import INTERVAL, Progress


class TrainingDisplay:
    """The run's display (:class:`msapr.console.Progress`, counting steps); silent when
    ``enabled`` is false (ranks > 0, ``--quiet``). On a terminal a rich bar with the newest
    logging window's values; in a log a line at a log step at most every ``interval``
    seconds (and at the end), each with the step, the window's values and the time left."""

    def __init__(self, total: int, start: int = 0, *, enabled: bool = True,
                 stream: TextIO | None = None, interval: float = INTERVAL):
        self._p = Progress("training", total, unit="steps", start=start, enabled=enabled,
                           stream=stream, interval=interval)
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
