"""The checkpoint format: plain dicts of tensors and plain data, written atomically, loaded
safely, and the one way to rebuild a model from a file alone (:func:`load_model`).

A checkpoint loads with ``torch.load(path, weights_only=True)``, so a file from elsewhere cannot
run code. Keys:

* ``step`` (int): optimiser steps done;
* ``model``: state_dict of the MS-Transformer; ``criterion``: state_dict of ``PoseLoss``
  (its learned ``s_x``, ``s_q``);
* ``optimizer``, ``scheduler``: their state_dicts (``scheduler`` is ``None`` without decays);
* ``config``: ``to_dict(RunConfig)``, the resolved settings;
* ``scenes``: ``[{"dataset": str, "scene": str}, ...]``; list position = the model's scene index;
* ``msapr_version`` (str); ``world_size`` (int): ranks of the run that wrote it;
* ``rng``: one entry per rank, each ``{"torch": ByteTensor, "cuda": [ByteTensor] | None,
  "numpy": {...ints and an int64 tensor}, "python": {...}}``;
* ``stream``: one entry per rank, the training stream's ``state_dict()``;
* ``best_score`` (float | None): the best validation score so far (for ``RUN/best.pt``);
* ``stage``: ``{"index", "name", "step", "steps"}``, where in its recipe's stages the run is
  (``step``: optimiser steps done in that stage; the top-level ``step`` counts the run's).

Run folders (``RUN/last.pt``, the periodic and best checkpoints) are
:mod:`msapr.train.checkpoint`'s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from msapr.config.errors import MsaprError
from msapr.config.run import run_config_from_dict
from msapr.model.ms_transformer import build_model
from msapr.storage import atomic


class CheckpointError(MsaprError):
    """A checkpoint file that is missing, unreadable, or not an msapr checkpoint."""


def save_checkpoint(obj: dict[str, Any], path: Path) -> Path:
    """``torch.save`` atomically (temporary name, fsync, rename)."""
    path = Path(path)
    with atomic.replacing(path) as tmp:
        torch.save(obj, tmp)
    return path


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """A checkpoint dict, loaded with ``weights_only=True`` (no code can run)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(
            f"checkpoint {path} cannot be loaded safely (weights_only=True): {e}. msapr reads "
            "only its own checkpoints, which hold tensors and plain data"
        ) from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path} is not an msapr checkpoint (not a dict)")
    missing = [k for k in ("step", "model", "config", "scenes") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path} is not an msapr checkpoint (missing {', '.join(missing)})")
    return ckpt


def checkpoint_scenes(ckpt: dict[str, Any]) -> list[tuple[str, str]]:
    """The checkpoint's scene list as ``(dataset, scene)`` pairs in model index order."""
    return [(s["dataset"], s["scene"]) for s in ckpt["scenes"]]


def load_model(path: str | Path, device: str | torch.device = "cpu"):
    """``(model, run_config, scenes)`` from a checkpoint alone, the model in eval mode.

    ``scenes`` is a list of ``(dataset, scene)``; its position is the model's scene index. No
    backbone weights are read from anywhere else: the checkpoint holds them all.
    """
    ckpt = read_checkpoint(path)
    try:
        cfg = run_config_from_dict(ckpt["config"])
    except MsaprError as e:
        raise CheckpointError(f"checkpoint {path}: its saved config does not load: {e}") from None
    scenes = checkpoint_scenes(ckpt)
    model = build_model(cfg.model, num_scenes=len(scenes), load_backbone_weights=False)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path}: weights do not fit its config: {e}") from None
    return model.to(device).eval(), cfg, scenes
