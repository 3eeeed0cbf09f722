"""The training loop: one MS-Transformer for every selected scene, stage after stage,
resumable step for step.

:func:`train` is the library entry point (``msapr train`` only wires options to it). A run
trains the stages of its recipe in order (``RunConfig.stages``; a recipe without stages is
one), each from the weights the previous one ended with, each with its own stream,
augmentation, loss, optimiser, schedule and frozen parts, all planned against the data by
:mod:`msapr.train.plan` (what ``msapr train --dry-run`` prints). Each step takes one batch
per rank, augments it on the device, runs the model with the ground-truth scene selected
(paper sec. 3.4), and optimises ``PoseLoss`` (learned or fixed ``s_x``, ``s_q``, plus the
scene NLL) with Adam.

The model and the loss sit in one module (:class:`PoseTask`) so that under DDP the learned
loss weights are all-reduced like every other parameter (REFERENCE sec. 4). A resumed run
restores model, loss weights, optimiser, scheduler, stage, step, every rank's RNG states and
stream position, so it reproduces the losses of an uninterrupted run; a run stopped at the
end of a stage resumes with the next.

Run folder: one stage writes ``RUN/last.pt``, ``RUN/step-*.pt``, ``RUN/best.pt``; several
write each stage's into ``RUN/stage-<name>/`` and keep ``RUN/last.pt`` the newest of all
(``RUN/best.pt`` the final stage's best). ``RUN/metrics.jsonl`` and ``RUN/config.json``
cover the whole run.

Per-step statistics stay on the device and reach the host at log steps (``train.log_every``),
so a GPU never waits on the host mid-window; on a CPU every step is checked, and a
non-finite loss stops the run before its update.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from msapr.config.errors import MsaprError
from msapr.config.run import RunConfig, TrainConfig, run_config_from_dict, stage_configs
from msapr.config.structured import to_dict
from msapr.config.version import MSAPR_VERSION
from msapr.geometry.pose_torch import orientation_error_deg, position_error
from msapr.manifests.baseline import baselines_from_packs
from msapr.model import PoseLoss, build_model
from msapr.model.checkpoint import (
    CheckpointError,
    check_resumable,
    check_weights,
    checkpoint_scenes,
    load_weights,
    read_checkpoint,
    save_checkpoint,
)
from msapr.model.device import resolve_device
from msapr.model.threads import set_threads
from msapr.pipeline.augment import Augmenter, stream_crop
from msapr.pipeline.stream import SceneStream
from msapr.storage import atomic
from msapr.storage.remote import location
from msapr.train import checkpoint, distributed, incremental, tracking
from msapr.train.average import WeightAverage
from msapr.train.display import TrainingDisplay
from msapr.train.plan import StagePlan, plan_stage
from msapr.train.signals import StopSignals
from msapr.train.validation import collect, summarize
from torch import nn

Scene = tuple[str, str]

# Settings a resumed run may change: they decide when things happen or how data is read,
# not what a step computes. Anything else would make the resumed run a different run.
RESUMABLE_CHANGES = {
    "train.steps", "train.epochs", "train.log_every", "train.val_every",
    "train.checkpoint_every", "train.keep_checkpoints", "train.threads", "train.loggers",
    "data.cache_dir", "data.cache_max_gb", "data.io_retries", "data.storage_options",
    "data.verify",
}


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


# ----------------------------------------------------------------------------- building blocks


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
    """The autocast dtype of ``train.amp`` (None: full precision); bf16 runs on CPUs and GPUs."""
    return torch.bfloat16 if cfg.amp == "bf16" else None


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (code may use the global one)
    torch.manual_seed(seed)


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v)
            for k, v in batch.items()}


def train_one_step(task: nn.Module, optimizer: torch.optim.Optimizer, batch: dict[str, Any], *,
                   step: int, amp: torch.dtype | None = None, grad_clip: float = 0.0,
                   check: bool = True) -> tuple[list[str], torch.Tensor]:
    """One optimiser step on a float batch (already augmented, on the device).

    ``task`` is a :class:`PoseTask` or DDP around one. Returns the names and values (one
    tensor on the device, averaged over ranks) of the step's loss terms, the batch's median
    position / orientation errors (ground-truth scene selected) and, with clipping, the
    gradient norm. ``check``: bring the loss to the host and raise :class:`NonFiniteLoss`
    (on every rank) before a non-finite update; without it nothing waits on the device.
    """
    images = batch["image"]
    with torch.autocast(images.device.type, dtype=amp or torch.float32, enabled=amp is not None):
        outputs, terms = task(images, batch["position"], batch["orientation"], batch["scene"])
    with torch.no_grad():
        pos_err = position_error(outputs["position"].float(), batch["position"]).median()
        ori_err = orientation_error_deg(outputs["orientation"].float(),
                                        batch["orientation"]).median()
        names = [k for k, v in terms.items() if torch.is_tensor(v) and v.numel() == 1]
        values = torch.stack([terms[k].detach().float().reshape(()) for k in names]
                             + [pos_err, ori_err])
        values = distributed.all_mean(values)
    names += ["position_error", "orientation_error"]
    if check:
        raise_if_not_finite(names, values.cpu(), step)
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    if grad_clip > 0:
        params = [p for g in optimizer.param_groups for p in g["params"]]
        norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
        names.append("grad_norm")
        values = torch.cat([values, norm.detach().float().reshape(1).to(values.device)])
    optimizer.step()
    return names, values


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


# ----------------------------------------------------------------------------- the run


def _check_resume_config(saved: RunConfig, given: RunConfig | None) -> RunConfig:
    if given is None:
        return saved
    a, b = _flatten(to_dict(saved)), _flatten(to_dict(given))

    def known(key: str) -> bool:  # a table's keys ("data.storage_options.X") go with it
        return key in RESUMABLE_CHANGES or key.startswith("data.storage_options.")

    def resumable(key: str) -> bool:  # "train.steps", or a stage's: "stages.<name>.train.steps"
        return known(key) or (key.startswith("stages.") and known(key.split(".", 2)[-1]))

    changed = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k) and not resumable(k))
    if changed:
        shown = "; ".join(f"{k}: saved {a.get(k)!r}, given {b.get(k)!r}" for k in changed[:5])
        raise MsaprError(
            f"--resume cannot change {', '.join(changed)} ({shown}). A resumed run keeps its "
            f"settings except {', '.join(sorted(RESUMABLE_CHANGES))}; to train with other "
            "settings from these weights start a new run with --init-from RUN/last.pt"
        )
    return given


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dotted keys of a config dict; stages as ``stages.<name>.<section>.<key>`` (their
    order as ``stages.order``)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if key == "stages":
            out["stages.order"] = [st["name"] for st in v]
            for st in v:
                out.update(_flatten(st["overrides"], f"stages.{st['name']}."))
        elif isinstance(v, dict) and v and all(isinstance(x, str) for x in v) and key != (
                "data.weights"):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _scene_dicts(scenes: Sequence[Scene]) -> list[dict[str, str]]:
    return [{"dataset": d, "scene": s} for d, s in scenes]


def train_stream(cfg: RunConfig, packs: Sequence[Path], env: distributed.DistEnv
                 ) -> SceneStream:
    """A stage's training stream: the crop cut in the loader's workers (random or central,
    as the recipe says), so packs whose images differ in size train together."""
    tc, ac = cfg.train, cfg.augment
    return SceneStream(packs, cfg.data, split="train", part="train", batch_size=tc.batch_size,
                       seed=tc.seed, rank=env.rank, world_size=env.world_size,
                       mode="infinite", image_size=ac.crop, crop=stream_crop(ac, train=True),
                       resize_short=ac.resize_short, crop_shift=ac.crop_shift,
                       crop_turn_fov=ac.crop_turn_fov)


def plan_run(run_cfg: RunConfig, packs: Sequence[Path], env: distributed.DistEnv
             ) -> tuple[list[StagePlan], list[SceneStream]]:
    """Every stage's plan and its (not yet started) training stream."""
    plans, streams = [], []
    for i, (name, cfg) in enumerate(stage_configs(run_cfg)):
        stream = train_stream(cfg, packs, env)
        plans.append(plan_stage(i, name, cfg, stream, env.world_size))
        streams.append(stream)
    return plans, streams


