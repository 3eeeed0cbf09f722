"""The logging window: the sums of each logged value over the steps since the last log step.

The sums stay on the device, so a GPU never waits on the host between log steps; a
checkpoint carries the open window (:meth:`LogWindow.state`), so a resumed run logs the same
first average as an uninterrupted one.
"""

from __future__ import annotations

from typing import Any

import torch
from msapr.train.step import raise_if_not_finite


class LogWindow:
    """The open window: ``names`` of the values, their ``sum`` (a device tensor, ``None``
    while empty), the ``steps`` summed and ``t0``, the display time it opened at."""

    def __init__(self, t0: float):
        self.names: list[str] = []
        self.sum: torch.Tensor | None = None
        self.steps, self.t0 = 0, t0

    def load_state(self, state: dict[str, Any] | None, device: torch.device) -> None:
        """Continue the window a checkpoint carried (``None``: none was open)."""
        if state is not None:
            self.sum, self.names = state["sum"].to(device), list(state["names"])
            self.steps, self.t0 = int(state["steps"]), self.t0 - float(state.get("seconds", 0.0))

    def state(self, now: float) -> dict[str, Any] | None:
        """What a checkpoint keeps of the open window (``None`` when empty)."""
        if self.sum is None:
            return None
        return {"names": list(self.names), "sum": self.sum.detach().cpu(),
                "steps": self.steps, "seconds": now - self.t0}

    def add(self, names: list[str], values: torch.Tensor) -> None:
        self.names = names
        self.sum = values if self.sum is None else self.sum + values
        self.steps += 1

    def check(self, step: int) -> None:
        """Raise :class:`~msapr.train.step.NonFiniteLoss` when a sum so far is not finite
        (``step``: the last step summed)."""
        if self.sum is not None:
            raise_if_not_finite(self.names, self.sum.cpu(), step)

    def close(self, now: float) -> tuple[dict[str, float], int, float]:
        """The window's means, step count and seconds; a new window opens at ``now``."""
        means = dict(zip(self.names, (self.sum.cpu() / self.steps).tolist(), strict=True))
        steps, seconds = self.steps, now - self.t0
        self.sum, self.steps, self.t0 = None, 0, now
        return means, steps, seconds
