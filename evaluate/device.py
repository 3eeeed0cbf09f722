"""The device an inference command runs on (``--device``)."""

from __future__ import annotations

import torch
from msapr.config.errors import MsaprError


def resolve_device(device: str) -> torch.device:
    """``auto``: the first CUDA device when there is one, else the CPU; anything else is
    passed to torch, with a clear error when it names no device."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except RuntimeError:
        raise MsaprError(
            f"--device {device!r} is not a torch device (try cpu, cuda, cuda:1)") from None
