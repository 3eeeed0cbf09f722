"""Import the reference implementation's released checkpoints as msapr models.

The reference (github.com/yolish/multi-scene-pose-transformer, model ``ems-transposenet``)
saves ``model.state_dict()`` with these names; each maps one to one onto msapr's:

    backbone.0.body.<efficientnet_pytorch B0>  -> backbone.trunk.<same> (cut after level 4)
    backbone.1.row_embed.weight (50, C/2)      -> {position,orientation}.pos_embed.row_embed
    backbone.1.col_embed.weight (50, C/2)      -> {position,orientation}.pos_embed.col_embed
    transformer_t.<encoder|decoder>...         -> position.transformer.<same>
    transformer_rot.<encoder|decoder>...       -> orientation.transformer.<same>
    input_proj_t / input_proj_rot              -> position / orientation .input_proj
    query_embed_t / query_embed_rot .weight    -> position / orientation .queries.weight
    scene_embed                                -> scene_classifier
    regressor_head_t / regressor_head_rot      -> position / orientation .head (fc_h, fc_o)

The architecture (C_d, layer counts, MLP widths, scenes, endpoints) is read from the shapes;
the number of heads is not in any shape and must be given (the reference ran 8). Its
positional tables are shared by both branches, so the imported config sets
``share_pos_embed``. The variant with one head pair per scene (``MSTransPoseNet``) is refused.

The reference's quaternions are in whatever frame its CSV files used (its Cambridge files copy
the dataset's world-to-camera rotations; its 7Scenes files do not say), so the caller names
it: with ``frame="w2c"`` the orientation head's output is conjugated in the weights (negating
the x, y, z rows of its last layer), which turns the model's output into msapr's
camera-to-world convention exactly.
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Any

import torch
from msapr.config.choices import Convention, check
from msapr.config.errors import MsaprError
from msapr.config.redact import redact
from msapr.config.run import ModelConfig
from msapr.config.run import preset as get_preset
from msapr.config.structured import to_dict
from msapr.config.version import MSAPR_VERSION
from msapr.geometry.pose_torch import quat_conjugate
from msapr.model.checkpoint import save_checkpoint
from msapr.model.efficientnet import _beyond_cut
from msapr.model.loss import PoseLoss
from msapr.model.ms_transformer import build_model
from msapr.model.safe_load import load_tensors

_PREFIXES = (
    ("transformer_t.", "position.transformer."),
    ("transformer_rot.", "orientation.transformer."),
    ("input_proj_t.", "position.input_proj."),
    ("input_proj_rot.", "orientation.input_proj."),
    ("query_embed_t.", "position.queries."),
    ("query_embed_rot.", "orientation.queries."),
    ("scene_embed.", "scene_classifier."),
    ("regressor_head_t.", "position.head."),
    ("regressor_head_rot.", "orientation.head."),
)
# B0's channels at each reduction level: the projections' input widths give the endpoints.
_LEVEL_OF_CHANNELS = {16: 1, 24: 2, 40: 3, 112: 4, 320: 5}


def _layers(sd: dict[str, torch.Tensor], prefix: str) -> int:
    pat = re.compile(re.escape(prefix) + r"layers\.(\d+)\.")
    found = {int(m.group(1)) for k in sd if (m := pat.match(k))}
    return max(found) + 1 if found else 0


def reference_model_config(sd: dict[str, torch.Tensor], nhead: int = 8,
                           base: ModelConfig | None = None) -> tuple[ModelConfig, int]:
    """The msapr ``ModelConfig`` (``base`` with the architecture replaced) and the number of
    scenes of a reference state dict."""
    need = ["query_embed_t.weight", "transformer_t.encoder.layers.0.linear1.weight",
            "regressor_head_t.fc_h.weight", "input_proj_t.weight", "input_proj_rot.weight",
            "backbone.1.row_embed.weight"]
    if any(k.startswith("regressor_head_t.0.") for k in sd):
        raise MsaprError("this reference checkpoint has one regression head per scene "
                         "(MSTransPoseNet); msapr implements the shared-head model the "
                         "reference trains by default (ems-transposenet)")
    missing = [k for k in need if k not in sd]
    if missing:
        raise MsaprError(f"not a reference MS-Transformer (ems-transposenet) state dict: "
                         f"no {', '.join(missing)}")
    n, d = sd["query_embed_t.weight"].shape
    levels = []
    for key in ("input_proj_t.weight", "input_proj_rot.weight"):
        ch = sd[key].shape[1]
        if ch not in _LEVEL_OF_CHANNELS:
            raise MsaprError(f"{key} reads {ch} channels: not an EfficientNet-B0 endpoint")
        levels.append(_LEVEL_OF_CHANNELS[ch])
    cfg = dataclasses.replace(
        base or ModelConfig(),
        backbone="efficientnet-b0",
        backbone_weights="none",  # the checkpoint holds the backbone
        position_endpoint=levels[0],
        orientation_endpoint=levels[1],
        d_model=int(d),
        nhead=int(nhead),
        dim_feedforward=int(sd["transformer_t.encoder.layers.0.linear1.weight"].shape[0]),
        enc_layers_position=_layers(sd, "transformer_t.encoder."),
        dec_layers_position=_layers(sd, "transformer_t.decoder."),
        enc_layers_orientation=_layers(sd, "transformer_rot.encoder."),
        dec_layers_orientation=_layers(sd, "transformer_rot.decoder."),
        head_hidden=int(sd["regressor_head_t.fc_h.weight"].shape[0]),
        pos_embed_size=int(sd["backbone.1.row_embed.weight"].shape[0]),
        share_pos_embed=True,
        position_frame="world",  # its heads regress world coordinates
    )
    cfg.validate()
    return cfg, int(n)


def convert_state_dict(sd: dict[str, torch.Tensor], frame: Convention,
                       kept_blocks: int) -> dict[str, torch.Tensor]:
    """msapr-named tensors from a reference state dict (see the module docstring).
    ``kept_blocks``: how many backbone blocks the msapr model builds."""
    check(Convention, frame, "frame (the reference's quaternion frame)")
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in sd.items():
        if key.startswith("backbone.0.body."):
            sub = key[len("backbone.0.body."):]
            if not _beyond_cut(sub, kept_blocks):
                out["backbone.trunk." + sub] = value
            continue
        if key.startswith("backbone.1."):
            table = key[len("backbone.1."):].removesuffix(".weight")
            if table not in ("row_embed", "col_embed"):
                unknown.append(key)
                continue
            for branch in ("position", "orientation"):
                out[f"{branch}.pos_embed.{table}"] = value
            continue
        for old, new in _PREFIXES:
            if key.startswith(old):
                out[new + key[len(old):]] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise MsaprError(f"the reference state dict has tensors msapr does not know: "
                         f"{', '.join(unknown[:4])}")
    if frame == "w2c":
        # q_c2w = conjugate(q_w2c): conjugate the head's output rows (dimension 0).
        for name in ("orientation.head.fc_o.weight", "orientation.head.fc_o.bias"):
            out[name] = quat_conjugate(out[name].movedim(0, -1)).movedim(-1, 0)
    return out


def read_reference_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """A reference checkpoint's state dict (``torch.load`` with ``weights_only``)."""
    path = Path(os.path.expanduser(str(path)))
    if not path.is_file():
        raise MsaprError(f"{path}: no such reference checkpoint")
    try:
        sd = load_tensors(path)
    except Exception as e:
        raise MsaprError(f"{path}: cannot read it as a state dict ({type(e).__name__})") from None
    if isinstance(sd, dict) and isinstance(sd.get("model_state_dict"), dict):
        sd = sd["model_state_dict"]
    if not isinstance(sd, dict):
        raise MsaprError(f"{path}: not a state dict")
    # Saved from a DataParallel/DDP wrapper.
    return {k.removeprefix("module."): v for k, v in sd.items()}


