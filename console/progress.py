"""One progress display for every long command: a rich bar on a terminal, plain lines in a log.

On a terminal rich draws a bar with the count, the rate, the time left and a free text (a
training run's loss). Anywhere else (a log file, a pipe, a cluster's job output) each update
that is due becomes one plain line, e.g.::

    rendering 7scenes: 240/1800 images (13%), 61.2 images/s, eta 0:25

with no carriage return, at most one line per ``interval`` seconds plus the last one, and the
time left in every line. The rich display redraws only when it is updated (no refresh
thread), so a process may fork workers while it is shown.
"""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO

from msapr.console.terminal import is_terminal, make_console

# Seconds between plain lines: a few lines a minute keep a log readable and still show that
# the job moves.
INTERVAL = 10.0
_REDRAW = 0.1  # seconds between terminal redraws


def clock(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss``); ``?`` when unknown."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    seconds = round(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def rate_text(rate: float, unit: str) -> str:
    if not math.isfinite(rate):
        return f"? {unit}/s"
    return f"{rate:.3g} {unit}/s" if rate >= 1 else f"{60 * rate:.3g} {unit}/min"


class Progress:
    """Progress of ``total`` units of work (``None``: unknown), from ``start`` (a resumed job).

    ``update(done)`` sets the count, ``advance(n)`` adds to it, ``message(text)`` prints a
    line above the bar (or in the log), ``close()`` prints the final state. ``enabled=False``
    silences all of it (``--quiet``, ranks other than 0). ``stream`` defaults to stderr.
    Usable as a context manager.
    """

    def __init__(self, description: str, total: int | None = None, *, unit: str = "items",
                 start: int = 0, enabled: bool = True, stream: TextIO | None = None,
                 interval: float = INTERVAL):
        self.description, self.total, self.unit = description, total, unit
        self.start = self.done = start
        self.enabled, self.interval = enabled, interval
        self.stream = stream if stream is not None else sys.stderr
        self.info = ""
        self.t0 = time.perf_counter()
        self._last_line = self.t0
        self._last_draw = 0.0
        self._printed_done = False
        self._rich = None
        self._task = None
        self.terminal = enabled and is_terminal(self.stream)

    # ------------------------------------------------------------------ numbers

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def rate(self) -> float:
        """Units per second since the start (of this process: a resumed job's earlier units
        are not counted)."""
        t = self.elapsed()
        return (self.done - self.start) / t if t > 0 and self.done > self.start else math.nan

    def eta(self) -> float:
        if self.total is None:
            return math.nan
        r = self.rate()
        return (self.total - self.done) / r if r > 0 else math.nan

    def line(self) -> str:
        """The plain line of the current state."""
        if self.total is not None:
            pct = 100.0 * self.done / self.total if self.total else 100.0
            text = f"{self.description}: {self.done}/{self.total} {self.unit} ({pct:.0f}%)"
        else:
            text = f"{self.description}: {self.done} {self.unit}"
        text += f", {rate_text(self.rate(), self.unit)}"
        if self.total is not None:
            finished = self.done >= self.total
            text += (f", took {clock(self.elapsed())}" if finished
                     else f", eta {clock(self.eta())}")
        return text + (f", {self.info}" if self.info else "")

    # ------------------------------------------------------------------ updates

    def update(self, done: int, *, total: int | None = None, info: str | None = None,
               due: bool = True) -> None:
        """Set the count (and the total, and the free text). A plain line is printed when
        ``due`` and ``interval`` seconds have passed since the last one, and at the end; a
        training run passes ``due`` only at its log steps, so each line shows the values of
        a whole logging window."""
        if total is not None:
            self.total = total
        if info is not None:
            self.info = info
        self.done = done
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.terminal:
            self._draw(now)
            return
        finished = self.total is not None and done >= self.total
        if due and ((finished and not self._printed_done)
                    or now - self._last_line >= self.interval):
            self._emit(self.line())
            self._last_line = now
            self._printed_done = finished

    def advance(self, n: int = 1, *, info: str | None = None) -> None:
        self.update(self.done + n, info=info)

    def message(self, text: str) -> None:
        """A line of its own, above the bar on a terminal."""
        if not self.enabled:
            return
        if self._rich is not None:
            self._rich.console.print(text, markup=False, highlight=False)
        else:
            self._emit(text)

    def close(self) -> None:
        """Draw the final state (the plain line too, when it was not printed yet)."""
        if not self.enabled:
            return
        if self._rich is not None:
            self._draw(time.perf_counter(), force=True)
            self._rich.stop()
            self._rich = None
        elif not self.terminal and not self._printed_done and self.done > self.start:
            self._emit(self.line())
            self._printed_done = True

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ drawing

    def _emit(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()

    def _draw(self, now: float, force: bool = False) -> None:
        if self._rich is None:
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn
            from rich.progress import Progress as RichProgress

            # Started at the first update, not before: a pool forked before it sees no
            # display state, and nothing draws a bar that never moves.
            self._rich = RichProgress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("{task.fields[rate]}"), TextColumn("eta {task.fields[eta]}"),
                TextColumn("{task.fields[info]}"),
                console=make_console(stream=self.stream), auto_refresh=False,
                transient=False)
            self._rich.start()
            self._task = self._rich.add_task(self.description, total=self.total,
                                             completed=self.done, rate="", eta="?", info="")
        if not force and now - self._last_draw < _REDRAW:
            return
        self._last_draw = now
        self._rich.update(self._task, completed=self.done, total=self.total,
                          rate=rate_text(self.rate(), self.unit),
                          eta=clock(self.eta()), info=self.info)
        self._rich.refresh()
