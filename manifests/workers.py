"""A reusable process pool for the CPU-bound per-item work of `pack` and `verify`."""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any


def _cgroup_quota(proc: Path = Path("/proc/self/cgroup"),
                  root: Path = Path("/sys/fs/cgroup")) -> float | None:
    """The CPU quota of this process's cgroup in CPUs (a container's or a job's limit:
    Kubernetes, Docker --cpus, some SLURM set-ups), or None when there is none. cgroup v2
    (``cpu.max``) and v1 (``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``)."""
    try:
        lines = proc.read_text().splitlines()
    except OSError:
        return None
    own = {}
    for line in lines:
        _, controllers, path = line.split(":", 2)
        for c in controllers.split(",") if controllers else [""]:
            own[c] = path.lstrip("/")
    candidates = []
    if "" in own:  # v2: one hierarchy
        candidates += [(root / own[""] / "cpu.max", None), (root / "cpu.max", None)]
    for name in ("cpu", "cpu,cpuacct"):
        base = root / name
        path = own.get("cpu", "")
        candidates += [(base / path / "cpu.cfs_quota_us", base / path / "cpu.cfs_period_us"),
                       (base / "cpu.cfs_quota_us", base / "cpu.cfs_period_us")]
    for quota_file, period_file in candidates:
        try:
            if period_file is None:
                quota, period = quota_file.read_text().split()[:2]
            else:
                quota, period = quota_file.read_text().strip(), period_file.read_text().strip()
        except (OSError, ValueError):
            continue
        if quota in ("max", "-1"):
            return None
        try:
            q, p = int(quota), int(period)
        except ValueError:
            continue
        return q / p if q > 0 and p > 0 else None
    return None


def usable_cpus() -> float:
    """The CPUs this process may use: its affinity mask (taskset, a SLURM job's cpuset),
    capped by a cgroup CPU quota (a container's limit), not the machine's count. May be
    fractional (a quota of 1.5 CPUs)."""
    try:
        n = float(len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        n = float(os.cpu_count() or 1)
    quota = _cgroup_quota()
    return max(min(n, quota), 0.01) if quota else n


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
            self._pool = ctx.Pool(workers)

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
