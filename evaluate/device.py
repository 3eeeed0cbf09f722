"""The device and precision an inference command runs with (``--device``, ``--precision``)."""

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


def inference_model(model: torch.nn.Module, precision: str) -> torch.nn.Module:
    """The loaded ``model`` as inference commands run it (``--precision fp32|bf16``):
    BatchNorm folded, body in that precision (:func:`msapr.model.inference.for_inference`)."""
    from msapr.model.inference import DTYPES, for_inference

    if precision not in DTYPES:
        raise MsaprError(f"--precision {precision!r}: choose {' or '.join(DTYPES)}")
    return for_inference(model, precision)