def train(run_cfg: RunConfig | None, packs: Sequence[Path], out: Path, *, resume: bool = False,
          init_from: Path | None = None, progress: bool = True,
          on_batch: Callable[[int, dict[str, Any]], None] | None = None,
          on_finish: Callable[[PoseTask], None] | None = None) -> Path:
    """Train (or resume) a run in ``out`` on the packs; returns ``out/last.pt``.

    ``run_cfg`` is the resolved config (``None`` with ``resume``: the saved one). With
    ``resume`` the run continues from ``out/last.pt`` exactly; with ``init_from`` a new run
    starts from another checkpoint's weights, adding queries for scenes it did not know.
    Under torchrun every rank calls this; only rank 0 writes. ``on_batch(step, batch)`` sees
    each rank's uint8 batch before augmentation and ``on_finish(task)`` the trained
    :class:`PoseTask` (model and loss) on every rank: hooks for tests and tools.
    """
    env = distributed.detect()
    # Rank 0 alone writes the run, so it alone holds the run's lock: a second `msapr train`
    # into the same folder is refused before it reads or writes anything there.
    with checkpoint.run_lock(Path(out)) if env.is_main else contextlib.nullcontext():
        saved = resume_checkpoint(Path(out) / "last.pt") if resume else None
        if saved is not None:
            cfg_device = run_config_from_dict(saved["config"]).train.device
        else:
            cfg_device = run_cfg.train.device if run_cfg is not None else "auto"
        device = resolve_device(cfg_device, local_rank=env.local_rank, option="train.device")
        # Compute threads from the CPUs this process may use, before anything runs.
        sized = run_cfg if run_cfg is not None or saved is None else run_config_from_dict(
            saved["config"])
        if sized is not None:
            set_threads(sized.train.threads, workers=sized.data.workers)
        owns_group = env.distributed and not torch.distributed.is_initialized()
        distributed.init(env, device)
        try:
            with StopSignals() as stop:
                run = _Run(run_cfg, list(packs), Path(out), env, device,
                           saved=saved, init_from=init_from, progress=progress,
                           on_batch=on_batch)
                run.stop = stop
                task = run.run()
            distributed.broadcast_buffers(task)
            if on_finish is not None:
                on_finish(task)
            distributed.barrier()
            return run.last
        finally:
            if owns_group:
                distributed.shutdown()


