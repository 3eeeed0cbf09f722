"""One optimiser step and its parts: the task DDP wraps (:class:`PoseTask`), the optimiser
and schedule of a stage, the autocast dtype and fp16's gradient scaler, ``torch.compile``,
the seeding, and :func:`train_one_step`.

The model and the loss sit in one module (:class:`PoseTask`) so that under DDP the learned
loss weights are all-reduced like every other parameter.
"""

from __future__ import annotations

import math
import random
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from msapr.config.errors import MsaprError
from msapr.config.run import TrainConfig
from msapr.geometry.pose_torch import orientation_error_deg, position_error
from msapr.train import distributed
from msapr.train.plan import StagePlan
from torch import nn


class NonFiniteLoss(MsaprError):
    """The loss became NaN or infinite; training stopped."""


class PoseTask(nn.Module):
    """The model and its loss in one module: what DDP wraps and the optimiser steps."""

    def __init__(self, model: nn.Module, criterion: nn.Module):
        super().__init__()
        self.model = model
        self.criterion = criterion

    def forward(self, images: torch.Tensor, position: torch.Tensor, orientation: torch.Tensor,
                scene: torch.Tensor) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """images float (B, 3, H, W) in [0, 1]; position (B, 3); orientation (B, 4) w-first
        c2w; scene (B,) the model's index, used for selection. Returns (outputs, loss terms)."""
        outputs = self.model(images, scene=scene)
        # The loss in float32 even under autocast: s_x, s_q and the norms are tiny.
        with torch.autocast(images.device.type, enabled=False):
            full = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v)
                    for k, v in outputs.items()}
            terms = self.criterion(full, position.float(), orientation.float(), scene)
        return outputs, terms


def build_optimizer(params: Sequence[nn.Parameter], cfg: TrainConfig) -> torch.optim.Adam:
    """Adam as the paper (betas 0.9/0.999, eps 1e-10) with the reference's optional L2 decay."""
    return torch.optim.Adam(params, lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), eps=cfg.eps,
                            weight_decay=cfg.weight_decay)


def build_scheduler(optimizer: torch.optim.Optimizer, plan: StagePlan):
    """The stage's decays (``plan.milestones``, stage steps), stepped once per optimiser
    step; ``None`` without decays."""
    if not plan.milestones:
        return None
    return torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=plan.milestones,
                                                gamma=plan.cfg.train.lr_gamma)


def amp_dtype(cfg: TrainConfig) -> torch.dtype | None:
    """The autocast dtype of ``train.amp`` (None: full precision); bf16 and fp16 run on CPUs
    and GPUs (fp16 for GPUs without bf16, with a gradient scaler: :func:`build_scaler`)."""
    return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(cfg.amp)


def build_scaler(cfg: TrainConfig, device: torch.device) -> torch.amp.GradScaler | None:
    """fp16's gradient scaler (``None`` for the other ``train.amp`` values): the loss is
    scaled so that small gradients survive float16, and a step whose gradients overflow is
    skipped (its optimiser update left out) while the scale backs off."""
    return torch.amp.GradScaler(device.type) if cfg.amp == "fp16" else None


# What torch.compile uses for train.compile; tests swap in a backend that needs no compiler.
COMPILE_BACKEND = "inductor"


def compile_task(task: nn.Module) -> nn.Module:
    """``torch.compile`` of the task for the training steps; the task itself (what
    checkpoints save) stays unwrapped, so its state_dict has no ``_orig_mod.`` names."""
    return torch.compile(task, backend=COMPILE_BACKEND)


