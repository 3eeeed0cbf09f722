"""A SLURM job step as the job's layout: ``srun msapr train ...`` with one task per GPU.

srun starts every task itself and sets ``SLURM_PROCID`` (the rank), ``SLURM_LOCALID`` (the
rank on its node: the GPU index), ``SLURM_STEP_NUM_TASKS`` (``SLURM_NTASKS`` in older
releases) and the step's node list, so no launcher is needed. Rank 0 listens on the first
host of the node list, at ``MASTER_PORT`` or a port derived from the job's id (two jobs that
share a node then differ); ``MASTER_ADDR`` overrides the host. The node list is read here
(``scontrol show hostnames`` may be absent where the tasks run).

Only a job step counts (``SLURM_STEP_ID`` set): the batch script and an salloc shell carry
the allocation's ``SLURM_NTASKS`` too, and a process started there directly is one process.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

from msapr.config.errors import MsaprError

# The ports a job's id maps to: above the well-known and registered services most sites run,
# below the ephemeral range Linux hands out for outgoing connections.
_PORT_BASE, _PORT_SPAN = 10000, 20000

_BRACKET = re.compile(r"\[([^\[\]]*)\]")


def first_host(nodelist: str) -> str:
    """The first host of a SLURM node list, compressed or not (``node[01-04,07]`` gives
    ``node01``, ``a1,b[2-3]`` gives ``a1``, ``r[1-2]-n[3-4]`` gives ``r1-n3``)."""
    text = nodelist.strip()
    depth, end = 0, len(text)
    for i, ch in enumerate(text):
        depth += (ch == "[") - (ch == "]")
        if depth < 0 or depth > 1:
            break
        if ch == "," and depth == 0:
            end = i
            break
    item = text[:end]
    host = _BRACKET.sub(lambda m: m.group(1).split(",")[0].split("-")[0].strip(), item)
    if depth < 0 or depth > 1 or not host or any(c in host for c in "[],"):
        raise MsaprError(f"cannot read the first host of the SLURM node list {nodelist!r}")
    return host


def _int(env: Mapping[str, str], name: str) -> int | None:
    text = env.get(name, "").strip()
    if not text:
        return None
    try:
        return int(text)
    except ValueError:
        raise MsaprError(f"environment variable {name}={text!r} is not an integer") from None


def job_port(env: Mapping[str, str]) -> int:
    """``MASTER_PORT``, else one derived from ``SLURM_JOB_ID``."""
    port = _int(env, "MASTER_PORT")
    if port is not None:
        return port
    job = _int(env, "SLURM_JOB_ID")
    if job is None:
        raise MsaprError("a SLURM job step without SLURM_JOB_ID: set MASTER_PORT")
    return _PORT_BASE + job % _PORT_SPAN


_TASKS = re.compile(r"(\d+)(?:\(x(\d+)\))?")


def tasks_on_node(env: Mapping[str, str]) -> int | None:
    """How many tasks of the job step run on this node: ``SLURM_STEP_TASKS_PER_NODE``
    (``"4(x2),3"``: four on each of the first two nodes, three on the third;
    ``SLURM_TASKS_PER_NODE`` in older releases) at this node's place, ``SLURM_NODEID``;
    ``None`` where they do not say it."""
    text = (env.get("SLURM_STEP_TASKS_PER_NODE") or env.get("SLURM_TASKS_PER_NODE") or "")
    node = _int(env, "SLURM_NODEID")
    if not text.strip() or node is None:
        return None
    counts: list[int] = []
    for part in text.strip().split(","):
        m = _TASKS.fullmatch(part.strip())
        if m is None:
            return None
        counts += [int(m[1])] * int(m[2] or 1)
    return counts[node] if 0 <= node < len(counts) and counts[node] > 0 else None


def step_layout(env: Mapping[str, str]) -> tuple[int, int, int, str] | None:
    """``(rank, world_size, local_rank, init_method)`` of a SLURM job step, or ``None``
    outside one (no ``SLURM_STEP_ID`` or ``SLURM_PROCID``)."""
    rank = _int(env, "SLURM_PROCID")
    if _int(env, "SLURM_STEP_ID") is None or rank is None:
        return None
    world = _int(env, "SLURM_STEP_NUM_TASKS") or _int(env, "SLURM_NTASKS") or 1
    local = _int(env, "SLURM_LOCALID")
    host = env.get("MASTER_ADDR", "").strip()
    if not host and world > 1:
        nodes = (env.get("SLURM_STEP_NODELIST") or env.get("SLURM_JOB_NODELIST")
                 or env.get("SLURM_NODELIST") or "")
        if not nodes.strip():
            raise MsaprError("a SLURM job step without SLURM_JOB_NODELIST: set MASTER_ADDR")
        host = first_host(nodes)
    method = f"tcp://{host}:{job_port(env)}" if world > 1 else ""
    return rank, world, rank if local is None else local, method
