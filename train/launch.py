"""``msapr torchrun``: torchrun's launcher, with SIGTERM and SIGUSR1 passed on to the ranks.

torchrun's agent (``torch.distributed.elastic``) turns the signals of its
``--signals-to-handle`` (SIGTERM among them by default) into an exception: it sends the
signal on to the workers, waits ``--shutdown-timeout`` seconds for them, kills the rest and
exits 1 even when every rank stopped cleanly. SIGUSR1, not in that list by default, ends
the agent at once, and its workers (each in a session of its own) go on without it.

:func:`launch` runs the same agent in this process with the two stop signals taken off its
list: each is sent to every worker once that worker handles it (a rank still starting gets
it then; :mod:`msapr.train.signals`: every rank finishes the same step and rank 0 writes
``last.pt``) while the agent goes on watching them, so the job ends with their status, 0
once they have stopped. The workers and their handlers are read from ``/proc`` (Linux).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from types import FrameType

from msapr.config.errors import MsaprError
from msapr.train.signals import NAMES

_OPTION = "--signals-to-handle"
_DEFAULT = "SIGTERM,SIGINT,SIGHUP,SIGQUIT"  # torchrun's own default
_POLL = 0.2  # seconds between looks for workers that have not had the signal yet


def _without_stop_signals(value: str) -> str:
    kept = [s.strip() for s in value.split(",") if s.strip() and s.strip() not in NAMES]
    return ",".join(kept) or "SIGINT"


def torchrun_argv(launcher: Sequence[str], train: Sequence[str],
                  env: Mapping[str, str] | None = None) -> list[str]:
    """torchrun's arguments: the ``launcher`` options with SIGTERM and SIGUSR1 taken off
    ``--signals-to-handle`` (given there, in ``PET_SIGNALS_TO_HANDLE`` or torchrun's
    default), then ``python -m msapr train`` with the ``train`` arguments."""
    env = os.environ if env is None else env
    out, handled, i = [], env.get("PET_SIGNALS_TO_HANDLE", _DEFAULT), 0
    while i < len(launcher):
        arg = launcher[i].replace("_", "-") if launcher[i].startswith("--") else launcher[i]
        if arg == _OPTION and i + 1 < len(launcher):
            handled, i = launcher[i + 1], i + 2
            continue
        if arg.startswith(_OPTION + "="):
            handled = launcher[i].split("=", 1)[1]
        else:
            out.append(launcher[i])
        i += 1
    return [*out, _OPTION, _without_stop_signals(handled), "-m", "msapr", "train", *train]


def _workers() -> list[int]:
    """This process's children: the workers the agent started."""
    pids: list[int] = []
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return pids
    for task in tasks:
        try:
            with open(f"/proc/self/task/{task}/children") as f:
                pids += [int(p) for p in f.read().split()]
        except OSError:
            continue
    return pids


def _catches(pid: int, signum: int) -> bool:
    """Whether ``pid`` has a handler for ``signum`` (before that, the signal would kill a
    rank that is still starting)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) >> (signum - 1) & 1)
    except (OSError, ValueError):
        pass
    return False


class _Forwarder:
    """Sends the stop signal the agent received to each worker once that worker handles
    it, workers that start later included (a thread, since the agent's own loop is
    torch's)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.sent: set[int] = set()

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is None:
            self.signum = signum
            threading.Thread(target=self._run, name="msapr-stop-forward", daemon=True).start()

    def _run(self) -> None:
        while True:
            for pid in set(_workers()) - self.sent:
                if self.signum is not None and _catches(pid, self.signum):
                    try:
                        os.kill(pid, self.signum)
                    except ProcessLookupError:
                        pass
                    self.sent.add(pid)
            time.sleep(_POLL)


def launch(launcher: Sequence[str], train: Sequence[str]) -> int:
    """Run torchrun's agent here on ``msapr train`` (:func:`torchrun_argv`); its exit
    status, 0 when every rank ended so."""
    from torch.distributed import run as torchrun
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError

    parser = torchrun.get_args_parser()
    if not any(_OPTION in a.option_strings for a in parser._actions):
        raise MsaprError(f"this torch's torchrun has no {_OPTION}: msapr torchrun needs a "
                         "newer torch (or run torchrun itself, whose agent exits 1 on SIGTERM)")
    forward = _Forwarder()
    for name in NAMES:
        signal.signal(getattr(signal, name), forward)
    try:
        torchrun.main(torchrun_argv(launcher, train))
    except ChildFailedError as e:
        print(e.format_msg(), file=sys.stderr)
        return 1
    return 0
