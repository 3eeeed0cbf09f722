"""The one device resolver: ``train.device``, ``--device`` of eval, predict and attention."""

from __future__ import annotations

import torch
from msapr.config.errors import MsaprError


def resolve_device(setting: str, *, local_rank: int = 0, option: str = "--device") -> torch.device:
    """``auto``: this process's GPU (``cuda:<local_rank>``, wrapped around the visible
    devices) when CUDA is present, else the CPU; anything else is a torch device name, a
    bare ``cuda`` meaning this process's GPU. ``option`` names the setting in errors."""
    if setting == "auto":
        if not torch.cuda.is_available():
            return torch.device("cpu")
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    try:
        device = torch.device(setting)
    except RuntimeError:
        raise MsaprError(
            f"{option} {setting!r} is not a torch device (try auto, cpu, cuda, cuda:1)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise MsaprError(f"{option} {setting!r}, but this machine has no usable CUDA GPU; "
                             "use cpu (or auto)")
        if device.index is None:
            device = torch.device("cuda", local_rank % torch.cuda.device_count())
    return device
