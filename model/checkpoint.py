"""The checkpoint format: plain dicts of tensors and plain data, written atomically, loaded
safely, and the one way to rebuild a model from a file alone (:func:`load_model`).

A checkpoint loads with ``torch.load(path, weights_only=True)``, so a file from elsewhere cannot
run code. :data:`CHECKPOINT_KEYS` are its keys, in the order written, and
:func:`build_checkpoint` the one place that makes one; :func:`read_checkpoint`,
:func:`check_weights` and :func:`check_resumable` check a loaded one. Keys:

* ``step`` (int): optimiser steps done;
* ``model``: state_dict of the MS-Transformer as trained; ``criterion``: state_dict of
  ``PoseLoss`` (its learned ``s_x``, ``s_q``);
* ``ema`` (optional): state_dict of the moving average of the weights (``train.ema_decay``;
  ``ema_updates``: how many steps it has followed), the model the run hands on: what
  :func:`load_model` and ``--init-from`` load when it is there (``--resume`` reads both);
* ``optimizer``, ``scheduler``: their state_dicts (``scheduler`` is ``None`` without decays);
* ``scaler`` (optional): the state_dict of fp16's gradient scaler (``train.amp="fp16"``: its
  scale and growth count), so a resumed run scales and skips as an uninterrupted one;
* ``config``: ``to_dict(RunConfig)``, the resolved settings;
* ``scenes``: ``[{"dataset": str, "scene": str}, ...]``; list position = the model's scene index;
* ``stage``: ``{"index", "name", "step", "steps"}``, where in its recipe's stages the run is
  (``step``: optimiser steps done in that stage; the top-level ``step`` counts the run's);
* ``msapr_version`` (str); ``world_size`` (int): ranks of the run that wrote it;
* ``rng``: one entry per rank, each ``{"torch": ByteTensor, "cuda": [ByteTensor] | None,
  "numpy": {...ints and an int64 tensor}, "python": {...}}``;
* ``stream``: one entry per rank, the training stream's ``state_dict()``;
* ``best_score`` (float | None): the best validation score so far (for ``RUN/best.pt``);
* ``window`` (dict | None): the logging window in progress (``names``, ``sum``: a float
  tensor, ``steps``, ``seconds``), so a resumed run logs the same first average;
* ``skipped``: one entry per rank, ``{shard: samples skipped}`` under
  ``data.on_error="skip"`` since the run began;
* ``scene_temperature`` (optional, float > 0): the temperature of the scene probabilities
  fitted on the held-out frames at the end of training (:mod:`msapr.model.temperature`);
  absent from earlier checkpoints and those written during training.

Run folders (``RUN/last.pt``, the periodic and best checkpoints) are
:mod:`msapr.train.checkpoint`'s.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import torch
from msapr.config.errors import MsaprError
from msapr.config.run import RunConfig, run_config_from_dict
from msapr.model.ms_transformer import build_model
from msapr.storage import atomic


class CheckpointError(MsaprError):
    """A checkpoint file that is missing, unreadable, or not an msapr checkpoint."""


# Every key of a checkpoint, in the order written (DESIGN.md "Checkpoints" lists the same; a
# test compares the two).
CHECKPOINT_KEYS = (
    "step", "model", "ema", "ema_updates", "criterion", "optimizer", "scheduler", "scaler",
    "config", "scenes", "stage", "msapr_version", "world_size", "rng", "stream", "best_score",
    "window", "skipped", "scene_temperature",
)
# Present only when the run keeps a moving average of the weights (ema, ema_updates), scales
# fp16 gradients (scaler) or has fitted the scene temperature at its end (scene_temperature);
# a checkpoint written before a key existed lacks it too.
OPTIONAL_KEYS = ("ema", "ema_updates", "scaler", "scene_temperature")


def build_checkpoint(**fields: Any) -> dict[str, Any]:
    """The checkpoint of a training step from one keyword per key of :data:`CHECKPOINT_KEYS`,
    in that order; the :data:`OPTIONAL_KEYS` are left out when ``None`` (no moving average,
    no gradient scaler). A missing or unknown key is a ``ValueError``: the format has one
    builder."""
    unknown = sorted(set(fields) - set(CHECKPOINT_KEYS))
    missing = [k for k in CHECKPOINT_KEYS if k not in fields and k not in OPTIONAL_KEYS]
    if unknown or missing:
        raise ValueError(f"build_checkpoint: unknown keys {unknown}, missing keys {missing}")
    return {k: fields[k] for k in CHECKPOINT_KEYS
            if k in fields and not (k in OPTIONAL_KEYS and fields[k] is None)}


class _Recording:
    """A file object for ``torch.save`` that keeps the first write error: torch turns it
    into ``RuntimeError: ... unexpected pos``, which no longer says that the disk is full."""

    def __init__(self, f):
        self._f, self.error = f, None

    def write(self, data) -> int:
        try:
            return self._f.write(data)
        except OSError as e:
            self.error = self.error or e
            raise

    def flush(self) -> None:
        self._f.flush()


def save_checkpoint(obj: dict[str, Any], path: Path) -> Path:
    """``torch.save`` atomically (temporary name, fsync, rename); a full disk raises
    :class:`~msapr.storage.atomic.DiskFullError` naming ``path`` (its previous version, if
    any, stays as it was)."""
    path = Path(path)
    with atomic.atomic_open(path) as f:
        out = _Recording(f)
        try:
            torch.save(obj, out)
        except RuntimeError:
            if out.error is None:
                raise
            raise out.error from None  # atomic_open names the file and the free space
    return path


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """A checkpoint dict, loaded with ``weights_only=True`` (no code can run), whose
    ``step``, ``scenes``, ``config`` and ``model`` fields have the types the format says
    (a :class:`CheckpointError` names the first that does not). What a use needs besides
    is checked by :func:`check_weights` and :func:`check_resumable`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with warnings.catch_warnings():  # torch's notes on an unknown pickle protocol
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception:  # torch's message advises loading with code execution: not repeated
        raise CheckpointError(
            f"{path} is not an msapr checkpoint: it does not load as tensors and plain data "
            "alone (a pickle of other objects, or a damaged file); msapr reads only the "
            "checkpoints `msapr train` writes and never runs code from a file"
        ) from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path} is not an msapr checkpoint (not a dict)")
    missing = [k for k in ("step", "model", "config", "scenes") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path} is not an msapr checkpoint (missing {', '.join(missing)})")
    _check_fields(ckpt, path)
    return ckpt


