"""One stage of a recipe as a training object (:class:`Stage`): :meth:`~Stage.setup` from the
stage's plan, :meth:`~Stage.step` on a batch, :meth:`~Stage.validate`, :meth:`~Stage.log`,
:meth:`~Stage.state` / :meth:`~Stage.load_state`, and :meth:`~Stage.train`, the loop over
them.

Each step takes one batch per rank, augments it on the device, runs the model with the
ground-truth scene selected (paper sec. 3.4) and optimises ``PoseLoss`` with Adam. A stage
resumed from a checkpoint restores its optimiser, schedule, fp16's gradient scaler, moving
average, every rank's RNG states and stream position and the open logging window, so it
reproduces the losses of an uninterrupted run. The statistics stay on the device and reach
the host at the steps that synchronise anyway (log, validation, checkpoint); a CPU checks
every step, so a non-finite loss stops the run before its update.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from msapr.config.redact import redact
from msapr.config.run import RunConfig
from msapr.config.structured import to_dict
from msapr.config.version import MSAPR_VERSION
from msapr.manifests.baseline import baselines_from_packs
from msapr.model import PoseLoss
from msapr.model.checkpoint import CheckpointError, build_checkpoint
from msapr.pipeline.augment import Augmenter
from msapr.pipeline.selection import Selection
from msapr.pipeline.stream import SceneStream, StreamSpec, StreamView
from msapr.train import distributed, incremental
from msapr.train.average import WeightAverage
from msapr.train.checkpoint import RunFolder, capture_rng, restore_rng
from msapr.train.display import TrainingDisplay
from msapr.train.plan import StagePlan
from msapr.train.signals import NAMES, StopSignals
from msapr.train.step import (
    PoseTask,
    amp_dtype,
    build_optimizer,
    build_scaler,
    build_scheduler,
    compile_task,
    seed_everything,
    step_scheduler,
    to_device,
    train_one_step,
)
from msapr.train.validation import collect, summarize
from msapr.train.window import LogWindow
from torch import nn

Scene = tuple[str, str]


@dataclass(frozen=True)
class RunContext:
    """What the stages of one run share. ``cfg``: the run's settings (what a checkpoint
    saves); ``packs``: its packs as locations; ``scenes``: the model's; ``log``:
    ``metrics.jsonl`` and the trackers (rank 0, else ``None``)."""

    cfg: RunConfig
    packs: list[Any]
    folder: RunFolder
    env: distributed.DistEnv
    device: torch.device
    scenes: list[Scene]
    display: TrainingDisplay
    log: Any


class Due(NamedTuple):
    """What a step does besides the update; ``sync``: its values come to the host."""

    log: bool
    val: bool
    ckpt: bool
    sync: bool


class Stage:
    """One stage of a run: ``plan`` and its training ``stream``; ``step0``: the run's steps
    before this stage; ``on_batch(step, batch)`` sees each uint8 batch before augmentation;
    ``stop``: the stop signals watched (``None``: none)."""

    def __init__(self, run: RunContext, plan: StagePlan, stream: SceneStream, *, step0: int,
                 on_batch: Callable[[int, dict[str, Any]], None] | None = None,
                 stop: StopSignals | None = None):
        self.run, self.plan, self.stream, self.step0 = run, plan, stream, step0
        self.cfg, self.tc = plan.cfg, plan.cfg.train
        self.on_batch, self.stop = on_batch, stop
        self.done = 0  # stage steps done
        self.best_score: float | None = None
        self.stopped_at: int | None = None  # the step a stop signal ended the run after
        # Each rank's skip counts as the newest last.pt holds them (None: none written yet).
        self.written_skips: list[dict[str, int]] | None = None
        self.per_step_check = run.device.type == "cpu"
        self.validating = self.tc.val_every > 0 and self.cfg.data.val_fraction > 0
        self.amp = amp_dtype(self.tc)
        self.layout = torch.channels_last if self.tc.channels_last else torch.contiguous_format

    @property
    def gstep(self) -> int:
        """The run's step count (all stages)."""
        return self.step0 + self.done

    # ------------------------------------------------------------------ setup

    def setup(self, model: nn.Module, saved: dict[str, Any] | None,
              loss_state: dict[str, Any] | None) -> None:
        """Task, optimiser, scheduler, moving average, streams and augmentation from the plan,
        training from ``model``'s weights; ``saved``: the checkpoint to resume the stage from;
        ``loss_state``: where the loss weights come from (else the stage's settings)."""
        run, tc = self.run, self.tc
        data_scenes: list[Scene] = [tuple(s) for s in self.stream.scenes]
        self.lut = incremental.scene_lut(run.scenes, data_scenes).to(run.device)
        self.task = self._task(model, loss_state)
        self.optimizer = build_optimizer(self._trainable(model), tc)
        self.scheduler = build_scheduler(self.optimizer, self.plan)
        self.scaler = build_scaler(tc, run.device)
        self.average = WeightAverage(self.task.model, tc.ema_decay) if tc.ema_decay > 0 else None
        self.window = LogWindow(run.display.elapsed())
        rng = self.load_state(saved) if saved is not None else None
        self.seen_skips: dict[str, int] = dict(self.stream.skipped_per_shard)
        self.net: nn.Module = self.task
        if run.env.distributed:
            self.net = nn.parallel.DistributedDataParallel(
                self.task, device_ids=[run.device.index] if run.device.type == "cuda" else None)
        if tc.compile:
            self.net = compile_task(self.net)
        # Per-rank, per-stage randomness (dropout) from here on; a resume restores it instead.
        seed_everything(tc.seed + 1_000_003 * run.env.rank + 7_919 * self.plan.index + self.done)
        self.batches = iter(self.stream.loader())
        if rng is not None:
            restore_rng(rng)  # after the loader drew its worker seeds
        self.augment = Augmenter(self.cfg.augment, train=True)
        self.test_view = Augmenter(self.cfg.augment, train=False)
        self.val_stream = self._val_stream()
        self.baselines = (baselines_from_packs(run.packs, data_scenes)
                          if self.val_stream is not None else {})
        if run.env.is_main:
            run.folder.stage_dir(self.plan.name).mkdir(parents=True, exist_ok=True)
            run.display.message(self._start_line())
            if self.val_stream is not None and self.cfg.data.val_by == "sequence":
                run.display.message(_held_out_line(self.val_stream.selection))

    def _task(self, model: nn.Module, loss_state: dict[str, Any] | None) -> PoseTask:
        criterion = PoseLoss(self.cfg.loss)
        if loss_state is not None and loss_state.get("criterion") is not None:
            criterion.load_state_dict(loss_state["criterion"])
        task = PoseTask(model, criterion).to(self.run.device)
        task.to(memory_format=self.layout)
        return task

    def _trainable(self, model: nn.Module) -> list[nn.Parameter]:
        """The parameters the optimiser steps: the model's unfrozen ones and, unless the
        stage trains only named parts, the loss weights."""
        params = model.freeze(self.tc.train_only)
        criterion = self.task.criterion
        if self.tc.train_only:
            for p in criterion.parameters():
                p.requires_grad_(False)
        return params + [p for p in criterion.parameters() if p.requires_grad]

    def _val_stream(self) -> SceneStream | None:
        """The held-out frames, read by rank 0 alone, centre-cropped as at test time."""
        if not (self.run.env.is_main and self.validating):
            return None
        cfg, tc = self.cfg, self.tc
        spec = StreamSpec(split="train", part="val", mode="once", batch_size=tc.batch_size,
                          seed=tc.seed, view=StreamView.from_augment(cfg.augment, train=False))
        return SceneStream(self.run.packs, cfg.data, spec, rank=0, world_size=1)

    def _start_line(self) -> str:
        run, plan, tc = self.run, self.plan, self.tc
        threads = torch.get_num_threads()
        where = (f" ({threads} thread{'s' if threads > 1 else ''})"
                 if run.device.type == "cpu" else "")
        return (f"{'stage ' + plan.name + ': ' if run.folder.multi else ''}training "
                f"{len(run.scenes)} scenes on {run.device}{where} x{run.env.world_size} "
                f"(batch {tc.batch_size} per rank), steps {self.gstep + 1}.."
                f"{self.step0 + plan.steps} ({plan.epochs:.4g} epochs of "
                f"{plan.steps_per_epoch}), run {run.folder.out}")

    # ------------------------------------------------------------------ state

    def load_state(self, saved: dict[str, Any]) -> dict[str, Any] | None:
        """Continue from ``saved``: the stage's step, best score, optimiser, schedule, moving
        average, logging window and (same ranks) this rank's stream position. Returns this
        rank's RNG states, restored once the loader has started (``None``: other ranks)."""
        run, env = self.run, self.run.env
        self.done = int((saved.get("stage") or {}).get("step", saved["step"]))
        self.best_score = saved.get("best_score")
        try:
            self.optimizer.load_state_dict(saved["optimizer"])
            if self.scheduler is not None and saved.get("scheduler") is not None:
                self.scheduler.load_state_dict(saved["scheduler"])
            if self.scaler is not None and saved.get("scaler") is not None:
                self.scaler.load_state_dict(saved["scaler"])
            if self.average is not None:
                self.average.load_state_dict(saved["ema"], saved["ema_updates"])
        except (ValueError, KeyError, TypeError, RuntimeError, IndexError) as e:
            raise CheckpointError(
                f"checkpoint {run.folder.last}: field 'optimizer' (or 'scheduler', 'scaler', "
                f"'ema') does not fit this stage's parameters ({type(e).__name__}: {e}); the "
                "file is damaged: use another checkpoint of the run") from None
        self.window.load_state(saved.get("window"), run.device)
        if saved.get("world_size", 1) == env.world_size and saved.get("stream"):
            self.stream.load_state_dict(saved["stream"][env.rank])
            self.stream.skipped_per_shard.update((saved.get("skipped") or [{}] * env.world_size)
                                                 [env.rank])
            return saved["rng"][env.rank]
        if env.is_main:
            print(
                f"note: {run.folder.last} was written by {saved.get('world_size')} ranks, this "
                f"run has {env.world_size}: weights and optimiser resume, the data order "
                "restarts")
        return None

    def state(self, ranks: list[dict[str, Any]]) -> dict[str, Any]:
        """The checkpoint of this step; ``ranks``: every rank's RNG states, stream position
        and skip counts, in rank order."""
        run, plan, average = self.run, self.plan, self.average
        return build_checkpoint(
            step=self.gstep, model=self.task.model.state_dict(),
            ema=None if average is None else average.state_dict(),
            ema_updates=None if average is None else average.updates,
            criterion=self.task.criterion.state_dict(), optimizer=self.optimizer.state_dict(),
            scheduler=self.scheduler.state_dict() if self.scheduler is not None else None,
            scaler=self.scaler.state_dict() if self.scaler is not None else None,
            config=redact(to_dict(run.cfg)), scenes=scene_dicts(run.scenes),
            stage={"index": plan.index, "name": plan.name, "step": self.done,
                   "steps": plan.steps},
            msapr_version=MSAPR_VERSION, world_size=run.env.world_size,
            rng=[s["rng"] for s in ranks], stream=[s["stream"] for s in ranks],
            best_score=self.best_score, window=self.window.state(run.display.elapsed()),
            skipped=[s["skipped"] for s in ranks])

    # ------------------------------------------------------------------ training

    def train(self) -> PoseTask:
        """Train the stage's remaining steps, to its end or to a stop signal."""
        self.task.train()
        while self.done < self.plan.steps:
            self.done += 1
            raw = self._next_batch()
            due = self._due()
            self.step(raw, check=due.sync)
            summary = self.log() if due.log else None
            self.run.display.update(self.gstep, summary)
            # A stop signal: this step's checkpoint becomes the one a requeued run resumes.
            stopping = self._stop_requested(due.sync)
            if stopping:
                self.stopped_at = self.gstep
            if due.val or due.ckpt or stopping:
                self._validate_and_save(due.val, periodic=due.ckpt or stopping)
            if stopping:
                break
        return self.task

    def step(self, raw: dict[str, Any], *, check: bool) -> None:
        """One optimiser step on a uint8 stream batch; ``check``: bring the step's values
        (and the window's so far) to the host and stop on a non-finite loss before the
        update."""
        run, tc = self.run, self.tc
        raw = to_device(raw, run.device)
        raw["scene"] = self.lut[raw["scene"]]
        batch = self.augment(raw, step=self.gstep, seed=tc.seed * 7919 + run.env.rank)
        batch["image"] = batch["image"].contiguous(memory_format=self.layout)
        if check and not self.per_step_check:
            self.window.check(self.gstep - 1)
        names, values = train_one_step(self.net, self.optimizer, batch, step=self.gstep,
                                       amp=self.amp, grad_clip=tc.grad_clip, check=check,
                                       scaler=self.scaler)
        if self.scheduler is not None:
            step_scheduler(self.scheduler)
        if self.average is not None:
            self.average.update(self.task.model)
        self.window.add(names, values)

    def log(self) -> dict[str, Any]:
        """Close the logging window: its means, the learning rate and the speed, written to
        ``metrics.jsonl`` and the trackers (rank 0); returned for the display."""
        run = self.run
        now = run.display.elapsed()
        summary, steps, seconds = self.window.close(now)
        if "skipped_steps" in summary:  # fp16: the window's updates the scaler skipped
            summary["skipped_steps"] = round(summary["skipped_steps"] * steps)
        summary["lr"] = self.optimizer.param_groups[0]["lr"]
        summary["images_per_s"] = (steps * self.tc.batch_size * run.env.world_size
                                   / max(seconds, 1e-9))
        if self.cfg.data.on_error == "skip":
            summary["skipped"] = sum(self.stream.skipped_per_shard.values())
        if run.log is not None:
            run.log.write({"kind": "train", "step": self.gstep, "stage": self.plan.name,
                           **summary, "time": now})
        return summary

    def validate(self) -> bool:
        """Score the held-out frames with the model the run hands on (rank 0) and log it;
        whether the score is the best so far."""
        run, device = self.run, self.run.device
        model = self.task.model if self.average is None else self.average.module
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            result = summarize(collect(model, self.val_stream.loader(), self._test_input,
                                       self.lut, self.amp), run.scenes, self.baselines)
        run.log.write({"kind": "val", "step": self.gstep, "stage": self.plan.name, **result})
        score = result["score"]
        improved = score is not None and (self.best_score is None or score < self.best_score)
        if improved:
            self.best_score = score
        run.display.message(val_line(self.gstep, result, improved))
        return improved

    def _test_input(self, batch: dict[str, Any]) -> dict[str, Any]:
        return self.test_view(to_device(batch, self.run.device), step=0, seed=0)

    def _due(self) -> Due:
        tc, done, steps = self.tc, self.done, self.plan.steps
        log = self.gstep % tc.log_every == 0 or done == steps
        val = self.validating and (done % tc.val_every == 0 or done == steps)
        ckpt = (tc.checkpoint_every > 0 and done % tc.checkpoint_every == 0) or done == steps
        return Due(log, val, ckpt, sync=self.per_step_check or log or val or ckpt)

    def _validate_and_save(self, validate: bool, *, periodic: bool) -> None:
        """Validation and checkpoints: the same decision on every rank (the config is the
        same); validation itself runs on rank 0 only while the others wait in the next
        collective."""
        run = self.run
        distributed.broadcast_buffers(self.task)
        ranks = distributed.gather_objects(
            {"rng": capture_rng(), "stream": self.stream.state_dict(),
             "skipped": dict(self.stream.skipped_per_shard)})
        if periodic:
            self.written_skips = [s["skipped"] for s in ranks]
        if not run.env.is_main:
            return
        best = validate and self.val_stream is not None and self.validate()
        if periodic or best:
            run.folder.save(self.state(ranks), stage=(self.plan.index, self.plan.name),
                            keep=self.tc.keep_checkpoints, periodic=periodic, best=best)

    def _stop_requested(self, sync: bool) -> bool:
        """Whether a stop signal arrived. Under DDP the ranks decide together (any rank's
        signal stops all, and each takes its name), at the steps they synchronise anyway
        (``sync``)."""
        run, stop = self.run, self.stop
        received = stop.received if stop is not None else None
        if not run.env.distributed or stop is None:
            return received is not None
        if not sync:
            return False
        code = distributed.max_rank(NAMES.index(received) + 1 if received else 0, run.device)
        if code and received is None:
            stop.received = NAMES[code - 1]
        return code > 0

    def _next_batch(self) -> dict[str, Any]:
        """The next batch holding samples (one whose every sample was skipped is passed
        over), its skips reported, shown to ``on_batch``."""
        raw = next(self.batches)
        while not raw["key"]:
            self._report_skips()
            raw = next(self.batches)
        self._report_skips()
        if self.on_batch is not None:
            self.on_batch(self.gstep, raw)
        return raw

    def _report_skips(self) -> None:
        """Each shard's samples newly skipped under data.on_error="skip", in the log and
        metrics.jsonl (rank 0's stream)."""
        stream, run = self.stream, self.run
        counts = stream.skipped_per_shard
        new = {sh: n - self.seen_skips.get(sh, 0) for sh, n in counts.items()
               if n > self.seen_skips.get(sh, 0)}
        self.seen_skips.update(counts)
        if not new or not run.env.is_main:
            return
        total = sum(counts.values())
        for sh, n in sorted(new.items()):
            run.display.message(f"step {self.gstep}: skipped {n} malformed sample(s) of {sh} "
                                f"({counts[sh]} there, {total} in all so far; "
                                f"data.on_error=skip): {stream.skipped[-1]}")
        run.log.write({"kind": "skipped", "step": self.gstep, "stage": self.plan.name,
                       "shards": dict(sorted(new.items())), "total": total,
                       "last": stream.skipped[-1]})


def scene_dicts(scenes: list[Scene]) -> list[dict[str, str]]:
    return [{"dataset": d, "scene": s} for d, s in scenes]


def val_line(step: int, r: dict[str, Any], improved: bool) -> str:
    """The display's line for a validation result."""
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


def _held_out_line(selection: Selection) -> str:
    """What ``data.val_by="sequence"`` held out: each scene's sequences, or that it fell
    back to frames (a single training sequence)."""
    parts = [f"{s.dataset}/{s.scene} {', '.join(s.val_sequences) or 'frames'}"
             for s in selection.scenes if s.n]
    return (f"validation: {selection.num_samples} held-out frames, whole training sequences "
            f"(data.val_by=sequence): {'; '.join(parts)}")
