"""A trained MS-Transformer made faster for inference: BatchNorm folded into the convolutions,
and optionally bfloat16 weights.

:func:`for_inference` returns a new model (the one given is left as it is) that computes the
same function in eval mode:

* every BatchNorm of the EfficientNet trunk that follows a convolution is folded into it
  (``w' = w * gamma / sqrt(var + eps)``, ``b' = beta + (b - mean) * gamma / sqrt(var + eps)``),
  which removes a full pass over each feature map; the outputs agree with the unfolded model
  to float rounding;
* ``dtype=torch.bfloat16`` also casts the backbone, the transformers and the scene
  classifier to bfloat16: on CPUs with bf16 units (AVX512-BF16, AMX) and on GPUs their
  matrix products run several times faster than in float32, without autocast's per-call
  weight casts. Inputs are normalised in float32 and cast; the pose heads stay float32 (a
  bf16 coordinate of 50 m is only good to a quarter of a metre), so the cost is the rounding
  of the features: single poses move by centimetres, per-scene medians by a few percent
  (docs/model.md), so evaluate in fp32 what you report.

The result is for inference only (``train()`` on it raises nothing, but it has no
BatchNorm left to train); its ``state_dict`` differs from a checkpoint's.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def fold_batchnorm(model: nn.Module) -> int:
    """Fold, in place, each trunk BatchNorm into the convolution before it (eval-mode
    statistics) and replace it with ``nn.Identity``; returns how many were folded."""
    folded = 0
    for trunk in (m for m in model.modules() if hasattr(m, "conv_bn_pairs")):
        for parent, conv_name, bn_name in trunk.conv_bn_pairs():
            conv, bn = getattr(parent, conv_name), getattr(parent, bn_name)
            if not isinstance(bn, nn.BatchNorm2d):
                continue  # already folded
            with torch.no_grad():
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.bias)
                conv.weight.mul_(scale.view(-1, 1, 1, 1))
                conv.bias = nn.Parameter(bn.bias + (bias - bn.running_mean) * scale)
            setattr(parent, bn_name, nn.Identity())
            folded += 1
    return folded


def for_inference(model: nn.Module, dtype: torch.dtype | str = torch.float32) -> nn.Module:
    """A copy of the MS-Transformer ``model`` in eval mode with BatchNorm folded, its body in
    ``dtype`` (``torch.float32``/``"fp32"`` or ``torch.bfloat16``/``"bf16"``); see the
    module docstring. Call it on the model as loaded (:func:`msapr.train.checkpoint.load_model`),
    after moving it to its device."""
    if isinstance(dtype, str):
        if dtype not in DTYPES:
            raise ValueError(f"precision must be one of {', '.join(DTYPES)}, not {dtype!r}")
        dtype = DTYPES[dtype]
    fast = copy.deepcopy(model).eval()
    fold_batchnorm(fast)
    if dtype != torch.float32:
        for part in (fast.backbone, fast.scene_classifier):
            part.to(dtype)
        for branch in (fast.position, fast.orientation):
            for name, child in branch.named_children():
                if name != "head":
                    child.to(dtype)
    return fast