def resume_checkpoint(path: Path) -> dict[str, Any]:
    """``RUN/last.pt`` checked for ``--resume``: every field it reads has its type, and the
    weights are finite (:mod:`msapr.model.checkpoint`'s one validator)."""
    saved = read_checkpoint(path)
    check_resumable(saved, path)
    check_weights(saved, path)
    window = saved.get("window")
    if window is not None and not (
            isinstance(window, dict) and isinstance(window.get("names"), list)
            and torch.is_tensor(window.get("sum"))
            and window["sum"].numel() == len(window["names"])):
        raise CheckpointError(f"checkpoint {path}: field 'window' is not a logging window "
                              "(names, sum, steps); use another checkpoint of the run")
    return saved


class _Run:
    """The state a run carries across its stages."""

    def __init__(self, run_cfg: RunConfig | None, packs: list[Path], out: Path,
                 env: distributed.DistEnv, device: torch.device, *,
                 saved: dict[str, Any] | None, init_from: Path | None, progress: bool,
                 on_batch: Callable[[int, dict[str, Any]], None] | None):
        resume = saved is not None
        if resume and init_from is not None:
            raise MsaprError("--resume continues a run, --init-from starts a new one: pass one")
        self.out, self.packs, self.env, self.device = out, packs, env, device
        self.last = out / "last.pt"
        if resume:
            run_cfg = _check_resume_config(run_config_from_dict(saved["config"]), run_cfg)
        elif self.last.exists():
            raise MsaprError(f"{out} already holds a run ({self.last}); pass --resume to "
                             "continue it or choose another --out")
        if run_cfg is None:
            raise MsaprError("train() needs a RunConfig unless it resumes")
        self.saved, self.on_batch, self.progress = saved, on_batch, progress
        self.source = saved if saved is not None else (
            read_checkpoint(init_from) if init_from is not None else None)
        self.source_path = self.last if resume else init_from
        if init_from is not None:
            check_weights(self.source, init_from)
        if init_from is not None:
            src_cfg = run_config_from_dict(self.source["config"])
            if src_cfg.model != run_cfg.model:  # the architecture comes with the weights
                run_cfg = dataclasses.replace(run_cfg, model=src_cfg.model)
        self.run_cfg, self.init_from = run_cfg, init_from
        # Folders or URLs (s3://bucket/pack, ...), from here on one kind of location.
        self.packs = [location(p, run_cfg.data.storage_options) for p in packs]
        for _, cfg in stage_configs(run_cfg):
            cfg.train.validate()
        tracking.trackers(run_cfg.train.loggers)  # a named tracker must be installed
        self.stop: StopSignals | None = None  # set by train(): SIGTERM/SIGUSR1 received
        self.stopped_at: int | None = None  # the step a stop signal ended the run after
        # The same seed on every rank for the model's initial weights (DDP also broadcasts).
        seed_everything(run_cfg.train.seed)
        self.plans, self.streams = plan_run(run_cfg, self.packs, env)
        self.multi = len(self.plans) > 1

    # ------------------------------------------------------------------ setup

    def _model(self) -> tuple[nn.Module, list[Scene]]:
        data_scenes: list[Scene] = [tuple(s) for s in self.streams[0].scenes]
        cfg = self.run_cfg
        if self.source is not None:
            old = checkpoint_scenes(self.source)
            model = build_model(cfg.model, num_scenes=len(old), load_backbone_weights=False)
            # --resume continues the weights as trained, --init-from takes their average.
            load_weights(model, self.source, self.source_path, averaged=self.saved is None)
            scenes = old if self.saved is not None else incremental.add_scenes(
                model, old, data_scenes)
            new = scenes[len(old):] if self.saved is None else []
        else:
            model = build_model(cfg.model, num_scenes=len(data_scenes))
            scenes = new = data_scenes
        if cfg.model.position_frame == "scene" and new:  # fixed once, when a scene joins
            selection = self.streams[0].selection
            at = {s: i for i, s in enumerate(data_scenes)}
            model.set_position_frames([scenes.index(s) for s in new],
                                      [selection.positions(at[s]) for s in new])
        return model, scenes

    def _stage_dir(self, plan: StagePlan) -> Path:
        return self.out / f"stage-{plan.name}" if self.multi else self.out

    def run(self) -> PoseTask:
        env, saved = self.env, self.saved
        # Under the run's lock no write of this run is in progress: a temporary file here
        # was left by a killed process and would otherwise stay for good.
        stale = checkpoint.remove_stale_temps(self.out) if env.is_main else []
        model, self.model_scenes = self._model()
        start, step0 = 0, 0
        if saved is not None:
            where = saved.get("stage") or {"index": 0, "step": int(saved["step"])}
            start, done = int(where["index"]), int(where["step"])
            step0 = int(saved["step"]) - done
            if done >= self.plans[start].steps and start + 1 < len(self.plans):
                step0 += done
                start, saved = start + 1, None  # that stage is finished: the next starts
        totals = [p.steps for p in self.plans]
        if env.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic.write_json(self.out / "config.json", indent=2, obj={
                "config": to_dict(self.run_cfg), "scenes": _scene_dicts(self.model_scenes),
                "msapr_version": MSAPR_VERSION, "world_size": env.world_size,
                "packs": [str(p) for p in self.packs],
                "stages": [p.describe() for p in self.plans],
                "total_steps": sum(totals),
                "init_from": str(self.init_from) if self.init_from else None,
            })
        self.log = (tracking.open_loggers(
            self.out, self.run_cfg, resume_step=int(self.saved["step"]) if self.saved else None)
                    if env.is_main else None)
        self.bar = TrainingDisplay(step0 + sum(totals[start:]), int(self.saved["step"])
                            if self.saved else 0, enabled=env.is_main and self.progress)
        if stale:
            self.bar.message(f"removed {len(stale)} temporary file(s) that interrupted writes "
                             f"left in {self.out}: {', '.join(p.name for p in stale[:3])}")
        task = None
        try:
            for i in range(start, len(self.plans)):
                resumed = saved if i == start else None
                # Learned loss weights carry over on resume and from --init-from into the
                # first stage; a later stage starts from its own loss settings.
                loss_state = resumed if resumed is not None else (
                    self.source if i == 0 and self.init_from is not None else None)
                task = self._stage(self.plans[i], model, step0, resumed, loss_state)
                step0 += self.plans[i].steps
                if self.stopped_at is not None:
                    break
        finally:
            self.bar.close()
            if self.log is not None:
                self.log.close()
        if self.stopped_at is not None:
            self.bar.message(f"stopped by {self.stop.received} after step {self.stopped_at}: "
                             f"wrote {self.last}; run the same command with --resume auto to "
                             "continue")
        return task

    # ------------------------------------------------------------------ one stage

    def _stage(self, plan: StagePlan, model: nn.Module, step0: int,
               saved: dict[str, Any] | None, loss_state: dict[str, Any] | None) -> PoseTask:
        """Train one stage from ``model``'s weights; ``saved``: the checkpoint to resume the
        stage from; ``loss_state``: where the loss weights come from (else the stage's
        settings)."""
        env, device, cfg = self.env, self.device, plan.cfg
        tc = cfg.train
        stream = self.streams[plan.index]
        data_scenes: list[Scene] = [tuple(s) for s in stream.scenes]
        lut = incremental.scene_lut(self.model_scenes, data_scenes).to(device)
        criterion = PoseLoss(cfg.loss)
        if loss_state is not None and loss_state.get("criterion") is not None:
            criterion.load_state_dict(loss_state["criterion"])
        task = PoseTask(model, criterion).to(device)
        layout = torch.channels_last if tc.channels_last else torch.contiguous_format
        task.to(memory_format=layout)
        params = model.freeze(tc.train_only)
        if tc.train_only:
            for p in criterion.parameters():
                p.requires_grad_(False)
        params += [p for p in criterion.parameters() if p.requires_grad]
        optimizer = build_optimizer(params, tc)
        scheduler = build_scheduler(optimizer, plan)
        average = WeightAverage(task.model, tc.ema_decay) if tc.ema_decay > 0 else None

        step, best_score, rank_state = 0, None, None
        if saved is not None:
            step = int((saved.get("stage") or {}).get("step", saved["step"]))
            best_score = saved.get("best_score")
            try:
                optimizer.load_state_dict(saved["optimizer"])
                if scheduler is not None and saved.get("scheduler") is not None:
                    scheduler.load_state_dict(saved["scheduler"])
                if average is not None:
                    average.load_state_dict(saved["ema"], saved["ema_updates"])
            except (ValueError, KeyError, TypeError, RuntimeError, IndexError) as e:
                raise CheckpointError(
                    f"checkpoint {self.last}: field 'optimizer' (or 'scheduler', 'ema') does "
                    f"not fit this stage's parameters ({type(e).__name__}: {e}); the file is "
                    "damaged: use another checkpoint of the run") from None
            if saved.get("world_size", 1) == env.world_size and saved.get("stream"):
                rank_state = {"stream": saved["stream"][env.rank], "rng": saved["rng"][env.rank]}
                stream.load_state_dict(rank_state["stream"])
                stream.skipped_per_shard.update((saved.get("skipped") or [{}] * env.world_size)
                                                [env.rank])
            elif env.is_main:
                print(f"note: {self.last} was written by {saved.get('world_size')} ranks, this "
                      f"run has {env.world_size}: weights and optimiser resume, the data order "
                      "restarts")
        net: nn.Module = task
        if env.distributed:
            net = nn.parallel.DistributedDataParallel(
                task, device_ids=[device.index] if device.type == "cuda" else None)
        # Per-rank, per-stage randomness (dropout) from here on; a resume restores it instead.
        seed_everything(tc.seed + 1_000_003 * env.rank + 7_919 * plan.index + step)
        batches = iter(stream.loader())
        if rank_state is not None:
            checkpoint.restore_rng(rank_state["rng"])  # after the loader drew its worker seeds

        augment = Augmenter(cfg.augment, train=True)
        test_view = Augmenter(cfg.augment, train=False)
        val_stream = None
        validating = tc.val_every > 0 and cfg.data.val_fraction > 0
        if env.is_main and validating:
            val_stream = SceneStream(self.packs, cfg.data, split="train", part="val",
                                     batch_size=tc.batch_size, seed=tc.seed, rank=0,
                                     world_size=1, mode="once", image_size=cfg.augment.crop,
                                     crop="centre", resize_short=cfg.augment.resize_short)
        baselines = (baselines_from_packs(self.packs, data_scenes)
                     if val_stream is not None else {})
        amp = amp_dtype(tc)
        stage_dir = self._stage_dir(plan)
        if env.is_main:
            stage_dir.mkdir(parents=True, exist_ok=True)
            self.bar.message(
                f"{'stage ' + plan.name + ': ' if self.multi else ''}training "
                f"{len(self.model_scenes)} scenes on {device}"
                f"{_threads_text() if device.type == 'cpu' else ''} "
                f"x{env.world_size} (batch "
                f"{tc.batch_size} per rank), steps {step0 + step + 1}..{step0 + plan.steps} "
                f"({plan.epochs:.4g} epochs of {plan.steps_per_epoch}), run {self.out}")

        def make_checkpoint(states: list[dict[str, Any]]) -> dict[str, Any]:
            return {
                "step": step0 + step, "model": task.model.state_dict(),
                **({} if average is None else {"ema": average.state_dict(),
                                               "ema_updates": average.updates}),
                "criterion": task.criterion.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict() if scheduler is not None else None,
                "config": to_dict(self.run_cfg), "scenes": _scene_dicts(self.model_scenes),
                "stage": {"index": plan.index, "name": plan.name, "step": step,
                          "steps": plan.steps},
                "msapr_version": MSAPR_VERSION, "world_size": env.world_size,
                "rng": [s["rng"] for s in states], "stream": [s["stream"] for s in states],
                "best_score": best_score,
                # The open logging window: a resumed run then logs the same first average.
                "window": None if window is None else {
                    "names": list(names), "sum": window.detach().cpu(), "steps": window_steps,
                    "seconds": self.bar.elapsed() - window_t0},
                "skipped": [s["skipped"] for s in states],
            }

        # The statistics of the logging window stay on the device (no host sync per step
        # on a GPU); a CPU checks every step, so a non-finite loss stops before its update.
        per_step_check = device.type == "cpu"
        window: torch.Tensor | None = None
        names: list[str] = []
        window_steps, window_t0 = 0, self.bar.elapsed()
        if saved is not None and saved.get("window") is not None:
            w = saved["window"]
            window, names = w["sum"].to(device), list(w["names"])
            window_steps, window_t0 = int(w["steps"]), window_t0 - float(w.get("seconds", 0.0))
        seen_skips: dict[str, int] = dict(stream.skipped_per_shard)

        def report_skips(gstep: int) -> None:
            """Each shard's samples newly skipped under data.on_error="skip", in the log
            and metrics.jsonl (rank 0's stream)."""
            counts = stream.skipped_per_shard
            new = {sh: n - seen_skips.get(sh, 0) for sh, n in counts.items()
                   if n > seen_skips.get(sh, 0)}
            seen_skips.update(counts)
            if not new or not env.is_main:
                return
            total = sum(counts.values())
            for sh, n in sorted(new.items()):
                self.bar.message(f"step {gstep}: skipped {n} malformed sample(s) of {sh} "
                                 f"({counts[sh]} there, {total} in all so far; "
                                 f"data.on_error=skip): {stream.skipped[-1]}")
            self.log.write({"kind": "skipped", "step": gstep, "stage": plan.name,
                            "shards": dict(sorted(new.items())), "total": total,
                            "last": stream.skipped[-1]})

        stopping = False
        task.train()
        while step < plan.steps:
            step += 1
            gstep = step0 + step
            raw = next(batches)
            while not raw["key"]:  # every sample of the batch was skipped: take the next
                report_skips(gstep)
                raw = next(batches)
            report_skips(gstep)
            if self.on_batch is not None:
                self.on_batch(gstep, raw)
            raw = to_device(raw, device)
            raw["scene"] = lut[raw["scene"]]
            batch = augment(raw, step=gstep, seed=tc.seed * 7919 + env.rank)
            batch["image"] = batch["image"].contiguous(memory_format=layout)
            do_log = gstep % tc.log_every == 0 or step == plan.steps
            do_val = validating and (step % tc.val_every == 0 or step == plan.steps)
            do_ckpt = (tc.checkpoint_every > 0 and step % tc.checkpoint_every == 0) \
                or step == plan.steps
            sync = per_step_check or do_log or do_val or do_ckpt
            if sync and not per_step_check and window is not None:
                raise_if_not_finite(names, window.cpu(), gstep - 1)  # the window so far
            names, values = train_one_step(net, optimizer, batch, step=gstep, amp=amp,
                                           grad_clip=tc.grad_clip, check=sync)
            if scheduler is not None:
                scheduler.step()
            if average is not None:
                average.update(task.model)
            window = values if window is None else window + values
            window_steps += 1

            summary = None
            if do_log:
                now = self.bar.elapsed()
                summary = dict(zip(names, (window.cpu() / window_steps).tolist(), strict=True))
                summary["lr"] = optimizer.param_groups[0]["lr"]
                summary["images_per_s"] = (window_steps * tc.batch_size * env.world_size
                                           / max(now - window_t0, 1e-9))
                if cfg.data.on_error == "skip":
                    summary["skipped"] = sum(stream.skipped_per_shard.values())
                if self.log is not None:
                    self.log.write({"kind": "train", "step": gstep, "stage": plan.name,
                                    **summary, "time": now})
                window, window_steps, window_t0 = None, 0, now
            self.bar.update(gstep, summary)
            # A stop signal: this step's checkpoint becomes the one a requeued run resumes.
            stopping = self._stop_requested(sync)
            if stopping:
                do_ckpt = True
                self.stopped_at = gstep

            # The same decision on every rank (the config is the same); validation itself
            # runs on rank 0 only while the others wait in the next collective.
            if not (do_val or do_ckpt):
                continue
            distributed.broadcast_buffers(task)
            states = distributed.gather_objects(
                {"rng": checkpoint.capture_rng(), "stream": stream.state_dict(),
                 "skipped": dict(stream.skipped_per_shard)})
            if not env.is_main:
                if stopping:
                    break
                continue
            improved = False
            if do_val and val_stream is not None:
                with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                    result = summarize(
                        collect(task.model if average is None else average.module,
                                val_stream.loader(),
                                lambda b: test_view(to_device(b, device), step=0, seed=0),
                                lut, amp),
                        self.model_scenes, baselines)
                self.log.write({"kind": "val", "step": gstep, "stage": plan.name, **result})
                score = result["score"]
                improved = score is not None and (best_score is None or score < best_score)
                if improved:
                    best_score = score
                self.bar.message(_val_line(gstep, result, improved))
            if do_ckpt or improved:
                try:
                    self._save(make_checkpoint(states), plan, stage_dir, periodic=do_ckpt,
                               best=improved)
                except atomic.DiskFullError as e:
                    kept = (f"{self.last} (step {read_checkpoint(self.last)['step']}) is the "
                            "run's newest complete checkpoint: continue with --resume once "
                            "there is room" if self.last.exists() else
                            "no checkpoint of this run was written yet")
                    raise atomic.DiskFullError(f"{e}. {kept}") from None
            if stopping:
                break
        return task

    def _stop_requested(self, sync: bool) -> bool:
        """Whether a stop signal arrived. Under DDP the ranks decide together (any rank's
        signal stops all), at the steps they synchronise anyway (``sync``: every step on a
        CPU, log, validation and checkpoint steps on a GPU)."""
        received = self.stop is not None and self.stop.received is not None
        if not self.env.distributed:
            return received
        return sync and distributed.any_rank(received, self.device)

    def _save(self, ckpt: dict[str, Any], plan: StagePlan, stage_dir: Path, *, periodic: bool,
              best: bool) -> None:
        """Write the stage's checkpoints; RUN/last.pt (and the final stage's best.pt) always
        name the newest."""
        keep = plan.cfg.train.keep_checkpoints
        final = plan.index == len(self.plans) - 1
        if periodic:
            stage_last = checkpoint.write(stage_dir, ckpt, periodic=True, keep=keep)
            if stage_last != self.last:
                atomic.link(stage_last, self.last)
        if best:
            if periodic:
                atomic.link(stage_dir / "last.pt", stage_dir / "best.pt")
            else:
                save_checkpoint(ckpt, stage_dir / "best.pt")
            if self.multi and final:
                atomic.link(stage_dir / "best.pt", self.out / "best.pt")


def _threads_text() -> str:
    n = torch.get_num_threads()
    return f" ({n} thread{'s' if n > 1 else ''})"


def _val_line(step: int, r: dict[str, Any], improved: bool) -> str:
    if not r["n"]:
        return f"val step {step}: no validation frames (data.val_fraction too small?)"
    if r["score"] is None:
        r = {**r, "score": math.nan}
    worst = max(r["scenes"].values(), key=lambda s: s.get("position_ratio", 0), default={})
    text = (f"val step {step}: score {r['score']:.3f} (1 = mean-pose baseline), scene acc "
            f"{r['scene_accuracy']:.3f}, median {r['median_position_m']:.3g} m "
            f"{r['median_orientation_deg']:.3g} deg")
    if "position_ratio" in worst:
        text += (f", worst scene x{worst.get('position_ratio', math.nan):.2f} pos "
                 f"x{worst.get('orientation_ratio', math.nan):.2f} ori of baseline")
    return text + (" (best)" if improved else "")
