"""The one prediction loop, shared by validation during training and by ``msapr eval``.

:func:`run_model` feeds stream batches through a model in eval mode, without gradients, and
yields each prepared batch with the model's outputs and the forward pass's time (CUDA
synchronised); callers keep what they need (arrays for validation, a report's per-image
table for evaluation).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_model(model: torch.nn.Module, batches: Iterable[dict[str, Any]],
              prepare: Callable[[dict[str, Any]], dict[str, Any]], *,
              amp_dtype: torch.dtype | None = None
              ) -> Iterator[tuple[dict[str, Any], dict[str, torch.Tensor], float]]:
    """``(batch, outputs, seconds)`` for each stream batch.

    ``prepare`` turns a uint8 stream batch into the model's input on its device (the
    test-time centre crop, floats in [0, 1]); ``batch`` is that prepared batch. The model
    picks the scene itself (argmax). ``amp_dtype``: run the forward under autocast in that
    dtype. ``seconds``: the forward pass alone, synchronised on CUDA. The model's training
    mode is restored afterwards.
    """
    device = next(itertools.chain(model.parameters(), model.buffers()), torch.empty(0)).device
    was_training = model.training
    model.eval()
    try:
        for raw in batches:
            with torch.inference_mode():
                batch = prepare(raw)
                sync(device)
                t0 = time.perf_counter()
                with torch.autocast(device.type, dtype=amp_dtype or torch.float32,
                                    enabled=amp_dtype is not None):
                    out = model(batch["image"])
                sync(device)
                seconds = time.perf_counter() - t0
            yield batch, out, seconds
    finally:
        model.train(was_training)
