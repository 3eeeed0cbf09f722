"""The stream's forked loader workers (msapr.pipeline.forked): order, flow control, ends."""

from __future__ import annotations

import itertools
import mmap
import os
import signal
import sys
import time

import numpy as np
import pytest
from msapr.pipeline.forked import ForkedWorkers, WorkerDied, WorkerFailed

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forks")


def _counting(n: int | None = None):
    def make(w: int):
        return (w * 1000 + i for i in (itertools.count() if n is None else range(n)))
    return make


def _gone(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True  # reaped
    return False


def test_items_come_from_each_worker_in_order_until_its_iterator_ends():
    with ForkedWorkers(_counting(3), 2, ahead=2) as pool:
        got = []
        for i in range(6):
            got.append(pool.get(i % 2))
            pool.release(i % 2)
        assert got == [0, 1000, 1, 1001, 2, 1002]
        with pytest.raises(EOFError):
            pool.get(0)
        pids = pool.pids
    assert all(_gone(p) for p in pids)


def test_a_worker_makes_at_most_ahead_items_beyond_what_was_released():
    made = mmap.mmap(-1, 8)
    count = np.frombuffer(made, np.int64, 1)

    def make(w: int):
        for i in itertools.count():
            count[0] += 1
            yield i

    def settled() -> int:  # the count once the worker has stopped for want of a token
        last, seen = -1, 0
        for _ in range(2000):
            now = int(count[0])
            seen = seen + 1 if now == last else 0
            if seen >= 50:
                return now
            last = now
            time.sleep(0.002)
        raise AssertionError("the worker never stopped")

    with ForkedWorkers(make, 1, ahead=3) as pool:
        assert settled() == 3  # started, no item taken yet
        assert [pool.get(0) for _ in range(3)] == [0, 1, 2]
        assert settled() == 3  # taken, not released: still blocked
        pool.release(0)
        pool.release(0)
        assert settled() == 5
        assert pool.get(0) == 3


def test_a_killed_worker_is_named_with_its_signal():
    with ForkedWorkers(_counting(), 2, ahead=1) as pool:
        assert pool.get(0) == 0
        pid = pool.pids[1]
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(WorkerDied, match=rf"loader worker 1 \(pid {pid}\) was killed by "
                                             "signal SIGKILL"):
            for _ in range(3):
                pool.get(1)
                pool.release(1)


def test_an_exception_in_a_worker_comes_back_with_its_traceback():
    def make(w: int):
        yield 1
        raise ValueError("a bug in the batch maker")

    with ForkedWorkers(make, 1, ahead=2) as pool:
        assert pool.get(0) == 1
        with pytest.raises(WorkerFailed, match=rf"(?s)loader worker 0 \(pid {pool.pids[0]}\) "
                                               "failed.*ValueError: a bug in the batch maker"):
            pool.get(0)


def test_close_ends_waiting_busy_and_stuck_workers():
    def make(w: int):
        if w == 1:
            time.sleep(600)  # stuck: close() kills it after its grace
        yield from itertools.count()

    pool = ForkedWorkers(make, 2, ahead=1)
    assert pool.get(0) == 0
    pids = pool.pids
    pool.close()
    assert all(_gone(p) for p in pids)
    pool.close()  # twice is harmless


def test_workers_ignore_ctrl_c_and_the_parent_ends_them():
    with ForkedWorkers(_counting(), 1, ahead=1) as pool:
        assert pool.get(0) == 0
        os.kill(pool.pids[0], signal.SIGINT)
        pool.release(0)
        assert pool.get(0) == 1


def test_closing_a_pool_ends_its_workers_while_another_pool_is_open():
    """A worker of a second pool holds none of the first pool's pipes, so the first pool's
    workers see it close them and exit by themselves (not killed after the grace)."""
    first = ForkedWorkers(_counting(), 1, ahead=1)
    with ForkedWorkers(_counting(), 2, ahead=1) as second:
        assert first.get(0) == 0 and second.get(1) == 1000
        first.close()
        assert first.returncodes == [0]
    assert second.returncodes == [0, 0]


def test_a_pool_left_open_at_exit_is_closed_quietly(tmp_path):
    """A script that never closes its loader exits cleanly: its workers are ended at exit
    (before the interpreter tears its modules down), nothing is printed."""
    import subprocess

    script = tmp_path / "left_open.py"
    script.write_text(
        "import itertools, os\n"
        "from msapr.pipeline.forked import ForkedWorkers\n"
        "pool = ForkedWorkers(lambda w: itertools.count(), 2, ahead=1)\n"
        "assert pool.get(0) == 0\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stderr == ""
