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
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

NAMES = ("SIGTERM", "SIGUSR1")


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
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signal.Signals(signum).name

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

