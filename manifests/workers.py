"""A reusable process pool for the CPU-bound per-item work of `pack` and `verify`; its
workers die with their parent (:func:`msapr.storage.processes.die_with_parent`)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from msapr.storage.processes import die_with_parent, usable_cpus


def default_workers() -> int:
    """The whole CPUs this process may use (:func:`usable_cpus`, at least 1)."""
    return max(1, int(usable_cpus()))


class WorkerPool:
    """``workers`` processes that map a function over items in order; ``workers=0`` runs in the
    calling process (for debugging and tiny inputs).

    On Linux workers are forked (as PyTorch's DataLoader does): they start at once, with
    nothing to re-import, whatever the main script imports (torch takes seconds). Elsewhere
    they are spawned, and a script that calls `pack` or `verify` must guard its top level
    with ``if __name__ == "__main__":``. The pool is made before any other thread exists
    in `pack` and `verify`, and the functions it runs use no threads or locks of the
    parent's libraries.
    """

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._pool = None
        if workers > 0:
            method = "fork" if sys.platform.startswith("linux") else "spawn"
            ctx = multiprocessing.get_context(method)
            # SIGTERM stays blocked from the fork until the worker has reset its handler, so
            # that `close` cannot reach a worker still running the parent's handler.
            blocked = _block_sigterm()
            try:
                self._pool = ctx.Pool(workers, initializer=_start_worker,
                                      initargs=(os.getpid(),))
            finally:
                _restore_mask(blocked)

    def imap(self, fn: Callable[[Any], Any], items: Iterable[Any], n: int) -> Iterator[Any]:
        """``fn(item)`` for each of the ``n`` items, in order, computed ahead in parallel."""
        if self._pool is None:
            return map(fn, items)
        # Chunks amortise the pipe round trip; small enough that results stream steadily.
        chunk = max(1, min(16, n // (4 * self.workers)))
        return self._pool.imap(fn, items, chunksize=chunk)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _start_worker(parent: int) -> None:
    """A pool worker: it dies with its parent, and `close` ends it with SIGTERM quietly
    (a handler a library installed in the parent, such as COLMAP's crash reporter that
    prints a stack trace, is inherited through fork)."""
    die_with_parent(parent)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})


def _block_sigterm():
    """Block SIGTERM in this thread (forked workers inherit the mask); the previous mask."""
    if not hasattr(signal, "pthread_sigmask"):
        return None
    return signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})


def _restore_mask(previous) -> None:
    if previous is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
