"""Dropout whose random mask is cheap to draw on CPUs.

``F.dropout`` on a CPU tensor draws one float Bernoulli sample per element with the
Mersenne-Twister generator, which costs several times the rest of a small layer
(bench/RESULTS.md, "Figures behind the code's comments"). :func:`keep_mask` instead draws
two 15-bit uniform integers per 32-bit random number and compares them with a threshold: a
weight is dropped with probability ``round(p * 32768) / 32768`` (0.1 becomes 0.100006), and the kept
ones are scaled by ``1 / (1 - p)`` as ``F.dropout`` does. The mask is a ``uint8`` tensor,
because multiplying by it is vectorised where a ``bool`` mask is not. The numbers come from
torch's default CPU generator, so ``torch.manual_seed`` and RNG-state checkpoints cover them.

On other devices :class:`Dropout` is ``F.dropout``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def keep_mask(shape: tuple[int, ...], p: float) -> torch.Tensor:
    """``uint8`` CPU tensor of ``shape``: 1 where an element is kept, 0 (probability
    ``round(p * 32768) / 32768``) where it is dropped."""
    n = 1
    for s in shape:
        n *= s
    r = torch.empty((n + 1) // 2, dtype=torch.int32).random_().view(torch.int16)[:n]
    # random_() fills an int32 with 31 random bits: use 15 from each 16-bit half.
    return (r.bitwise_and_(0x7FFF) >= round(p * 32768)).view(shape).view(torch.uint8)


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """``F.dropout(x, p, training)`` with a cheap mask on CPU."""
    if not training or p == 0.0:
        return x
    if x.device.type != "cpu":
        return F.dropout(x, p, training=True)
    return x * keep_mask(x.shape, p) * (1.0 / (1.0 - p))


class Dropout(nn.Module):
    """``nn.Dropout`` using :func:`dropout`."""

    def __init__(self, p: float = 0.1):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), not {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"