def _bad(path: Path, field: str, what: str) -> CheckpointError:
    return CheckpointError(
        f"checkpoint {path}: field {field!r} {what}; the file is damaged or was not written "
        "by msapr train. Use another checkpoint of the run (RUN/step-*.pt, RUN/best.pt) or "
        "start a new run")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_fields(ckpt: dict[str, Any], path: Path) -> None:
    """The fields every use of a checkpoint reads."""
    if not _is_int(ckpt["step"]) or ckpt["step"] < 0:
        raise _bad(path, "step", f"is {ckpt['step']!r}, not a step count (an integer >= 0)")
    scenes = ckpt["scenes"]
    if not isinstance(scenes, list) or not scenes or not all(
            isinstance(s, dict) and isinstance(s.get("dataset"), str)
            and isinstance(s.get("scene"), str) for s in scenes):
        shown = repr(scenes)[:80]
        raise _bad(path, "scenes", f"is {shown}, not a list of {{'dataset': str, 'scene': "
                   "str}}, one per scene of the model")
    if not isinstance(ckpt["config"], dict):
        raise _bad(path, "config", f"is a {type(ckpt['config']).__name__}, not the run's "
                   "settings (a dict)")
    try:
        run_config_from_dict(ckpt["config"])
    except MsaprError as e:
        raise CheckpointError(f"checkpoint {path}: its saved config does not load: {e}") from None
    for field in ("model", "criterion", "ema"):
        state = ckpt.get(field)
        if field != "model" and state is None:
            continue
        if not isinstance(state, dict) or not all(
                isinstance(k, str) and torch.is_tensor(v) for k, v in state.items()):
            raise _bad(path, field, "is not a state_dict (names -> tensors)")
    if ckpt.get("ema") is not None and not (_is_int(ckpt.get("ema_updates"))
                                            and ckpt["ema_updates"] >= 0):
        raise _bad(path, "ema_updates", f"is {ckpt.get('ema_updates')!r}, not a step count")
    _check_temperature(ckpt, path)


def _check_temperature(ckpt: dict[str, Any], path: Path) -> None:
    """``scene_temperature``, when there, is a finite number above zero."""
    t = ckpt.get("scene_temperature")
    if t is None:
        return
    if not (isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t)
            and t > 0):
        raise _bad(path, "scene_temperature", f"is {t!r}, not a temperature (a number > 0)")


def check_weights(ckpt: dict[str, Any], path: str | Path) -> None:
    """Refuse weights (``model``, ``criterion``, ``ema``) holding NaN or infinities: such a model
    gives the same pose for every image, which must not pass as a result."""
    for field in ("model", "criterion", "ema"):
        for name, t in (ckpt.get(field) or {}).items():
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                n = int((~torch.isfinite(t)).sum())
                raise CheckpointError(
                    f"checkpoint {path}: {field} weight {name!r} holds {n} non-finite values "
                    "(NaN or inf): the training diverged or the file is damaged; use an "
                    "earlier checkpoint of the run (RUN/step-*.pt, RUN/best.pt)")


