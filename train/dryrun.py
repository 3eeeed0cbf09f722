"""``msapr train --dry-run``: the run's plan against the data, without training.

The plan is :mod:`msapr.train.plan`'s, the very one the loop runs. JSON (docs/train.md)::

    {"stages": [{"name", "epochs", "steps", "steps_per_epoch", "batch_size",
                 "global_batch_size", "lr", "lr_milestones_steps", "lr_milestones_epochs",
                 "lr_gamma", "weight_decay", "crop", "color_jitter", "loss": {"s_x", "s_q",
                 "learned"}, "frozen", "trainable_parameters",
                 "scenes": [{"dataset", "scene", "n_train", "p", "draws_per_epoch"}]}],
     "total_steps", "world_size", "jpeg_windows"}

``jpeg_windows``: the libjpeg-turbo 3 library that decodes the JPEG crops alone
(``data.region_decode``), or null where the crops are cut from whole decodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from msapr.config.run import RunConfig
from msapr.manifests.jpeg_region import library
from msapr.model.checkpoint import checkpoint_scenes
from msapr.storage.remote import location
from msapr.train import distributed, incremental
from msapr.train.loop import plan_run
from msapr.train.plan import stage_model


def dry_run_plan(cfg: RunConfig, packs: Sequence[Path | str], *,
                 source: dict[str, Any] | None = None) -> dict[str, Any]:
    """The plan of every stage as plain data (see the module docstring); ``source``: the
    checkpoint the run takes its weights from (``Start.weights``), whose scenes come first."""
    env = distributed.detect()
    plans, streams = plan_run(cfg, [location(p, cfg.data.storage_options) for p in packs], env)
    scenes = [tuple(s) for s in streams[0].scenes]
    if source is not None:
        scenes = incremental.merged_scenes(checkpoint_scenes(source), scenes)
    stages = [p.describe(stage_model(p.cfg, len(scenes))) for p in plans]
    windows = library() if cfg.data.region_decode else None
    return {"stages": stages, "total_steps": sum(p.steps for p in plans),
            "world_size": env.world_size,
            "jpeg_windows": windows[1] if windows is not None else None}


def render_plan(plan: dict[str, Any]) -> str:
    """The plan as lines for a terminal or a log."""
    lines = []
    for st in plan["stages"]:
        loss = st["loss"]
        weights = (f"learned from s_x {loss['s_x']:g}, s_q {loss['s_q']:g}" if loss["learned"]
                   else f"fixed: {loss['s_x']:g} L_x + {loss['s_q']:g} L_q")
        jitter = st["color_jitter"]
        lines += [
            f"stage {st['name']}: {st['steps']} steps = {st['epochs']:g} epochs of "
            f"{st['steps_per_epoch']} (batch {st['batch_size']} per rank, "
            f"{st['global_batch_size']} in all)",
            f"  lr {st['lr']:g}, x{st['lr_gamma']:g} after steps "
            f"{st['lr_milestones_steps'] or 'none'} (epochs {st['lr_milestones_epochs'] or '-'})"
            f", weight decay {st['weight_decay']:g}",
            f"  crop {st['crop']}, colour jitter "
            + (", ".join(f"{v:g}" for v in jitter) if any(jitter) else "off")
            + f"; loss weights {weights}",
            f"  trains {st['trainable_parameters']:,} parameters"
            + (f"; frozen: {', '.join(st['frozen'])}" if st["frozen"] else ""),
        ]
        for s in st["scenes"]:
            lines.append(f"    {s['dataset']}/{s['scene']}: {s['n_train']} frames, p "
                         f"{s['p']:.4f}, {s['draws_per_epoch']:g} draws per epoch")
    lines.append(f"{plan['total_steps']} steps in all on {plan['world_size']} rank(s)")
    if plan.get("jpeg_windows"):
        lines.append(f"JPEG crops decode alone (data.region_decode) with {plan['jpeg_windows']}")
    else:
        lines.append("JPEG crops are cut from whole decodes (data.region_decode off, or no "
                     "libjpeg-turbo 3 library found: pip install \"msapr[jpeg]\")")
    return "\n".join(lines)
