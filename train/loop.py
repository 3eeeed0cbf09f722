"""The training loop: one MS-Transformer for every selected scene, resumable step for step.

:func:`train` is the library entry point (``msapr train`` only wires options to it). Each step
takes one batch per rank from the training stream, augments it on the device, runs the model
with the ground-truth scene selected (paper sec. 3.4), and optimises
``PoseLoss`` (learned ``s_x``, ``s_q`` plus the scene NLL) with Adam.

The model and the loss sit in one module (:class:`PoseTask`) so that under DDP the learned
loss weights are all-reduced like every other parameter (REFERENCE sec. 4). A resumed run
restores model, loss weights, optimiser, scheduler, step, every rank's RNG states and stream
position, so it reproduces the losses of an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import math
import random
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from msapr.config.errors import MsaprError
from msapr.config.run import RunConfig, TrainConfig, run_config_from_dict
from msapr.config.structured import to_dict
from msapr.config.version import MSAPR_VERSION
from msapr.geometry.pose_torch import orientation_error_deg, position_error
from msapr.manifests.baseline import baselines_from_packs
from msapr.model import PoseLoss, build_model
from msapr.model.checkpoint import checkpoint_scenes, read_checkpoint, save_checkpoint
from msapr.model.device import resolve_device
from msapr.pipeline.augment import Augmenter
from msapr.pipeline.stream import SceneStream
from msapr.storage import atomic
from msapr.train import checkpoint, distributed, incremental
from msapr.train.progress import MetricsLog, Progress
from msapr.train.validation import collect, summarize
from torch import nn

Scene = tuple[str, str]

# Settings a resumed run may change: they decide when things happen or how data is read,
# not what a step computes. Anything else would make the resumed run a different run.
RESUMABLE_CHANGES = {
    "train.steps", "train.epochs", "train.log_every", "train.val_every",
    "train.checkpoint_every", "train.keep_checkpoints",
}


class NonFiniteLoss(MsaprError):
    """The loss became NaN or infinite; training stopped before the bad update."""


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


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig):
    """StepLR every ``train.lr_step`` optimiser steps (``None`` when 0)."""
    if cfg.lr_step <= 0:
        return None
    return torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step, gamma=cfg.lr_gamma)


def trainable_parameters(task: PoseTask, train_only: Sequence[str]) -> list[nn.Parameter]:
    """Parameters to optimise; with ``train.train_only`` only those of the named sub-modules.

    A name matches a parameter when it is one of the dotted components of the parameter's
    name inside the model (``position`` matches ``position_head.0.weight`` only if a
    component is exactly ``position``, so use the model's module names); the rest is frozen.
    """
    if not train_only:
        return [p for p in task.parameters() if p.requires_grad]
    wanted = set(train_only)
    chosen, seen = [], set()
    for name, p in task.model.named_parameters():
        parts = name.split(".")
        prefixes = {".".join(parts[:i]) for i in range(1, len(parts))}
        if prefixes & wanted:
            chosen.append(p)
            seen |= prefixes & wanted
        else:
            p.requires_grad_(False)
    for p in task.criterion.parameters():
        p.requires_grad_(False)
    missing = sorted(wanted - seen)
    if missing:
        modules = ", ".join(n for n, _ in task.model.named_children())
        raise MsaprError(f"train.train_only: {', '.join(missing)} names no part of the model; "
                         f"its parts are: {modules}")
    return chosen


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
                   step: int, amp: torch.dtype | None = None,
                   grad_clip: float = 0.0) -> dict[str, float]:
    """One optimiser step on a float batch (already augmented, on the device).

    ``task`` is a :class:`PoseTask` or DDP around one. Returns the step's loss terms and the
    batch's median position / orientation errors (ground-truth scene selected), averaged over
    ranks. Raises :class:`NonFiniteLoss` (on every rank) before applying a non-finite update.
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
        values = distributed.all_mean(values).cpu()
    stats = dict(zip([*names, "position_error", "orientation_error"], values.tolist(),
                     strict=True))
    if not math.isfinite(stats["loss"]):
        shown = ", ".join(f"{k} {v:.4g}" for k, v in stats.items())
        raise NonFiniteLoss(
            f"the loss is not finite at step {step} ({shown}); the last checkpoint holds the "
            "weights before it. Lower train.lr, set train.grad_clip (e.g. 1.0), turn "
            "train.amp off, or check the data (msapr verify)"
        )
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    if grad_clip > 0:
        params = [p for g in optimizer.param_groups for p in g["params"]]
        stats["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, grad_clip))
    optimizer.step()
    return stats


# ----------------------------------------------------------------------------- the run


def _check_resume_config(saved: RunConfig, given: RunConfig | None) -> RunConfig:
    if given is None:
        return saved
    a, b = _flatten(to_dict(saved)), _flatten(to_dict(given))
    changed = sorted(k for k in a.keys() | b.keys()
                     if a.get(k) != b.get(k) and k not in RESUMABLE_CHANGES)
    if changed:
        shown = "; ".join(f"{k}: saved {a.get(k)!r}, given {b.get(k)!r}" for k in changed[:5])
        raise MsaprError(
            f"--resume cannot change {', '.join(changed)} ({shown}). A resumed run keeps its "
            f"settings except {', '.join(sorted(RESUMABLE_CHANGES))}; to train with other "
            "settings from these weights start a new run with --init-from RUN/last.pt"
        )
    return given


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v and all(isinstance(x, str) for x in v) and key != (
                "data.weights"):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _total_steps(cfg: TrainConfig, stream) -> int:
    """``train.steps``, or ``train.epochs`` passes over the training part (global batch)."""
    if cfg.epochs <= 0:
        return cfg.steps
    return max(1, math.ceil(cfg.epochs * stream.batches_per_epoch))


def _scene_dicts(scenes: Sequence[Scene]) -> list[dict[str, str]]:
    return [{"dataset": d, "scene": s} for d, s in scenes]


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
    saved = read_checkpoint(Path(out) / "last.pt") if resume else None
    if saved is not None:
        cfg_device = run_config_from_dict(saved["config"]).train.device
    else:
        cfg_device = run_cfg.train.device if run_cfg is not None else "auto"
    device = resolve_device(cfg_device, local_rank=env.local_rank, option="train.device")
    owns_group = env.distributed and not torch.distributed.is_initialized()
    distributed.init(env, device)
    try:
        return _train(run_cfg, [Path(p) for p in packs], Path(out), env, device,
                      saved=saved, init_from=init_from, progress=progress,
                      on_batch=on_batch, on_finish=on_finish)
    finally:
        if owns_group:
            distributed.shutdown()


def _train(run_cfg: RunConfig | None, packs: list[Path], out: Path, env: distributed.DistEnv,
           device: torch.device, *, saved: dict[str, Any] | None, init_from: Path | None,
           progress: bool,
           on_batch: Callable[[int, dict[str, Any]], None] | None,
           on_finish: Callable[[PoseTask], None] | None) -> Path:
    resume = saved is not None
    if resume and init_from is not None:
        raise MsaprError("--resume continues a run, --init-from starts a new one: pass one")
    last = out / "last.pt"
    if resume:
        run_cfg = _check_resume_config(run_config_from_dict(saved["config"]), run_cfg)
    elif last.exists():
        raise MsaprError(f"{out} already holds a run ({last}); pass --resume to continue it "
                         "or choose another --out")
    if run_cfg is None:
        raise MsaprError("train() needs a RunConfig unless it resumes")
    tc = run_cfg.train
    tc.validate()

    # Same seed on every rank for the model's initial weights (DDP also broadcasts rank 0's).
    seed_everything(tc.seed)
    # The crop is cut in the loader's workers (random for training, central for validation),
    # so packs whose images differ in size (indoor 4:3 and outdoor 16:9) train together.
    geometry = {"image_size": run_cfg.augment.crop, "resize_short": run_cfg.augment.resize_short,
                "crop_shift": run_cfg.augment.crop_shift}
    stream = SceneStream(packs, run_cfg.data, split="train", part="train",
                         batch_size=tc.batch_size, seed=tc.seed, rank=env.rank,
                         world_size=env.world_size, mode="infinite", **geometry)
    data_scenes: list[Scene] = [tuple(s) for s in stream.scenes]

    source = saved if saved is not None else (
        read_checkpoint(init_from) if init_from is not None else None)
    if source is not None:
        src_cfg = run_config_from_dict(source["config"])
        if init_from is not None and src_cfg.model != run_cfg.model:
            # The architecture comes with the weights.
            run_cfg = dataclasses.replace(run_cfg, model=src_cfg.model)
        old_scenes = checkpoint_scenes(source)
        model = build_model(run_cfg.model, num_scenes=len(old_scenes),
                            load_backbone_weights=False)
        model.load_state_dict(source["model"])
        model_scenes = (old_scenes if resume
                        else incremental.add_scenes(model, old_scenes, data_scenes))
    else:
        model = build_model(run_cfg.model, num_scenes=len(data_scenes))
        model_scenes = data_scenes
    lut = incremental.scene_lut(model_scenes, data_scenes).to(device)

    criterion = PoseLoss(run_cfg.loss)
    if source is not None and source.get("criterion") is not None:
        criterion.load_state_dict(source["criterion"])
    task = PoseTask(model, criterion).to(device)
    layout = torch.channels_last if tc.channels_last else torch.contiguous_format
    task.to(memory_format=layout)
    params = trainable_parameters(task, tc.train_only)
    optimizer = build_optimizer(params, tc)
    scheduler = build_scheduler(optimizer, tc)

    step, best_score = 0, None
    rank_state = None
    if saved is not None:
        step = int(saved["step"])
        best_score = saved.get("best_score")
        optimizer.load_state_dict(saved["optimizer"])
        if scheduler is not None and saved.get("scheduler") is not None:
            scheduler.load_state_dict(saved["scheduler"])
        if saved.get("world_size", 1) == env.world_size and saved.get("stream"):
            rank_state = {"stream": saved["stream"][env.rank], "rng": saved["rng"][env.rank]}
            stream.load_state_dict(rank_state["stream"])
        elif env.is_main:
            print(f"note: {last} was written by {saved.get('world_size')} ranks, this run has "
                  f"{env.world_size}: weights and optimiser resume, the data order restarts")
    total = _total_steps(tc, stream)

    net: nn.Module = task
    if env.distributed:
        net = nn.parallel.DistributedDataParallel(
            task, device_ids=[device.index] if device.type == "cuda" else None)
    # Per-rank randomness (dropout) from here on; a resumed run restores it instead.
    seed_everything(tc.seed + 1_000_003 * env.rank + step)
    batches = iter(stream.loader())
    if rank_state is not None:
        checkpoint.restore_rng(rank_state["rng"])  # after the loader drew its worker seeds

    augment = Augmenter(run_cfg.augment, train=True)
    test_view = Augmenter(run_cfg.augment, train=False)
    val_stream = None
    validating = tc.val_every > 0 and run_cfg.data.val_fraction > 0
    if env.is_main and validating:
        val_stream = SceneStream(packs, run_cfg.data, split="train", part="val",
                                 batch_size=tc.batch_size, seed=tc.seed, rank=0, world_size=1,
                                 mode="once", **geometry)
    baselines = (baselines_from_packs(packs, data_scenes) if val_stream is not None else {})
    amp = amp_dtype(tc)

    log = None
    if env.is_main:
        out.mkdir(parents=True, exist_ok=True)
        atomic.write_json(out / "config.json", indent=2, obj={
            "config": to_dict(run_cfg), "scenes": _scene_dicts(model_scenes),
            "msapr_version": MSAPR_VERSION, "world_size": env.world_size,
            "packs": [str(p) for p in packs], "total_steps": total,
            "init_from": str(init_from) if init_from else None,
        })
        log = MetricsLog(out / "metrics.jsonl", resume_step=step if resume else None)
    bar = Progress(total, step, enabled=env.is_main and progress)
    if env.is_main:
        bar.message(f"training {len(model_scenes)} scenes on {device} x{env.world_size} "
                    f"(batch {tc.batch_size} per rank), steps {step + 1}..{total}, run {out}")

    def make_checkpoint(states: list[dict[str, Any]]) -> dict[str, Any]:
        return {
            "step": step, "model": task.model.state_dict(),
            "criterion": task.criterion.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "config": to_dict(run_cfg), "scenes": _scene_dicts(model_scenes),
            "msapr_version": MSAPR_VERSION, "world_size": env.world_size,
            "rng": [s["rng"] for s in states], "stream": [s["stream"] for s in states],
            "best_score": best_score,
        }

    window: dict[str, float] = {}
    window_steps, window_t0 = 0, bar.elapsed()
    task.train()
    try:
        while step < total:
            step += 1
            raw = next(batches)
            if on_batch is not None:
                on_batch(step, raw)
            raw = to_device(raw, device)
            raw["scene"] = lut[raw["scene"]]
            batch = augment(raw, step=step, seed=tc.seed * 7919 + env.rank)
            batch["image"] = batch["image"].contiguous(memory_format=layout)
            stats = train_one_step(net, optimizer, batch, step=step, amp=amp,
                                   grad_clip=tc.grad_clip)
            if scheduler is not None:
                scheduler.step()
            for k, v in stats.items():
                window[k] = window.get(k, 0.0) + v
            window_steps += 1

            summary = None
            if step % tc.log_every == 0 or step == total:
                now = bar.elapsed()
                summary = {k: v / window_steps for k, v in window.items()}
                summary["lr"] = optimizer.param_groups[0]["lr"]
                summary["images_per_s"] = (window_steps * tc.batch_size * env.world_size
                                           / max(now - window_t0, 1e-9))
                if log is not None:
                    log.write({"kind": "train", "step": step, **summary, "time": now})
                window, window_steps, window_t0 = {}, 0, now
            bar.update(step, summary)

            # The same decision on every rank (the config is the same); validation itself runs
            # on rank 0 only while the others wait in the next collective.
            do_val = validating and (step % tc.val_every == 0 or step == total)
            do_ckpt = tc.checkpoint_every > 0 and step % tc.checkpoint_every == 0
            do_ckpt = do_ckpt or step == total
            if not (do_val or do_ckpt):
                continue
            distributed.broadcast_buffers(task)
            states = distributed.gather_objects(
                {"rng": checkpoint.capture_rng(), "stream": stream.state_dict()})
            if not env.is_main:
                continue
            improved = False
            if do_val and val_stream is not None:
                with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                    result = summarize(
                        collect(task.model, val_stream.loader(),
                                lambda b: test_view(to_device(b, device), step=0, seed=0),
                                lut, amp),
                        model_scenes, baselines)
                log.write({"kind": "val", "step": step, **result})
                score = result["score"]
                improved = score is not None and (best_score is None or score < best_score)
                if improved:
                    best_score = score
                bar.message(_val_line(step, result, improved))
            if do_ckpt or improved:
                ckpt = make_checkpoint(states)
                if do_ckpt:
                    checkpoint.write(out, ckpt, periodic=True, keep=tc.keep_checkpoints)
                if improved:
                    if do_ckpt:
                        atomic.link(last, out / "best.pt")
                    else:
                        save_checkpoint(ckpt, out / "best.pt")
    finally:
        bar.close()
        if log is not None:
            log.close()
    distributed.broadcast_buffers(task)
    if on_finish is not None:
        on_finish(task)
    distributed.barrier()
    return last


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
