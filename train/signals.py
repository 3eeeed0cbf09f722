"""Stopping a run on request: SIGTERM and SIGUSR1 finish the step, write ``RUN/last.pt``,
and let the run end normally (exit 0).

SLURM (``scancel``, a time limit with ``--signal``, preemption) and Kubernetes (a pod's
deletion) send SIGTERM before they kill a job; SLURM's ``--signal=USR1@120`` sends SIGUSR1
ahead of the time limit. The handler only records the signal; the loop checks it after every
step (under DDP all ranks decide together, at the steps they synchronise anyway) and writes
the checkpoint a requeued ``msapr train ... --resume auto`` continues from. Repeated signals
change nothing; Ctrl-C (SIGINT) still interrupts at once. The stream's loader workers ignore
both signals (:mod:`msapr.pipeline.stream`: a scheduler signals every process of the job;
the trainer ends its workers).

``msapr train`` holds the two signals for its whole process (:func:`hold`): one that arrives
before the run starts stops it after its first step, one after its last step changes
nothing, so a stop signal never ends the process with its default status.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

NAMES = ("SIGTERM", "SIGUSR1")

_held: list[str] = []  # the first stop signal :func:`hold` recorded


def _record(signum: int, frame: FrameType | None) -> None:
    if not _held:
        _held.append(signal.Signals(signum).name)


def hold() -> None:
    """From now on SIGTERM/SIGUSR1 are recorded, never fatal (the process's entry point;
    :class:`StopSignals` takes a signal recorded before it over)."""
    if threading.current_thread() is threading.main_thread():
        for name in NAMES:
            sig = getattr(signal, name, None)
            if sig is not None:
                signal.signal(sig, _record)


def held() -> str | None:
    """The stop signal :func:`hold` recorded, if any."""
    return _held[0] if _held else None


def stop_line(name: str, step: int, last: object, *, finished: bool) -> str:
    """What a run stopped by ``name`` after ``step`` prints (also with --no-progress: the
    log must tell a stop from a completed run)."""
    then = ("the run is complete" if finished
            else "run the same command with --resume auto to continue")
    return f"stopped by {name} at step {step}: wrote {last}; {then}"


class StopSignals:
    """While entered (in the main thread), SIGTERM/SIGUSR1 set :attr:`received` (the
    signal's name) instead of ending the process; the previous handlers come back on exit."""

    def __init__(self) -> None:
        self.received: str | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for name in NAMES:
                sig = getattr(signal, name, None)
                if sig is not None:
                    self._previous[sig] = signal.signal(sig, self._handle)
            self.received = self.received or held()
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signal.Signals(signum).name

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

