"""The training run: one MS-Transformer for every selected scene, stage after stage,
resumable step for step.

:func:`train` is the library entry point (``msapr train`` maps its options to
:func:`msapr.train.resume.resolve_start` and :func:`run_training`). A run trains the stages
of its recipe in order (``RunConfig.stages``; a recipe without stages is one), each from the
weights the previous one ended with, each with its own stream, augmentation, loss, optimiser,
schedule and frozen parts, all planned against the data by :mod:`msapr.train.plan` (what
``msapr train --dry-run`` prints); each stage is a :class:`msapr.train.stage.Stage`. A
resumed run restores model, loss weights, optimiser, scheduler, stage, step, every rank's RNG
states and stream position, so it reproduces the losses of an uninterrupted run; a run
stopped at the end of a stage resumes with the next.

Run folder: one stage writes ``RUN/last.pt``, ``RUN/step-*.pt``, ``RUN/best.pt``; several
write each stage's into ``RUN/stage-<name>/`` and keep ``RUN/last.pt`` the newest of all
(``RUN/best.pt`` the final stage's best; :class:`msapr.train.checkpoint.RunFolder`).
``RUN/metrics.jsonl`` and ``RUN/config.json`` cover the whole run.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from msapr.config.redact import redact
from msapr.config.run import RunConfig, stage_configs
from msapr.config.structured import to_dict
from msapr.config.version import MSAPR_VERSION
from msapr.model import build_model
from msapr.model.checkpoint import checkpoint_scenes, load_weights
from msapr.model.device import resolve_device
from msapr.model.threads import set_threads
from msapr.pipeline.stream import SceneStream, StreamSpec, StreamView
from msapr.storage import atomic
from msapr.storage.remote import location
from msapr.train import checkpoint, distributed, incremental, temperature, tracking
from msapr.train.checkpoint import RunFolder
from msapr.train.display import TrainingDisplay
from msapr.train.plan import StagePlan, plan_stage
from msapr.train.resume import Start, resolve_start
from msapr.train.signals import StopSignals, stop_line
from msapr.train.stage import RunContext, Stage, scene_dicts
from msapr.train.step import NonFiniteLoss, PoseTask, seed_everything
from torch import nn

__all__ = ["NonFiniteLoss", "PoseTask", "Trained", "plan_run", "run_training", "train",
           "train_stream"]

Scene = tuple[str, str]
OnBatch = Callable[[int, dict[str, Any]], None]


@dataclass(frozen=True)
class Trained:
    """A finished (or stopped) run: ``last``, its newest checkpoint; ``skipped``, the
    samples skipped per shard under ``data.on_error="skip"`` (all ranks together); ``step``,
    the run's step at the end; ``finished``: every step is done; ``stopped``: the stop
    signal received (its name), if any."""

    last: Path
    skipped: dict[str, int]
    step: int
    finished: bool
    stopped: str | None = None

    def stop_line(self) -> str | None:
        """The line a stopped run prints (``None``: no stop signal came)."""
        if self.stopped is None:
            return None
        return stop_line(self.stopped, self.step, self.last, finished=self.finished)


def train_stream(cfg: RunConfig, packs: Sequence[Path], env: distributed.DistEnv
                 ) -> SceneStream:
    """A stage's training stream: the crop cut in the loader's workers (random or central,
    as the recipe says), so packs whose images differ in size train together."""
    spec = StreamSpec(split="train", part="train", mode="infinite",
                      batch_size=cfg.train.batch_size, seed=cfg.train.seed,
                      view=StreamView.from_augment(cfg.augment, train=True))
    return SceneStream(packs, cfg.data, spec, rank=env.rank, world_size=env.world_size)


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
          init_from: Path | None = None, progress: bool = True, on_batch: OnBatch | None = None,
          on_finish: Callable[[PoseTask], None] | None = None) -> Path:
    """Train (or resume) a run in ``out`` on the packs; returns ``out/last.pt``.

    ``run_cfg`` is the resolved config (``None`` with ``resume``: the saved one). With
    ``resume`` the run continues from ``out/last.pt`` exactly; with ``init_from`` a new run
    starts from another checkpoint's weights, adding queries for scenes it did not know.
    Under torchrun every rank calls this; only rank 0 writes. ``on_batch(step, batch)`` sees
    each rank's uint8 batch before augmentation and ``on_finish(task)`` the trained
    :class:`PoseTask` (model and loss) on every rank: hooks for tests and tools.
    """
    start = resolve_start(Path(out), lambda _base: run_cfg, resume=resume, init_from=init_from)
    trained = run_training(start, packs, out, progress=progress, on_batch=on_batch,
                           on_finish=on_finish)
    line = trained.stop_line()
    if line is not None and progress and distributed.detect().is_main:
        print(line, file=sys.stderr)
    return trained.last


def run_training(start: Start, packs: Sequence[Path], out: Path, *, progress: bool = True,
                 on_batch: OnBatch | None = None,
                 on_finish: Callable[[PoseTask], None] | None = None,
                 stop: StopSignals | None = None) -> Trained:
    """Run a resolved start (:func:`msapr.train.resume.resolve_start`) in ``out``; as
    :func:`train` otherwise. ``stop``: the stop signals to watch, entered by the caller
    (else the run enters its own); one received after the last step still shows in
    :attr:`Trained.stopped`."""
    env, cfg = distributed.detect(), start.cfg
    # Rank 0 alone writes the run, so it alone holds the run's lock: a second `msapr train`
    # into the same folder is refused before it writes anything there.
    with checkpoint.run_lock(Path(out)) if env.is_main else contextlib.nullcontext():
        device = resolve_device(cfg.train.device, local_rank=env.local_rank,
                                option="train.device")
        # Compute threads from the CPUs this process may use, before anything runs.
        set_threads(cfg.train.threads, workers=cfg.data.workers,
                    ranks_here=env.local_world_size)
        owns_group = env.distributed and not torch.distributed.is_initialized()
        distributed.init(env, device)
        try:
            with StopSignals() if stop is None else contextlib.nullcontext(stop) as watched:
                run = _Run(start, list(packs), Path(out), env, device, stop=watched)
                task = run.run(progress=progress, on_batch=on_batch)
                distributed.broadcast_buffers(task)
                if on_finish is not None:
                    on_finish(task)
                distributed.barrier()
            return Trained(run.folder.last, run.skipped, step=run.step,
                           finished=run.step >= run.total, stopped=watched.received)
        finally:
            if owns_group:
                distributed.shutdown()


class _Run:
    """The state a run carries across its stages."""

    def __init__(self, start: Start, packs: list[Path], out: Path, env: distributed.DistEnv,
                 device: torch.device, *, stop: StopSignals | None):
        self.start, self.out, self.env, self.device, self.stop = start, out, env, device, stop
        cfg = start.cfg
        # Folders or URLs (s3://bucket/pack, ...), from here on one kind of location.
        self.packs = [location(p, cfg.data.storage_options) for p in packs]
        for _, stage_cfg in stage_configs(cfg):
            stage_cfg.train.validate()
        tracking.trackers(cfg.train.loggers)  # a named tracker must be installed
        # The same seed on every rank for the model's initial weights (DDP also broadcasts).
        seed_everything(cfg.train.seed)
        self.plans, self.streams = plan_run(cfg, self.packs, env)
        self.folder = RunFolder(out, len(self.plans))
        self.skips = (start.saved or {}).get("skipped") or []  # each rank's, as in last.pt
        self.stopped_at: int | None = None  # the step a stop signal ended the run after

    @property
    def total(self) -> int:
        return sum(p.steps for p in self.plans)

    @property
    def step(self) -> int:
        """The run's step once it has run: where a stop signal ended it, else its last."""
        return self.total if self.stopped_at is None else self.stopped_at

    @property
    def skipped(self) -> dict[str, int]:
        """Samples skipped per shard, all ranks together, as the newest last.pt counts them."""
        total: dict[str, int] = {}
        for rank in self.skips:
            for shard, n in (rank or {}).items():
                total[shard] = total.get(shard, 0) + int(n)
        return total

    def _model(self) -> tuple[nn.Module, list[Scene]]:
        """The model to train and its scenes: the resumed run's or the source's weights
        (scenes it does not know get new queries), else new ones."""
        data_scenes: list[Scene] = [tuple(s) for s in self.streams[0].scenes]
        cfg, saved, source = self.start.cfg, self.start.saved, self.start.weights
        if source is not None:
            old = checkpoint_scenes(source)
            model = build_model(cfg.model, num_scenes=len(old), load_backbone_weights=False)
            # --resume continues the weights as trained, --init-from takes their average.
            path = self.folder.last if saved is not None else self.start.init_from
            # A run from --init-from may add (or drop) the shortlist (ADDABLE_MODEL_SETTINGS).
            load_weights(model, source, path, averaged=saved is None,
                         fresh=("scene_shortlist",) if saved is None else ())
            scenes = old if saved is not None else incremental.add_scenes(
                model, old, data_scenes)
            new = scenes[len(old):] if saved is None else []
        else:
            model = build_model(cfg.model, num_scenes=len(data_scenes))
            scenes = new = data_scenes
        if cfg.model.position_frame == "scene" and new:  # fixed once, when a scene joins
            selection = self.streams[0].selection
            at = {s: i for i, s in enumerate(data_scenes)}
            model.set_position_frames([scenes.index(s) for s in new],
                                      [selection.positions(at[s]) for s in new])
        return model, scenes

    def _where(self) -> tuple[int, int, dict[str, Any] | None]:
        """The stage to start with, the run's steps before it and the checkpoint it resumes
        from (``None``: it starts afresh, also after a finished stage)."""
        saved = self.start.saved
        if saved is None:
            return 0, 0, None
        where = saved.get("stage") or {"index": 0, "step": int(saved["step"])}
        first, done = int(where["index"]), int(where["step"])
        step0 = int(saved["step"]) - done
        if done >= self.plans[first].steps and first + 1 < len(self.plans):
            return first + 1, step0 + done, None  # that stage is finished: the next starts
        return first, step0, saved

    def _write_config(self, scenes: list[Scene]) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        init_from = self.start.init_from
        atomic.write_json(self.out / "config.json", indent=2, obj={
            "config": redact(to_dict(self.start.cfg)), "scenes": scene_dicts(scenes),
            "msapr_version": MSAPR_VERSION, "world_size": self.env.world_size,
            "packs": [str(p) for p in self.packs],
            "stages": [p.describe() for p in self.plans],
            "total_steps": self.total,
            "init_from": str(init_from) if init_from else None,
        })

    def _context(self, scenes: list[Scene], first: int, step0: int, progress: bool
                 ) -> RunContext:
        """Open the run's outputs: ``metrics.jsonl`` and the trackers, the display."""
        env, saved = self.env, self.start.saved
        resumed_at = int(saved["step"]) if saved else None
        log = (tracking.open_loggers(self.out, self.start.cfg, resume_step=resumed_at)
               if env.is_main else None)
        total = step0 + sum(p.steps for p in self.plans[first:])
        display = TrainingDisplay(total, resumed_at or 0, enabled=env.is_main and progress)
        return RunContext(cfg=self.start.cfg, packs=self.packs, folder=self.folder, env=env,
                          device=self.device, scenes=scenes, display=display, log=log)

    def run(self, *, progress: bool, on_batch: OnBatch | None) -> PoseTask:
        """Train the stages from where the run stands; returns the last stage's task."""
        # Under the run's lock no write of this run is in progress: a temporary file here
        # was left by a killed process and would otherwise stay for good.
        stale = checkpoint.remove_stale_temps(self.out) if self.env.is_main else []
        model, scenes = self._model()
        first, step0, saved = self._where()
        if self.env.is_main:
            self._write_config(scenes)
        ctx = self._context(scenes, first, step0, progress)
        if stale:
            ctx.display.message(f"removed {len(stale)} temporary file(s) that interrupted "
                                f"writes left in {self.out}: "
                                f"{', '.join(p.name for p in stale[:3])}")
        try:
            task, stopped_at = self._stages(ctx, model, first, step0, saved, on_batch)
            if stopped_at is None and self.env.is_main:  # the run has ended: calibrate it
                temperature.fit_at_end(ctx, self.plans[-1])
        finally:
            ctx.display.close()
            if ctx.log is not None:
                ctx.log.close()
        self.stopped_at = stopped_at
        return task

    def _stages(self, ctx: RunContext, model: nn.Module, first: int, step0: int,
                saved: dict[str, Any] | None, on_batch: OnBatch | None
                ) -> tuple[PoseTask | None, int | None]:
        task, stopped_at = None, None
        for i in range(first, len(self.plans)):
            resumed = saved if i == first else None
            # Learned loss weights carry over on resume and from --init-from into the first
            # stage; a later stage starts from its own loss settings.
            loss_state = resumed if resumed is not None else (
                self.start.source if i == 0 and self.start.init_from is not None else None)
            stage = Stage(ctx, self.plans[i], self.streams[i], step0=step0, on_batch=on_batch,
                          stop=self.stop)
            stage.setup(model, resumed, loss_state)
            task = stage.train()
            self.skips = stage.written_skips or self.skips
            step0 += self.plans[i].steps
            stopped_at = stage.stopped_at
            if stopped_at is not None:
                break
        return task, stopped_at
