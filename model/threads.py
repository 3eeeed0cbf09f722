"""How many threads a training, evaluation or prediction process computes with on the CPU.

PyTorch starts one compute (intra-op) thread per core of the *machine*. On a shared machine, in
a container with a CPU quota, or beside the stream's loader workers that is too many: the
threads of one parallel region wait for the slowest, and a thread that shares its core with
another busy process makes the whole step wait (one CPU-bound competitor slows training
several times over: bench/RESULTS.md "Threads"). So the count comes
from the CPUs this process may use (:func:`msapr.storage.processes.usable_cpus`: affinity
and cgroup quota), shared among the ranks on this node (``LOCAL_WORLD_SIZE``), minus the
loader workers' share; ``train.threads`` / ``--threads`` set it outright and an
``OMP_NUM_THREADS`` in the environment is respected. Waiting threads sleep instead of
spinning: the ``msapr`` command sets ``OMP_WAIT_POLICY=PASSIVE`` before torch loads
(:func:`msapr.cli.app.cpu_environment`; a script that imports msapr can set it itself).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping

from msapr.storage.processes import usable_cpus

# A loader worker's share of a core. The stream decodes a JPEG in well under a millisecond
# (bench/RESULTS.md "Loader"), so even at the paper recipe's GPU speed a worker is busy a
# small part of the time: a core is given up only for every WORKERS_PER_CORE workers.
WORKERS_PER_CORE = 4

def choose_threads(requested: int = 0, *, workers: int = 0,
                   env: Mapping[str, str] | None = None,
                   cpus: float | None = None, ranks_here: int = 0) -> tuple[int, str]:
    """``(threads, why)``: ``requested`` when > 0; else the environment's
    ``OMP_NUM_THREADS``; else the usable CPUs (per rank on this node: ``LOCAL_WORLD_SIZE``,
    else ``ranks_here`` when > 0, a SLURM job step's count) less one for every
    :data:`WORKERS_PER_CORE` loader workers, at least 1."""
    env = os.environ if env is None else env
    if requested > 0:
        return requested, "set"
    text = env.get("OMP_NUM_THREADS", "").strip()
    if text.isdigit() and int(text) > 0:
        return int(text), "OMP_NUM_THREADS"
    cpus = usable_cpus() if cpus is None else cpus
    local = env.get("LOCAL_WORLD_SIZE", "").strip()
    ranks = int(local) if local.isdigit() and int(local) > 0 else max(1, ranks_here)
    per_rank = cpus / ranks
    given_up = workers // WORKERS_PER_CORE
    n = max(1, math.floor(per_rank + 1e-9) - given_up)
    return n, (f"{per_rank:g} usable CPUs" + (f" per rank ({ranks} here)" if ranks > 1 else "")
               + (f", {workers} loader workers" if workers else ""))


def set_threads(requested: int = 0, *, workers: int = 0, ranks_here: int = 0) -> int:
    """Choose (:func:`choose_threads`) and set torch's intra-op threads; returns the count."""
    import torch

    n, _ = choose_threads(requested, workers=workers, ranks_here=ranks_here)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
