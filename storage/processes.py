"""This process and its workers at the operating system: the CPUs it may use (affinity mask,
cgroup quota), and :func:`die_with_parent`, which every worker process msapr starts runs
first (the pack and verify pool's, the stream's loader workers), so none outlives its parent.
Low in the layers because the pool (manifests), the stream (pipeline) and the compute
threads (model) all need them."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_WATCH_SECONDS = 0.5  # the portable fallback's polling interval


def _parent_death_signal(sig: int) -> bool:
    """Ask Linux to send ``sig`` to this process when its parent dies; False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def die_with_parent(parent: int, *_: Any) -> None:
    """Make this worker process end when its parent ``parent`` (a PID) does, however the
    parent dies (``kill -9`` included): a worker left behind holds memory and the files its
    parent had open, and with its siblings it can block for good on a full pipe.

    On Linux the kernel sends SIGKILL at the parent's death (``prctl(PR_SET_PDEATHSIG)``;
    the signal comes when the thread that forked the worker ends, and the pool and the
    DataLoader fork from the thread that uses them). Elsewhere a daemon thread polls the
    parent's PID. A parent already gone by the time this runs ends the worker at once.
    Extra arguments are ignored (a DataLoader passes the worker's id).
    """
    if not _parent_death_signal(signal.SIGKILL):
        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(_WATCH_SECONDS)
            os._exit(1)

        threading.Thread(target=watch, name="msapr-parent-watch", daemon=True).start()
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)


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
