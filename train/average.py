"""A moving average of the weights (``train.ema_decay``): the model a run hands on.

After every optimiser step the average moves towards the trained weights,
``avg <- avg + (w - avg) * (1 - d)``, with ``d = min(ema_decay, (1 + n) / (10 + n))`` after
``n`` updates: the early average follows the weights closely and its memory grows with the
run (about the last ``n / 9`` steps), up to ``1 / (1 - ema_decay)`` steps. Floating-point
buffers (BatchNorm's running statistics, the fixed position frames) are averaged the same
way, integer ones copied. The average is what validation scores (so ``best.pt`` is chosen
by it) and what a checkpoint's ``ema`` field holds; :func:`msapr.model.checkpoint.load_model`
(eval, predict, export, attention) and ``--init-from`` take it, ``--resume`` continues both.
Each stage of a recipe starts its own average from the weights it begins with.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn


class WeightAverage:
    """The average of ``model``'s weights, a copy of the module kept in eval mode."""

    def __init__(self, model: nn.Module, decay: float):
        self.decay, self.updates = float(decay), 0
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)

    def rate(self) -> float:
        """The weight kept from the average at the next update."""
        n = self.updates
        return min(self.decay, (1 + n) / (10 + n))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One step towards ``model``'s weights (after an optimiser step)."""
        d = self.rate() if self.updates else 0.0  # the first update copies
        pairs = list(zip(self.module.state_dict().values(), model.state_dict().values(),
                         strict=True))
        floats = [(a, w) for a, w in pairs if a.is_floating_point()]
        if floats:
            torch._foreach_lerp_([a for a, _ in floats], [w for _, w in floats], 1.0 - d)
        for a, w in pairs:
            if not a.is_floating_point():
                a.copy_(w)
        self.updates += 1

    def state_dict(self) -> dict[str, Any]:
        return self.module.state_dict()

    def load_state_dict(self, state: dict[str, Any], updates: int) -> None:
        self.module.load_state_dict(state)
        self.updates = int(updates)
