"""A trained MS-Transformer made faster for inference: BatchNorm folded into the convolutions,
activations fused into them on CPUs, and optionally bfloat16 weights.

:func:`for_inference` returns a new model (the one given is left as it is) that computes the
same function in eval mode:

* every BatchNorm of the EfficientNet trunk that follows a convolution is folded into it
  (``w' = w * gamma / sqrt(var + eps)``, ``b' = beta + (b - mean) * gamma / sqrt(var + eps)``),
  which removes a full pass over each feature map; the outputs agree with the unfolded model
  to float rounding;
* on a CPU with oneDNN, each folded convolution that an activation follows (swish in B0,
  ReLU6 in Lite0: the stem, every expand and depthwise convolution) runs as one oneDNN
  convolution with the activation as its post-op (``torch.ops.mkldnn._convolution_pointwise``,
  the kernel ``torch.compile`` itself emits for this pattern on CPUs), which saves a pass over
  the largest feature maps (its gain: bench/RESULTS.md, "Model"). Where the op is
  missing (another device, a PyTorch built without oneDNN) the convolutions stay unfused;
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
import torch.nn.functional as F
from msapr.config.choices import Precision, check
from torch import nn

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def _trunks(model: nn.Module) -> list[nn.Module]:
    return [m for m in model.modules() if hasattr(m, "conv_bn_sites")]


def fold_batchnorm(model: nn.Module) -> int:
    """Fold, in place, each trunk BatchNorm into the convolution before it (eval-mode
    statistics) and replace it with ``nn.Identity``; returns how many were folded."""
    folded = 0
    for trunk in _trunks(model):
        for parent, conv_name, bn_name, _ in trunk.conv_bn_sites():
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


def _fused_op_runs(dtype: torch.dtype) -> bool:
    """Whether oneDNN's fused convolution + activation runs here in ``dtype`` (not in a
    PyTorch built without oneDNN, nor on a CPU whose oneDNN lacks that dtype)."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        op = torch.ops.mkldnn._convolution_pointwise
        x = torch.ones(1, 2, 3, 3, dtype=dtype).contiguous(memory_format=torch.channels_last)
        w = torch.ones(2, 1, 3, 3, dtype=dtype).contiguous(memory_format=torch.channels_last)
        y = op(x, w, None, [1, 1], [1, 1], [1, 1], 2, "hardtanh", [0.0, 6.0], None)
    except (AttributeError, RuntimeError, NotImplementedError):
        return False
    return float(y.max()) == 6.0


# nn activation -> (oneDNN post-op, its scalars)
_POST_OPS = {nn.SiLU: ("swish", []), nn.ReLU6: ("hardtanh", [0.0, 6.0]), nn.ReLU: ("relu", [])}


class FusedConvActivation(nn.Module):
    """A folded convolution (``nn.Conv2d`` or the trunk's ``Conv2dSame``) and the activation
    after it, as one oneDNN call. CPU tensors only (:func:`fuse_activations` checks)."""

    def __init__(self, conv: nn.Conv2d, activation: nn.Module):
        super().__init__()
        self.conv = conv
        self.post_op, self.scalars = _POST_OPS[type(activation)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.conv
        padding = list(c.padding)
        if getattr(c, "_same", False):  # TensorFlow "same": padded here, as Conv2dSame does
            x = F.pad(x, c._pads(x.shape[-2], x.shape[-1]))
        return torch.ops.mkldnn._convolution_pointwise(
            x, c.weight, c.bias, padding, list(c.stride), list(c.dilation), c.groups,
            self.post_op, self.scalars, None)


def fuse_activations(model: nn.Module) -> int:
    """Replace, in place, each folded trunk convolution and its activation with a
    :class:`FusedConvActivation` (the activation becomes ``nn.Identity``); returns how many.
    Does nothing (returns 0) unless the model is on a CPU with oneDNN's fused op."""
    trunks = _trunks(model)
    param = next((p for t in trunks for p in t.parameters()), None)
    if param is None or param.device.type != "cpu":
        return 0
    if not _fused_op_runs(param.dtype):
        return 0
    fused = 0
    for trunk in trunks:
        for parent, conv_name, bn_name, act_name in trunk.conv_bn_sites():
            act = getattr(parent, act_name) if act_name else None
            if (act is None or type(act) not in _POST_OPS
                    or not isinstance(getattr(parent, bn_name), nn.Identity)):
                continue  # no activation, or BatchNorm not folded
            setattr(parent, conv_name, FusedConvActivation(getattr(parent, conv_name), act))
            setattr(parent, act_name, nn.Identity())
            fused += 1
    return fused


def for_inference(model: nn.Module, dtype: torch.dtype | str = torch.float32) -> nn.Module:
    """A copy of the MS-Transformer ``model`` in eval mode with BatchNorm folded (and, on a
    CPU, the activations fused into the convolutions), its body in
    ``dtype`` (``torch.float32``/``"fp32"`` or ``torch.bfloat16``/``"bf16"``); see the
    module docstring. Call it on the model as loaded (:func:`msapr.model.checkpoint.load_model`),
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
    fuse_activations(fast)
    return fast


def inference_model(model: torch.nn.Module, precision: str) -> torch.nn.Module:
    """The loaded ``model`` as inference commands run it (``--precision fp32|bf16``):
    BatchNorm folded, body in that precision (:func:`msapr.model.inference.for_inference`)."""
    check(Precision, precision, "--precision")
    return for_inference(model, precision)
