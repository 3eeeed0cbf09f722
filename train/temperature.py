"""The scene probabilities' temperature, fitted when a run ends (``train.fit_temperature``).

A classifier trained to near-zero loss states probabilities near 1 also where it is wrong.
When the last stage has finished, rank 0 runs the model each of the run's final checkpoints
hands on (``RUN/last.pt`` and ``RUN/best.pt``, the moving average where the run keeps one)
over the frames held out of the training split (``data.val_fraction``, never trained on;
whole sequences with ``data.val_by="sequence"``, which give a model wrong answers to learn
from where held-out single frames seldom do), fits the temperature that minimises their
negative log-probability (:func:`msapr.model.temperature.fit_temperature`), no lower than
``train.temperature_min`` (1 by default: it may soften, never sharpen), and writes it
into that checkpoint as ``scene_temperature``; files that are links to it (a periodic
checkpoint, a stage's copy) are linked again. Nothing a step computes changes: the fit
runs after the last step, under a forked RNG.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from msapr.model import build_model
from msapr.model.checkpoint import (
    build_checkpoint,
    checkpoint_scenes,
    load_weights,
    read_checkpoint,
    save_checkpoint,
)
from msapr.model.eval_loop import run_model
from msapr.model.temperature import fit_temperature
from msapr.pipeline.augment import Augmenter
from msapr.pipeline.stream import SceneStream, StreamSpec, StreamView
from msapr.storage import atomic
from msapr.train import incremental
from msapr.train.plan import StagePlan
from msapr.train.stage import RunContext
from msapr.train.step import to_device


def fit_at_end(run: RunContext, plan: StagePlan) -> None:
    """Fit and store the temperature of each final checkpoint of the run (rank 0, after the
    last stage ``plan``); nothing without held-out frames or with the setting off."""
    cfg = plan.cfg
    if not (cfg.train.fit_temperature and cfg.data.val_fraction > 0):
        return
    device = run.device
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        for group in checkpoint_groups(run.folder.out, run.folder.stage_dir(plan.name)):
            t, step, held_out, wrong = fit_file(group, run, plan)
            if run.log is not None and t is not None:
                run.log.write({"kind": "temperature", "step": step, "stage": plan.name,
                               "checkpoint": group[0].name, "scene_temperature": t,
                               "held_out": held_out})
            run.display.message(_fitted_line(t, group[0], cfg.train.temperature_min, wrong))


def checkpoint_groups(out: Path, stage_dir: Path) -> list[list[Path]]:
    """The run's final checkpoints (``out``'s ``last.pt`` and ``best.pt``), each with the
    files of the final stage's folder that are the same file (hard links)."""
    candidates = [stage_dir / "last.pt", stage_dir / "best.pt", out / "last.pt", out / "best.pt",
                  *sorted(stage_dir.glob("step-*.pt"))]
    existing = list(dict.fromkeys(p for p in candidates if p.is_file()))
    groups: list[list[Path]] = []
    for final in (out / "last.pt", out / "best.pt"):
        if not final.is_file() or any(final in g for g in groups):
            continue
        groups.append([final, *[p for p in existing
                                if p != final and os.path.samefile(p, final)]])
    return groups


def _fitted_line(t: float | None, path: Path, lowest: float, wrong: int) -> str:
    """What the run says of the temperature fitted for ``path`` (``wrong``: the held-out
    frames whose scene the model got wrong)."""
    if t is None:
        return f"no held-out frames to fit a temperature: {path}"
    if wrong == 0:
        return f"every held-out frame's scene right, the scene temperature left at 1: {path}"
    if t == lowest:
        frames = f"{wrong} held-out frame{'s' if wrong > 1 else ''}"
        return (f"scene temperature kept at {t:g}, train.temperature_min ({frames} wrong; "
                f"a lower one would sharpen the probabilities): {path}")
    return f"scene temperature {t:.3g} fitted on the held-out frames: {path}"


def fit_file(group: list[Path], run: RunContext, plan: StagePlan
             ) -> tuple[float | None, int, int, int]:
    """The temperature of ``group[0]``'s model on the held-out frames, written into it (and
    its links; ``None``, nothing written, without frames), the checkpoint's step, the
    number of frames it was fitted on and how many of them the model got wrong."""
    path = group[0]
    ckpt = read_checkpoint(path)
    model = build_model(plan.cfg.model, num_scenes=len(ckpt["scenes"]),
                        load_backbone_weights=False)
    load_weights(model, ckpt, path)
    log_probs, labels = held_out_log_probs(model.to(run.device), plan, run,
                                           checkpoint_scenes(ckpt))
    t = fit_temperature(log_probs, labels, lowest=plan.cfg.train.temperature_min)
    if t is None:
        return None, int(ckpt["step"]), 0, 0
    save_checkpoint(build_checkpoint(**{**ckpt, "scene_temperature": t}), path)
    for other in group[1:]:
        atomic.link(path, other)
    wrong = int(np.sum(np.argmax(log_probs, axis=-1) != labels))
    return t, int(ckpt["step"]), len(labels), wrong


def held_out_log_probs(model: torch.nn.Module, plan: StagePlan, run: RunContext,
                       scenes: list[tuple[str, str]]) -> tuple[np.ndarray, np.ndarray]:
    """``(log_probs (N, S), true scene (N,))`` of the model over the held-out frames, read
    and centre-cropped as validation reads them."""
    cfg = plan.cfg
    spec = StreamSpec(split="train", part="val", mode="once", batch_size=cfg.train.batch_size,
                      seed=cfg.train.seed, view=StreamView.from_augment(cfg.augment, train=False))
    stream = SceneStream(run.packs, cfg.data, spec, rank=0, world_size=1)
    lut = incremental.scene_lut(scenes, [tuple(s) for s in stream.scenes]).to(run.device)
    view = Augmenter(cfg.augment, train=False)

    def prepare(batch: dict[str, Any]) -> dict[str, Any]:
        return view(to_device(batch, run.device), step=0, seed=0)

    parts, labels = [], []
    for batch, out, _ in run_model(model, stream.loader(), prepare):
        parts.append(out["scene_log_probs"].double().cpu().numpy())
        labels.append(lut[batch["scene"]].cpu().numpy())
    if not parts:
        return np.zeros((0, len(scenes))), np.zeros(0, np.int64)
    return np.concatenate(parts), np.concatenate(labels)