def step_scheduler(scheduler: Any) -> None:
    """One step of the schedule, whether or not the scaler skipped the optimiser's: the
    decays stay on their steps (torch warns about an order it cannot see then)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler\.step\(\)`")
        scheduler.step()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (code may use the global one)
    torch.manual_seed(seed)


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v)
            for k, v in batch.items()}


def train_one_step(task: nn.Module, optimizer: torch.optim.Optimizer, batch: dict[str, Any], *,
                   step: int, amp: torch.dtype | None = None, grad_clip: float = 0.0,
                   check: bool = True, scaler: torch.amp.GradScaler | None = None
                   ) -> tuple[list[str], torch.Tensor]:
    """One optimiser step on a float batch (already augmented, on the device).

    ``task`` is a :class:`PoseTask` or DDP around one. Returns the names and values (one
    tensor on the device, averaged over ranks) of the step's loss terms, the batch's median
    position / orientation errors (ground-truth scene selected), with clipping the gradient
    norm and with a ``scaler`` (fp16) ``skipped_steps``, 1 when the scaler skipped this
    step's update. ``check``: bring the loss to the host and raise :class:`NonFiniteLoss`
    (on every rank) before a non-finite update; without it nothing waits on the device.
    """
    images = batch["image"]
    with torch.autocast(images.device.type, dtype=amp or torch.float32, enabled=amp is not None):
        outputs, terms = task(images, batch["position"], batch["orientation"], batch["scene"])
    names, values = _step_values(outputs, terms, batch)
    if check:
        raise_if_not_finite(names, values.cpu(), step)
    optimizer.zero_grad(set_to_none=True)
    if scaler is None:
        terms["loss"].backward()
    else:
        scaler.scale(terms["loss"]).backward()
    extra: dict[str, torch.Tensor] = {}
    if grad_clip > 0:
        extra["grad_norm"] = _clip(optimizer, grad_clip, scaler)
    if scaler is None:
        optimizer.step()
    else:
        extra["skipped_steps"] = _scaled_step(optimizer, scaler)
    if extra:
        names += list(extra)
        values = torch.cat([values, torch.stack(list(extra.values())).to(values.device)])
    return names, values


def _step_values(outputs: dict[str, torch.Tensor], terms: dict[str, torch.Tensor],
                 batch: dict[str, Any]) -> tuple[list[str], torch.Tensor]:
    """The step's scalar loss terms and its batch medians, averaged over ranks."""
    with torch.no_grad():
        pos_err = position_error(outputs["position"].float(), batch["position"]).median()
        ori_err = orientation_error_deg(outputs["orientation"].float(),
                                        batch["orientation"]).median()
        names = [k for k, v in terms.items() if torch.is_tensor(v) and v.numel() == 1]
        values = torch.stack([terms[k].detach().float().reshape(()) for k in names]
                             + [pos_err, ori_err])
        values = distributed.all_mean(values)
    return [*names, "position_error", "orientation_error"], values


def _clip(optimizer: torch.optim.Optimizer, grad_clip: float,
          scaler: torch.amp.GradScaler | None) -> torch.Tensor:
    """Clip the gradients (unscaled first under fp16) to ``grad_clip``; their norm before.
    A step the scaler skips has a non-finite norm, logged as 0 (``skipped_steps`` counts it)
    so that the window's check does not take it for a diverged loss."""
    if scaler is not None:
        scaler.unscale_(optimizer)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    norm = torch.nn.utils.clip_grad_norm_(params, grad_clip).detach().float()
    if scaler is not None:
        norm = torch.where(torch.isfinite(norm), norm, torch.zeros_like(norm))
    return norm


def _scaled_step(optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler
                 ) -> torch.Tensor:
    """The scaler's step and update; 1 when it skipped the update (gradients not finite on
    some device), else 0, as a device tensor (no wait on the host)."""
    scaler.step(optimizer)
    # The scaler's own record of this step's overflow; it is cleared by update().
    found = torch.stack([f.float().reshape(()) for f in
                         scaler._found_inf_per_device(optimizer).values()]).sum()
    scaler.update()
    return (found > 0).float()


def raise_if_not_finite(names: list[str], values: torch.Tensor, step: int) -> None:
    """Raise :class:`NonFiniteLoss` when a (host) value of the step or window is not finite."""
    stats = dict(zip(names, values.tolist(), strict=False))
    if all(math.isfinite(v) for v in stats.values()):
        return
    shown = ", ".join(f"{k} {v:.4g}" for k, v in stats.items())
    raise NonFiniteLoss(
        f"the loss is not finite at step {step} ({shown}); the last checkpoint holds the "
        "weights before it. Lower train.lr, set train.grad_clip (e.g. 1.0), turn train.amp "
        "off, or check the data (msapr verify)"
    )