def import_reference(sd: dict[str, torch.Tensor], frame: Convention,
                     nhead: int = 8, base: ModelConfig | None = None):
    """``(model in eval mode, ModelConfig, num_scenes)`` from a reference state dict."""
    cfg, num_scenes = reference_model_config(sd, nhead=nhead, base=base)
    model = build_model(cfg, num_scenes, load_backbone_weights=False)
    converted = convert_state_dict(sd, frame, kept_blocks=len(model.backbone.trunk._blocks))
    result = model.load_state_dict(converted, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise MsaprError("the reference state dict does not fit the inferred architecture: "
                         f"missing {result.missing_keys[:3]}, unexpected "
                         f"{result.unexpected_keys[:3]}")
    return model.eval(), cfg, num_scenes


# Scene order of the reference's own label files (ids assigned alphabetically per file).
REFERENCE_SCENES = {
    "7scenes": ["chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs"],
    "cambridge": ["KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch"],
}


def write_msapr_checkpoint(src: str | Path, out: str | Path, scenes: list[dict[str, str]],
                           frame: Convention, nhead: int = 8,
                           preset: str = "reference-7scenes") -> Path:
    """Convert the reference checkpoint ``src`` into an msapr checkpoint ``out`` that
    ``msapr eval`` / ``load_model`` read. ``scenes``: ``[{"dataset", "scene"}, ...]`` in the
    reference's scene-index order (e.g. ``REFERENCE_SCENES``); the run config is ``preset``
    with the architecture read from the file."""
    sd = read_reference_checkpoint(src)
    run = get_preset(preset)
    model, cfg, num_scenes = import_reference(sd, frame, nhead=nhead, base=run.model)
    if len(scenes) != num_scenes:
        raise MsaprError(f"{src} has {num_scenes} scenes but {len(scenes)} scene names were "
                         "given; list them in the reference's scene-index order")
    run.model = cfg
    ckpt: dict[str, Any] = {
        "step": 0,
        "model": model.state_dict(),
        "criterion": PoseLoss(run.loss).state_dict(),
        "optimizer": None,
        "scheduler": None,
        "config": redact(to_dict(run)),
        "scenes": [{"dataset": s["dataset"], "scene": s["scene"]} for s in scenes],
        "msapr_version": MSAPR_VERSION,
        "world_size": 1,
        "rng": None,
        "stream": None,
        "best_score": None,
        "imported_from": str(src),
    }
    return save_checkpoint(ckpt, Path(out))
