"""Checkpoints: plain dicts of tensors and plain data, written atomically, loaded safely.

A checkpoint loads with ``torch.load(path, weights_only=True)``, so a file from elsewhere cannot
run code. Keys:

* ``step`` (int): optimiser steps done;
* ``model``: state_dict of the MS-Transformer; ``criterion``: state_dict of ``PoseLoss``
  (its learned ``s_x``, ``s_q``);
* ``optimizer``, ``scheduler``: their state_dicts (``scheduler`` is ``None`` without StepLR);
* ``config``: ``to_dict(RunConfig)``, the resolved settings;
* ``scenes``: ``[{"dataset": str, "scene": str}, ...]``; list position = the model's scene index;
* ``msapr_version`` (str); ``world_size`` (int): ranks of the run that wrote it;
* ``rng``: one entry per rank, each ``{"torch": ByteTensor, "cuda": [ByteTensor] | None,
  "numpy": {...ints and an int64 tensor}, "python": {...}}``;
* ``stream``: one entry per rank, the training stream's ``state_dict()``;
* ``best_score`` (float | None): the best validation score so far (for ``RUN/best.pt``).

``RUN/last.pt`` is always the newest checkpoint; ``RUN/step-NNNNNNN.pt`` are the periodic ones
(the newest ``train.keep_checkpoints`` kept); ``RUN/best.pt`` the best by validation score.
"""

from __future__ import annotations

import os
import random
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from msapr.config.errors import MsaprError

PERIODIC = re.compile(r"^step-(\d{7})\.pt$")


class CheckpointError(MsaprError):
    """A checkpoint file that is missing, unreadable, or not an msapr checkpoint."""


# ----------------------------------------------------------------------------- RNG state


def capture_rng() -> dict[str, Any]:
    """This process's torch, CUDA, numpy and Python RNG states as tensors and ints."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002 (the global one)
    version, py_state, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {
            "version": int(version),
            "state": torch.tensor(py_state, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
    }


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        cuda = state["cuda"]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"],  # noqa: NPY002
                         n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss_next"]))


# ----------------------------------------------------------------------------- files


def save_atomic(obj: dict[str, Any], path: Path) -> Path:
    """``torch.save`` to a temporary name beside ``path``, flushed to disk, then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def link_atomic(src: Path, dst: Path) -> None:
    """Make ``dst`` the same file as ``src`` (a hard link, else a copy), replacing it atomically."""
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(src, tmp)
    except OSError:  # file systems without hard links
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def periodic_name(step: int) -> str:
    return f"step-{step:07d}.pt"


def write(run_dir: Path, ckpt: dict[str, Any], *, periodic: bool, keep: int) -> Path:
    """Write ``ckpt`` as ``RUN/last.pt`` (and as ``RUN/step-NNNNNNN.pt`` when ``periodic``).

    Periodic files beyond the newest ``keep`` are deleted (``keep <= 0`` keeps none besides
    ``last.pt``). Returns the path of ``last.pt``.
    """
    run_dir = Path(run_dir)
    last = run_dir / "last.pt"
    if periodic and keep > 0:
        step_file = save_atomic(ckpt, run_dir / periodic_name(int(ckpt["step"])))
        link_atomic(step_file, last)
        prune(run_dir, keep)
    else:
        save_atomic(ckpt, last)
    return last


def prune(run_dir: Path, keep: int) -> None:
    """Delete all but the newest ``keep`` periodic checkpoints."""
    found = sorted((int(m.group(1)), p) for p in Path(run_dir).iterdir()
                   if (m := PERIODIC.match(p.name)))
    for _, p in found[: max(len(found) - keep, 0)]:
        p.unlink(missing_ok=True)


def read(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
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


def scenes_of(ckpt: dict[str, Any]) -> list[tuple[str, str]]:
    """The checkpoint's scene list as ``(dataset, scene)`` pairs in model index order."""
    return [(s["dataset"], s["scene"]) for s in ckpt["scenes"]]


def load_model(path: str | Path, device: str | torch.device = "cpu"):
    """``(model, run_config, scenes)`` from a checkpoint alone, the model in eval mode.

    ``scenes`` is a list of ``(dataset, scene)``; its position is the model's scene index. No
    backbone weights are read from anywhere else: the checkpoint holds them all.
    """
    from msapr.config.run import run_config_from_dict
    from msapr.model import build_model

    ckpt = read(path)
    try:
        cfg = run_config_from_dict(ckpt["config"])
    except MsaprError as e:
        raise CheckpointError(f"checkpoint {path}: its saved config does not load: {e}") from None
    scenes = scenes_of(ckpt)
    model = build_model(cfg.model, num_scenes=len(scenes), load_backbone_weights=False)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path}: weights do not fit its config: {e}") from None
    return model.to(device).eval(), cfg, scenes
