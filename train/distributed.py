"""Data-parallel training across processes: the job's layout, the process group, helpers.

``torchrun --nproc-per-node N --no-python msapr train ...`` starts N processes and sets
``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` in each; without them a SLURM job step (``srun
msapr train ...``, one task per GPU: :mod:`msapr.train.slurm`) gives the layout, and outside
both the run is a single process.
The backend is NCCL when the run uses CUDA and gloo on the CPU. Every rank runs the same number
of optimiser steps on its own part of the stream; only rank 0 writes files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from msapr.config.errors import MsaprError
from msapr.train import slurm

# Validation runs on rank 0 while the other ranks wait in the next collective, so the group's
# timeout must outlast a validation pass on a large dataset.
_TIMEOUT = timedelta(minutes=60)


@dataclass(frozen=True)
class DistEnv:
    """Where this process sits in the job. ``world_size == 1`` means no process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    init_method: str = ""  # where the ranks meet ("": torchrun's MASTER_ADDR and MASTER_PORT)
    # Ranks on this node, which share its CPUs (0: unknown, the environment's
    # LOCAL_WORLD_SIZE decides; see msapr.model.threads).
    local_world_size: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise MsaprError(f"environment variable {name}={text!r} is not an integer") from None


def detect() -> DistEnv:
    """The job layout from torchrun's environment variables, else from a SLURM job step's
    (a single process without either)."""
    step = None
    if not {"WORLD_SIZE", "RANK"} & os.environ.keys():
        step = slurm.step_layout(os.environ)
    here = 0
    if step is not None:
        rank, world, local, method = step
        source = "SLURM_PROCID and SLURM_STEP_NUM_TASKS"
        here = slurm.tasks_on_node(os.environ) or 0
    else:
        world, rank, method = _env_int("WORLD_SIZE", 1), _env_int("RANK", 0), ""
        local = _env_int("LOCAL_RANK", rank)
        source = "RANK and WORLD_SIZE"
    if world < 1 or not 0 <= rank < world:
        raise MsaprError(f"{source} from the environment do not fit: rank {rank} of {world}")
    return DistEnv(rank=rank, world_size=world, local_rank=local, init_method=method,
                   local_world_size=here)


def init(env: DistEnv, device: torch.device) -> None:
    """Join the process group (NCCL for CUDA, gloo for the CPU) when the job has several ranks."""
    if not env.distributed or dist.is_initialized():
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, init_method=env.init_method or None,
                            rank=env.rank, world_size=env.world_size, timeout=_TIMEOUT)


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def all_mean(values: torch.Tensor) -> torch.Tensor:
    """The mean over ranks of a small tensor (the tensor itself in a single process)."""
    if dist.is_available() and dist.is_initialized():
        values = values.clone()
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        values /= dist.get_world_size()
    return values


def max_rank(value: int, device: torch.device) -> int:
    """The largest of the ranks' small ``value`` (``value`` itself in a single process): one
    small all-reduce, so every rank must call it at the same step."""
    if dist.is_available() and dist.is_initialized():
        t = torch.tensor([float(value)], device=device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return int(t.item())
    return value


def gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` in rank order (``[obj]`` in a single process).

    Used for per-rank state (RNG, stream position) that rank 0 writes into a checkpoint.
    """
    if dist.is_available() and dist.is_initialized():
        out: list[Any] = [None] * dist.get_world_size()
        dist.all_gather_object(out, obj)
        return out
    return [obj]


def broadcast_buffers(module: torch.nn.Module, src: int = 0) -> None:
    """Copy rank ``src``'s buffers (BatchNorm running statistics) to every rank.

    DDP does this at the start of every forward, so the ranks' buffers differ only by their
    last forward; syncing before saving or returning changes nothing in the training itself.
    """
    if dist.is_available() and dist.is_initialized():
        for buf in module.buffers():
            dist.broadcast(buf, src=src)