def check_resumable(ckpt: dict[str, Any], path: str | Path) -> None:
    """The fields ``--resume`` reads besides the weights: optimiser, scheduler, scaler, stage,
    ranks, RNG states, stream positions and the logging window, each of the type the
    format says."""
    path = Path(path)
    if not isinstance(ckpt.get("optimizer"), dict) or not {"state", "param_groups"} <= set(
            ckpt["optimizer"]):
        raise _bad(path, "optimizer", "is missing or not an optimizer state_dict")
    if ckpt.get("criterion") is None:
        raise _bad(path, "criterion", "is missing (the loss weights s_x, s_q)")
    if ckpt.get("scheduler") is not None and not isinstance(ckpt["scheduler"], dict):
        raise _bad(path, "scheduler", "is neither None nor a scheduler state_dict")
    why = _scaler_fault(ckpt.get("scaler"))
    if why:
        raise _bad(path, "scaler", why)
    world = ckpt.get("world_size", 1)
    if not _is_int(world) or world < 1:
        raise _bad(path, "world_size", f"is {world!r}, not a number of ranks")
    stage = ckpt.get("stage")
    if stage is not None and not (
            isinstance(stage, dict) and all(_is_int(stage.get(k)) and stage[k] >= 0
                                            for k in ("index", "step", "steps"))
            and isinstance(stage.get("name"), str)):
        raise _bad(path, "stage", f"is {stage!r}, not {{'index', 'name', 'step', 'steps'}}")
    best = ckpt.get("best_score")
    if best is not None and not (isinstance(best, (int, float)) and not isinstance(best, bool)):
        raise _bad(path, "best_score", f"is {best!r}, not a number or None")
    for field in ("rng", "stream"):
        value = ckpt.get(field)
        if value is None and field == "stream":
            continue
        if not isinstance(value, list) or len(value) != world:
            raise _bad(path, field, f"is not a list with one entry per rank ({world})")
    for rank, state in enumerate(ckpt["rng"]):
        why = _rng_fault(state)
        if why:
            raise _bad(path, f"rng[{rank}]", why)
    for rank, state in enumerate(ckpt.get("stream") or []):
        if not isinstance(state, dict):
            raise _bad(path, f"stream[{rank}]", "is not a stream state (a dict)")
    window = ckpt.get("window")
    if window is not None and not (
            isinstance(window, dict) and isinstance(window.get("names"), list)
            and torch.is_tensor(window.get("sum"))
            and window["sum"].numel() == len(window["names"])):
        raise CheckpointError(f"checkpoint {path}: field 'window' is not a logging window "
                              "(names, sum, steps); use another checkpoint of the run")


def _scaler_fault(state: Any) -> str | None:
    """Why ``state`` is not what ``torch.amp.GradScaler.state_dict`` writes (absent: fine)."""
    if state is None:
        return None
    if not isinstance(state, dict) or not {"scale", "_growth_tracker"} <= set(state):
        return "is not a gradient scaler's state_dict (scale, growth tracker)"
    scale = state["scale"]
    if not (isinstance(scale, (int, float)) and not isinstance(scale, bool)
            and math.isfinite(scale) and scale > 0):
        return f"holds scale {scale!r}, not a finite number > 0"
    if not _is_int(state["_growth_tracker"]) or state["_growth_tracker"] < 0:
        return f"holds growth tracker {state['_growth_tracker']!r}, not a count"
    return None


def read_resumable(path: str | Path) -> dict[str, Any]:
    """``RUN/last.pt`` checked for ``--resume``: every field it reads has its type
    (:func:`check_resumable`) and the weights are finite (:func:`check_weights`)."""
    ckpt = read_checkpoint(path)
    check_resumable(ckpt, path)
    check_weights(ckpt, path)
    return ckpt


