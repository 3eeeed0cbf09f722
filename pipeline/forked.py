"""Forked loader workers: processes that make a stream's batches ahead of the process that
takes them, with one pipe each way and nothing else.

Used by the stream's transport (:mod:`msapr.pipeline.transport`) on Linux (where processes
fork) in place of torch's DataLoader workers, whose machinery (an index queue, a feeder
thread that pickles each result, the interpreter lock passed between the two) costs a worker
a share of its time (bench/RESULTS.md, "Loader": "Why the transport is as it is"). These
workers send each result from their own thread and receive no index at all: what worker
``w`` makes is the caller's iterator ``make(w)``, fixed in advance.

Protocol, per worker: a data pipe (the worker writes messages: a kind, a length, the
pickled result) and a token pipe (the parent writes one byte each time it is done with one
of the worker's results). A worker starts a result only while it holds a token, and starts
with ``ahead`` of them, so it is never more than ``ahead`` results ahead of the parent; a
result that points into shared memory (the stream's ring of image slots) is then never
overwritten before the parent has read it.

Ends: a worker whose iterator is exhausted says so and exits; :meth:`ForkedWorkers.close`
closes the pipes (a waiting worker then exits at once) and kills what is still running a
second later. A worker that dies (killed, out of memory) or raises is reported by
:meth:`ForkedWorkers.get` as :class:`WorkerDied` or :class:`WorkerFailed` naming the worker,
its PID and what happened; workers also end with their parent (``init`` is expected to call
:func:`msapr.storage.processes.die_with_parent`).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import pickle
import select
import signal
import struct
import sys
import time
import traceback
import weakref
from collections.abc import Callable, Iterator
from typing import Any

from msapr.config.errors import MsaprError

_ITEM, _END, _CRASH = 0, 1, 2
_HEAD = struct.Struct("<BQ")
_POLL_S = 5.0  # how often a parent waiting for a result checks that its worker lives
_GRACE_S = 1.0  # how long close() lets workers exit on their own before killing them
# The parent's ends of the pipes of every pool of this process that is open: a worker
# closes them all, so that only a pool's own parent holds them (a worker of one pool must
# not keep another pool's pipes open, or that pool's workers would not see it close them).
_PARENT_FDS: set[int] = set()
_OPEN: weakref.WeakSet[ForkedWorkers] = weakref.WeakSet()  # closed at exit, before teardown


class WorkerDied(MsaprError):
    """A worker process ended without being asked to (a signal, ``os._exit``)."""


class WorkerFailed(RuntimeError):
    """A worker's iterator raised: a bug, reported with the worker's traceback."""


def _send(fd: int, kind: int, payload: bytes = b"") -> None:
    view = memoryview(_HEAD.pack(kind, len(payload)) + payload)
    while view:
        view = view[os.write(fd, view):]


def _work(make: Callable[[int], Iterator[Any]], worker: int, data: int, tokens: int,
          ahead: int, init: Callable[[int], None] | None) -> None:
    """The body of worker ``worker`` (in the child; never returns)."""
    code = 0
    try:
        # Ctrl-C reaches every process of the terminal's group: the parent handles it
        # and ends its workers.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if init is not None:
            init(worker)
        items, held, done = make(worker), ahead, object()
        while True:
            if held == 0:
                got = os.read(tokens, 4096)
                if not got:  # the parent closed the pipe: it wants no more
                    break
                held += len(got)
            held -= 1
            item = next(items, done)
            if item is done:
                _send(data, _END)
                break
            _send(data, _ITEM, pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL))
    except BrokenPipeError:  # the parent stopped reading: nothing to tell it
        pass
    except BaseException:
        code = 1
        with contextlib.suppress(OSError):
            _send(data, _CRASH, traceback.format_exc().encode("utf-8", "replace"))
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


class ForkedWorkers:
    """``workers`` forked processes, worker ``w`` computing the items of ``make(w)`` in order.

    ``get(w)``: worker ``w``'s next item (blocks until it is there); ``release(w)``: the
    caller is done with the oldest item it got from ``w`` (returns the token that lets the
    worker make one more); ``ahead``: items a worker may make before its first release;
    ``init(w)``: run first in each worker. Fork from the thread that will call ``get``, and
    close (or use as a context manager) when done.
    """

    def __init__(self, make: Callable[[int], Iterator[Any]], workers: int, *, ahead: int,
                 init: Callable[[int], None] | None = None):
        if workers < 1 or ahead < 1:
            raise ValueError(f"workers={workers} and ahead={ahead} must be at least 1")
        self._pids: list[int] = []
        self._data: list[int] = []
        self._tokens: list[int] = []
        self._ended: list[bool] = []
        self.returncodes: list[int | None] = []  # as subprocess's: -N if killed by signal N
        try:
            for w in range(workers):
                data_r, data_w = os.pipe()
                tok_r, tok_w = os.pipe()
                try:
                    pid = os.fork()
                except OSError:
                    for fd in (data_r, data_w, tok_r, tok_w):
                        os.close(fd)
                    raise
                if pid == 0:  # the child keeps only its own two ends
                    try:
                        for fd in (*_PARENT_FDS, data_r, tok_w):
                            os.close(fd)
                        _work(make, w, data_w, tok_r, ahead, init)
                    finally:
                        os._exit(1)
                os.close(data_w)
                os.close(tok_r)
                _PARENT_FDS.update((data_r, tok_w))
                self._pids.append(pid)
                self._data.append(data_r)
                self._tokens.append(tok_w)
                self._ended.append(False)
                self.returncodes.append(None)
            _OPEN.add(self)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> ForkedWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def pids(self) -> list[int]:
        """The workers' process IDs, by worker."""
        return [abs(pid) for pid in self._pids]

    def get(self, worker: int) -> Any:
        """Worker ``worker``'s next item; raises :class:`WorkerDied`, :class:`WorkerFailed`,
        or :class:`EOFError` when its iterator is exhausted."""
        if self._ended[worker]:
            raise EOFError(f"loader worker {worker} has no more items")
        kind, size = _HEAD.unpack(self._read(worker, _HEAD.size))
        payload = self._read(worker, size) if size else b""
        if kind == _ITEM:
            return pickle.loads(payload)
        self._ended[worker] = True
        if kind == _END:
            raise EOFError(f"loader worker {worker} has no more items")
        self._reap(worker)
        raise WorkerFailed(f"loader worker {worker} (pid {abs(self._pids[worker])}) failed; "
                           f"its traceback:\n{payload.decode('utf-8', 'replace')}")

    def release(self, worker: int) -> None:
        with contextlib.suppress(BrokenPipeError):  # it has ended: get() tells how
            os.write(self._tokens[worker], b"\0")

    def _read(self, worker: int, n: int) -> bytes:
        fd, parts = self._data[worker], []
        while n:
            ready, _, _ = select.select([fd], [], [], _POLL_S)
            if not ready:
                self._check_alive(worker)
                continue
            got = os.read(fd, min(n, 1 << 20))
            if not got:
                self._died(worker, self._reap(worker))
            parts.append(got)
            n -= len(got)
        return b"".join(parts)

    def _reap(self, worker: int, block: bool = True) -> int | None:
        """Worker ``worker``'s wait status once it has ended, else None (``block=False``)."""
        pid = self._pids[worker]
        if pid <= 0:
            return None
        try:
            done, status = os.waitpid(pid, 0 if block else os.WNOHANG)
        except ChildProcessError:
            done, status = pid, 0
        if done == 0:
            return None
        self._pids[worker] = -pid  # reaped: never signalled again (its PID may be reused)
        self.returncodes[worker] = (-os.WTERMSIG(status) if os.WIFSIGNALED(status)
                                    else os.WEXITSTATUS(status))
        return status

    def _check_alive(self, worker: int) -> None:
        status = self._reap(worker, block=False)
        if status is not None:
            self._died(worker, status)

    def _died(self, worker: int, status: int | None) -> None:
        self._ended[worker] = True
        pid = abs(self._pids[worker])
        if status is not None and os.WIFSIGNALED(status):
            sig = os.WTERMSIG(status)
            how = f"was killed by signal {signal.Signals(sig).name}"
            if sig == signal.SIGKILL:
                how += " (out of memory? `dmesg` or the job's log says)"
        elif status is not None:
            how = f"exited with status {os.WEXITSTATUS(status)}"
        else:
            how = "ended"
        raise WorkerDied(f"loader worker {worker} (pid {pid}) {how} before its batch was "
                         "made; resume the run (its last checkpoint), or set data.workers=0 to "
                         "load in the main process and see the error there")

    def close(self) -> None:
        """Stop every worker: close the pipes, let them exit, kill what is left."""
        _OPEN.discard(self)
        for fd in (*self._tokens, *self._data):
            if fd in _PARENT_FDS:
                _PARENT_FDS.discard(fd)
                os.close(fd)
        self._tokens, self._data = [-1] * len(self._pids), [-1] * len(self._pids)
        deadline = time.monotonic() + _GRACE_S
        for w in range(len(self._pids)):
            while self._pids[w] > 0 and self._reap(w, block=False) is None:
                if time.monotonic() >= deadline:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(self._pids[w], signal.SIGKILL)
                    self._reap(w)
                    break
                time.sleep(0.001)

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


@atexit.register
def _close_open() -> None:
    """End the workers of pools still open when the interpreter exits (a loader that was
    never finished or closed), while everything close() needs still exists."""
    for pool in list(_OPEN):
        pool.close()
