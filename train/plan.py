"""A run's plan, resolved against the data: per stage its steps, epochs, learning-rate
decays (in steps and in epochs), what trains, and how often each scene is drawn.

The training loop runs exactly this plan, and ``msapr train --dry-run`` prints it, so what a
dry run says is what the run does. An epoch is one pass over the selected training part as
the mixing defines it: ``data.epoch_samples`` draws (by default the fewest in which every
scene is drawn, in expectation, as often as it has frames: with uniform mixing every scene as
often as the largest has frames, the reference's ``equalize_scenes``), at the global batch
size, rounded up to whole steps. Decays fall on epoch boundaries when the schedule is in
epochs (``train.lr_step_epochs``), every ``train.lr_step`` steps otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from msapr.config.run import RunConfig
from msapr.config.structured import ConfigError
from msapr.model import build_model
from msapr.pipeline.augment import has_jitter
from torch import nn

Scene = tuple[str, str]


@dataclass
class StagePlan:
    """One stage as it will run. ``steps_per_epoch``: optimiser steps in an epoch on every
    rank; ``milestones``: stage steps after which the learning rate is multiplied by
    ``lr_gamma``."""

    index: int
    name: str
    cfg: RunConfig  # the stage's settings (no stages of its own)
    steps: int
    steps_per_epoch: int
    epoch_samples: int
    milestones: list[int]
    world_size: int
    scenes: list[dict[str, Any]]

    @property
    def epochs(self) -> float:
        return self.steps / self.steps_per_epoch

    def describe(self, model: nn.Module | None = None) -> dict[str, Any]:
        """The JSON of ``msapr train --dry-run --json`` for this stage (docs/train.md).
        ``model``: the model with this stage's freezing applied (:func:`stage_model`), for
        the frozen parts and the trainable parameter count."""
        tc, lc, ac = self.cfg.train, self.cfg.loss, self.cfg.augment
        out = {
            "name": self.name,
            "epochs": round(self.epochs, 6),
            "steps": self.steps,
            "steps_per_epoch": self.steps_per_epoch,
            "batch_size": tc.batch_size,
            "global_batch_size": tc.batch_size * self.world_size,
            "lr": tc.lr,
            "lr_milestones_steps": self.milestones,
            "lr_milestones_epochs": [round(m / self.steps_per_epoch, 6)
                                     for m in self.milestones],
            "lr_gamma": tc.lr_gamma,
            "weight_decay": tc.weight_decay,
            "crop": ac.train_crop,
            "color_jitter": ([ac.brightness, ac.contrast, ac.saturation, ac.hue]
                             if has_jitter(ac) else [0.0, 0.0, 0.0, 0.0]),
            # With learned weights s_x, s_q are their initial values; fixed, they are the
            # weights of L_x and L_q (loss.beta_x, loss.beta_q), as the reference names them.
            "loss": ({"s_x": lc.s_x, "s_q": lc.s_q, "learned": True} if lc.learn_weights
                     else {"s_x": lc.beta_x, "s_q": lc.beta_q, "learned": False}),
            "scenes": self.scenes,
        }
        if model is not None:
            out["frozen"] = list(model.frozen)
            out["trainable_parameters"] = sum(p.numel() for p in model.parameters()
                                              if p.requires_grad)
        return out


# What one stage may plan: more steps than any run takes, and more decays than leave a
# learning rate; a plan past them is an error, never a list that fills the memory.
MAX_STAGE_STEPS = 10**9
MAX_DECAYS = 10_000


def _decay_period(cfg: RunConfig, steps_per_epoch: int) -> float | None:
    """Stage steps between decays (None: no decays)."""
    tc = cfg.train
    if tc.lr_step_epochs > 0:
        return tc.lr_step_epochs * steps_per_epoch
    return float(tc.lr_step) if tc.lr_step > 0 else None


def milestones(cfg: RunConfig, steps: int, steps_per_epoch: int) -> list[int]:
    """Stage steps after which the learning rate decays (those before the stage's end)."""
    period = _decay_period(cfg, steps_per_epoch)
    if period is None:
        return []
    out, k = [], 1
    while round(k * period) < steps:
        out.append(round(k * period))
        k += 1
    return out


def _stage_steps(name: str, cfg: RunConfig, spe: int) -> int:
    """The stage's steps (from ``train.epochs`` when set), refused past
    :data:`MAX_STAGE_STEPS` (epochs before they are rounded, so no size overflows)."""
    tc = cfg.train
    planned = tc.epochs * spe if tc.epochs > 0 else tc.steps
    if planned > MAX_STAGE_STEPS:
        given = (f"train.epochs={tc.epochs:g} makes {planned:.6g} steps ({spe} per epoch), "
                 "which is" if tc.epochs > 0 else f"train.steps={tc.steps} is")
        raise ConfigError(f"{_stage(name)}{given} more than the {MAX_STAGE_STEPS} steps a "
                          "stage may plan; give fewer (--steps, --epochs or --set)")
    return max(1, math.ceil(planned - 1e-9)) if tc.epochs > 0 else tc.steps


def _check_decays(name: str, cfg: RunConfig, steps: int, spe: int) -> None:
    """An error when the stage would decay its learning rate more than :data:`MAX_DECAYS`
    times (checked before the milestones are listed)."""
    period = _decay_period(cfg, spe)
    if period is not None and steps / period > MAX_DECAYS:
        tc = cfg.train
        every = (f"train.lr_step_epochs={tc.lr_step_epochs:g}" if tc.lr_step_epochs > 0
                 else f"train.lr_step={tc.lr_step}")
        raise ConfigError(
            f"{_stage(name)}{every} decays the learning rate about {int(steps / period)} "
            f"times in {steps} steps, more than the {MAX_DECAYS} decays a stage may plan; "
            "decay less often, or train fewer steps")


def _stage(name: str) -> str:
    return "" if name == "main" else f"stage {name!r}: "


def plan_stage(index: int, name: str, cfg: RunConfig, stream, world_size: int) -> StagePlan:
    """The plan of one stage from its settings and its training stream (whose selection,
    mixing and epoch define the counts); a :class:`ConfigError` past the limits of a plan."""
    spe = stream.batches_per_epoch
    steps = _stage_steps(name, cfg, spe)
    _check_decays(name, cfg, steps, spe)
    n = [s.n for s in stream.selection.scenes]
    scenes = [{"dataset": d, "scene": s, "n_train": k, "p": round(p, 12),
               "draws_per_epoch": round(p * stream.epoch_samples, 3)}
              for (d, s), k, p in zip(stream.scenes, n, stream.probs, strict=True)]
    return StagePlan(index, name, cfg, steps, spe, stream.epoch_samples,
                     milestones(cfg, steps, spe), world_size, scenes)


def stage_model(cfg: RunConfig, num_scenes: int) -> nn.Module:
    """A model of the stage's architecture with its freezing applied (random weights, no
    backbone file read): what the dry run counts and lists."""
    with torch.random.fork_rng(devices=[]):
        model = build_model(cfg.model, num_scenes, load_backbone_weights=False)
    model.freeze(cfg.train.train_only)
    return model