def _rng_fault(state: Any) -> str | None:
    """Why ``state`` is not what :func:`msapr.train.checkpoint.capture_rng` writes."""
    if not isinstance(state, dict):
        return "is not a dict of RNG states"
    t = state.get("torch")
    if not (torch.is_tensor(t) and t.dtype == torch.uint8
            and t.numel() == torch.get_rng_state().numel()):
        return "has no torch generator state (a uint8 tensor of the size torch uses)"
    cuda = state.get("cuda")
    if cuda is not None and not (isinstance(cuda, list) and all(
            torch.is_tensor(c) and c.dtype == torch.uint8 for c in cuda)):
        return "'cuda' is neither None nor a list of uint8 tensors"
    n = state.get("numpy")
    if not (isinstance(n, dict) and isinstance(n.get("kind"), str)
            and torch.is_tensor(n.get("keys")) and n["keys"].numel() == 624
            and _is_int(n.get("pos")) and 0 <= n["pos"] <= 624 and _is_int(n.get("has_gauss"))
            and isinstance(n.get("cached_gaussian"), float)):
        return "'numpy' is not a Mersenne Twister state (kind, 624 keys, pos, gauss)"
    p = state.get("python")
    if not (isinstance(p, dict) and _is_int(p.get("version")) and torch.is_tensor(p.get("state"))
            and p["state"].numel() == 625
            and (p.get("gauss_next") is None or isinstance(p["gauss_next"], float))):
        return "'python' is not a random module state (version, 625 words, gauss_next)"
    return None


def load_weights(model: torch.nn.Module, ckpt: dict[str, Any], path: str | Path, *,
                 averaged: bool = True, fresh: tuple[str, ...] = ()) -> None:
    """``model.load_state_dict`` of the checkpoint's weights, or a :class:`CheckpointError`
    saying that they do not fit the architecture and scene count. ``averaged``: the moving
    average (``ema``) when the run kept one, the model a run hands on; else (``--resume``)
    the weights as trained (``model``). ``fresh``: submodule names (``"scene_shortlist"``)
    whose weights may be missing from the checkpoint (they keep their new values) or absent
    from the model (the checkpoint's are dropped); every other weight must fit."""
    field = "ema" if averaged and ckpt.get("ema") is not None else "model"
    state = ckpt[field]
    if fresh:
        def part(key: str) -> bool:
            return key.split(".", 1)[0] in fresh

        own = model.state_dict()
        state = {k: v for k, v in state.items() if not part(k) or k in own}
        state |= {k: v for k, v in own.items() if part(k) and k not in state}
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        detail = "; ".join(line.strip() for line in first[1:4]) or first[0]
        raise CheckpointError(
            f"checkpoint {path}: field {field!r}: the weights do not fit its config and its "
            f"{len(ckpt['scenes'])} scenes ({detail}); the file is damaged or its fields "
            "were edited: use another checkpoint of the run") from None


def checkpoint_scenes(ckpt: dict[str, Any]) -> list[tuple[str, str]]:
    """The checkpoint's scene list as ``(dataset, scene)`` pairs in model index order."""
    return [(s["dataset"], s["scene"]) for s in ckpt["scenes"]]


class LoadedModel(tuple):
    """What :func:`load_model` returns: it unpacks as ``(model, run_config, scenes)``, and
    ``step``, ``msapr_version`` and ``scene_temperature`` (``None`` when it has none) are the
    checkpoint's (what a report names), so a command reads its checkpoint once."""

    def __new__(cls, model: torch.nn.Module, config: RunConfig, scenes: list[tuple[str, str]],
                *, step: int, msapr_version: str | None,
                scene_temperature: float | None = None):
        self = super().__new__(cls, (model, config, scenes))
        self.step, self.msapr_version = step, msapr_version
        self.scene_temperature = scene_temperature
        return self

    @property
    def model(self) -> torch.nn.Module:
        return self[0]

    @property
    def config(self) -> RunConfig:
        return self[1]

    @property
    def scenes(self) -> list[tuple[str, str]]:
        return self[2]


def load_model(path: str | Path, device: str | torch.device = "cpu") -> LoadedModel:
    """``(model, run_config, scenes)`` from a checkpoint alone, the model in eval mode
    (a :class:`LoadedModel`, which also carries the checkpoint's ``step`` and
    ``msapr_version``).

    ``scenes`` is a list of ``(dataset, scene)``; its position is the model's scene index. No
    backbone weights are read from anywhere else: the checkpoint holds them all. Every
    command that uses a model (eval, predict, export, attention) loads it here, so a
    damaged file, weights that do not fit, or non-finite weights are refused alike.
    """
    ckpt = read_checkpoint(path)
    check_weights(ckpt, path)
    cfg = run_config_from_dict(ckpt["config"])
    scenes = checkpoint_scenes(ckpt)
    model = build_model(cfg.model, num_scenes=len(scenes), load_backbone_weights=False)
    load_weights(model, ckpt, path)
    t = ckpt.get("scene_temperature")
    return LoadedModel(model.to(device).eval(), cfg, scenes, step=ckpt["step"],
                       msapr_version=ckpt.get("msapr_version"),
                       scene_temperature=None if t is None else float(t))
