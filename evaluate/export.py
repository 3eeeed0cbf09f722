"""Self-contained exports of a trained model for thin clients: ``.pt2`` and ONNX.

The exported program takes what a client has, a uint8 RGB batch ``images (B, 3, S, S)``
already resized and centre-cropped to the model's crop ``S`` (see
:mod:`msapr.evaluate.preprocess`; the resize and crop are image-size dependent and stay on
the client), and does the rest inside: to float, ``/ 255``, the model's own normalisation,
the forward pass. It returns, in this order:

* ``scene_log_probs (B, N)``: log-probabilities over the checkpoint's scenes, at the
  checkpoint's ``scene_temperature`` when it has one (baked into the program:
  :class:`msapr.model.temperature.Tempered`; the metadata's ``scene_temperature`` says which,
  ``null`` for none). ``exp`` of its row is the scene probabilities: the argmax's is
  ``scene_prob``, the second largest the runner-up's;
* ``position (B, 3)``: camera centre in world coordinates (metres) for the argmax scene;
* ``orientation (B, 4)``: unit quaternion ``(w, x, y, z)``, ``w >= 0``, of the
  camera-to-world rotation.

The batch size is dynamic. Each file carries a JSON description (:func:`export_metadata`:
scene names in index order, input spec, preprocessing, pose convention, the run config):
in a ``.pt2`` as the extra file ``msapr.json``; in ONNX as the model's ``metadata_props``
``msapr`` (the JSON) and ``scenes`` (a JSON list of ``dataset/scene``).
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import logging
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from msapr.config.choices import ExportFormat, check
from msapr.config.errors import MsaprError
from msapr.config.extras import install_hint
from msapr.config.redact import redact
from msapr.config.structured import to_dict
from msapr.config.version import MSAPR_VERSION
from msapr.evaluate.predict import Scenes, scene_names
from msapr.geometry.pose import POSE_CONVENTION
from msapr.geometry.pose_torch import canonical_quat
from msapr.model.checkpoint import load_model
from msapr.model.temperature import Tempered
from msapr.storage import atomic
from torch import nn

OUTPUT_NAMES = ("scene_log_probs", "position", "orientation")
METADATA_FILE = "msapr.json"  # the .pt2 extra file holding export_metadata()
FORMAT_VERSION = 1
INSTALL_HINT = install_hint("export")


class UInt8Model(nn.Module):
    """The MS-Transformer behind a uint8 interface: ``images (B, 3, S, S)`` uint8 RGB in,
    ``(scene_log_probs (B, N), position (B, 3), orientation (B, 4))`` out (w-first c2w
    quaternion with ``w >= 0``), the scene chosen by the classifier's argmax."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.model(images.to(torch.float32) / 255.0)
        # The model leaves the quaternion's sign free; clients get the convention, w >= 0.
        return out["scene_log_probs"], out["position"], canonical_quat(out["orientation"])


def export_metadata(cfg: Any, scenes: Scenes, temperature: float | None = None
                    ) -> dict[str, Any]:
    """The description stored in every exported file (plain JSON data); ``temperature``:
    the one baked into ``scene_log_probs`` (``None``: none)."""
    crop = cfg.augment.crop
    return {
        "format_version": FORMAT_VERSION,
        "msapr_version": MSAPR_VERSION,
        "scenes": scene_names(scenes),
        "input": {"name": "images", "dtype": "uint8", "shape": ["batch", 3, crop, crop],
                  "layout": "RGB, channels first, 0..255"},
        "outputs": list(OUTPUT_NAMES),
        "scene_temperature": temperature,
        "preprocess": {
            "resize_short": cfg.augment.resize_short,
            "crop": crop,
            "rule": "resize the short side down to resize_short (never up, 0 = keep; up to "
                    "crop if smaller than crop), then take the centre crop x crop square",
        },
        "pose_convention": POSE_CONVENTION,
        "config": redact(to_dict(cfg)),
    }


def _example(crop: int, batch: int = 2) -> torch.Tensor:
    # Batch 2, not 1: torch.export specialises a dimension whose example size is 0 or 1.
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (batch, 3, crop, crop), dtype=torch.uint8, generator=g)


def export_program(model: nn.Module, crop: int) -> torch.export.ExportedProgram:
    """``torch.export`` of :class:`UInt8Model` around an eval-mode ``model``, batch dynamic."""
    wrapper = UInt8Model(model).eval()
    batch = torch.export.Dim("batch", min=1, max=4096)
    with torch.no_grad():
        return torch.export.export(wrapper, (_example(crop),),
                                   dynamic_shapes={"images": {0: batch}}, strict=False)


def save_pt2(program: torch.export.ExportedProgram, meta: dict[str, Any], out: Path) -> None:
    # The temporary name keeps the suffix: torch.export.save warns about other names.
    with atomic.replacing(out, keep_suffix=True) as tmp:
        torch.export.save(program, tmp, extra_files={METADATA_FILE: json.dumps(meta)})


def require_onnx(run: bool = False) -> None:
    """A clear error when the optional ONNX packages are missing: onnx and onnxscript to
    export, onnxruntime (alone) to run."""
    needed = ["onnxruntime"] if run else ["onnx", "onnxscript"]
    missing = [m for m in needed if importlib.util.find_spec(m) is None]
    if missing:
        raise MsaprError(f"ONNX {'inference' if run else 'export'} needs the package(s) "
                         f"{', '.join(missing)}: {INSTALL_HINT}")


@contextlib.contextmanager
def _quiet_onnx_exporter():
    # The exporter logs a warning per torchvision op it cannot register (torchvision is not a
    # dependency) and a line per op it does not constant-fold: noise for a user.
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "onnxscript", "onnx_ir")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def save_onnx(program: torch.export.ExportedProgram, meta: dict[str, Any], out: Path) -> None:
    require_onnx()
    with _quiet_onnx_exporter():
        onnx_program = torch.onnx.export(
            program, input_names=["images"], output_names=list(OUTPUT_NAMES), dynamo=True,
            verbose=False,
        )
    onnx_program.model.metadata_props["msapr"] = json.dumps(meta)
    onnx_program.model.metadata_props["scenes"] = json.dumps(meta["scenes"])
    # Weights inline: one file a client can copy (ONNX allows that up to 2 GB).
    with atomic.replacing(out, keep_suffix=True) as tmp:
        onnx_program.save(tmp, external_data=False)


def export_model(model: nn.Module, cfg: Any, scenes: Scenes,
                 fmt: ExportFormat, out: str | Path,
                 program: torch.export.ExportedProgram | None = None) -> Path:
    """Export a loaded, eval-mode model to ``out`` in format ``fmt``; returns ``out``. A
    :class:`~msapr.model.temperature.Tempered` model exports with its temperature.

    ``program``: this model's :func:`export_program`, to reuse when writing both formats
    (``torch.export`` is the slow part)."""
    out = Path(out)
    check(ExportFormat, fmt, "--format")
    if fmt == "onnx":
        require_onnx()
    out.parent.mkdir(parents=True, exist_ok=True)
    model = model.to("cpu").eval()
    meta = export_metadata(cfg, scenes, getattr(model, "scene_temperature", None))
    if program is None:
        program = export_program(model, cfg.augment.crop)
    (save_onnx if fmt == "onnx" else save_pt2)(program, meta, out)
    return out


# Float32 reorderings stay near 1e-5; more than this is a wrong program.
CHECK_TOLERANCE = 1e-3


def export_checked(model: nn.Module, cfg: Any, scenes: Scenes, fmt: ExportFormat,
                   out: str | Path) -> float:
    """Export like :func:`export_model`, run the file once against ``model``
    (:func:`check_export`) and only then put it at ``out``; returns the largest difference.
    A file that differs by more than :data:`CHECK_TOLERANCE` is removed, never published
    (``out`` keeps what it held before)."""
    out = Path(out)
    staged = out.with_name(f".{out.stem}{atomic.TMP_TAG}{os.getpid()}-check{out.suffix}")
    try:
        export_model(model, cfg, scenes, fmt, staged)
        diff = check_export(model, staged)
        if not diff <= CHECK_TOLERANCE:
            raise MsaprError(
                f"{out}: the exported model differs from PyTorch by {diff:.2e} (> "
                f"{CHECK_TOLERANCE:g}), so it was not written; please report this with the "
                "checkpoint's config")
        atomic.commit(staged, out)
    finally:
        staged.unlink(missing_ok=True)
    return diff


def export(checkpoint: str | Path, fmt: ExportFormat, out: str | Path) -> Path:
    """Export the model of a checkpoint (``msapr export``), at its scene temperature;
    returns the written path."""
    loaded = load_model(checkpoint, device="cpu")
    model = Tempered(loaded.model, loaded.scene_temperature)
    return export_model(model, loaded.config, loaded.scenes, fmt, out)


@dataclass
class ExportedModel:
    """An exported file loaded for inference: ``run(images)`` takes a uint8 ``(B, 3, S, S)``
    array or tensor and returns numpy arrays keyed by ``OUTPUT_NAMES``."""

    path: Path
    metadata: dict[str, Any]
    _run: Any

    def run(self, images: np.ndarray | torch.Tensor) -> dict[str, np.ndarray]:
        return dict(zip(OUTPUT_NAMES, self._run(images), strict=True))


def load_exported(path: str | Path, threads: int | None = None) -> ExportedModel:
    """Load a ``.pt2`` (``torch.export.load``) or ``.onnx`` (onnxruntime, CPU) export.

    ``threads``: onnxruntime's intra-op threads (default: its own choice, one per core); a
    ``.pt2`` runs on torch's threads (``torch.set_num_threads``)."""
    path = Path(path)
    if not path.is_file():
        raise MsaprError(f"{path}: no such exported model")
    if path.suffix == ".onnx":
        require_onnx(run=True)
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        props = sess.get_modelmeta().custom_metadata_map
        if "msapr" not in props:
            raise MsaprError(f"{path}: not an msapr export (no 'msapr' metadata)")

        def run_onnx(images: np.ndarray | torch.Tensor) -> list[np.ndarray]:
            x = images.numpy() if isinstance(images, torch.Tensor) else np.asarray(images)
            return sess.run(list(OUTPUT_NAMES), {"images": x.astype(np.uint8, copy=False)})

        return ExportedModel(path, json.loads(props["msapr"]), run_onnx)
    extra = {METADATA_FILE: ""}
    try:
        with warnings.catch_warnings():
            # torch's own pytree deprecation inside its loader; nothing a user can act on.
            warnings.filterwarnings("ignore", message=".*LeafSpec", category=FutureWarning)
            program = torch.export.load(path, extra_files=extra)
    except Exception as e:
        raise MsaprError(f"{path}: cannot load as a torch.export program ({e})") from None
    if not extra[METADATA_FILE]:
        raise MsaprError(f"{path}: not an msapr export (no {METADATA_FILE} inside)")
    module = program.module()

    def run_pt2(images: np.ndarray | torch.Tensor) -> list[np.ndarray]:
        x = images if isinstance(images, torch.Tensor) else torch.from_numpy(np.asarray(images))
        with torch.no_grad():
            return [t.numpy() for t in module(x.to(torch.uint8))]

    return ExportedModel(path, json.loads(extra[METADATA_FILE]), run_pt2)


def check_export(model: nn.Module, path: str | Path, batch: int = 2, seed: int = 0) -> float:
    """Largest absolute difference between an exported file and ``model`` (eval mode, CPU)
    over all outputs, on a random uint8 batch at the file's crop size."""
    exported = load_exported(path)
    crop = int(exported.metadata["input"]["shape"][2])
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (batch, 3, crop, crop), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        want = [t.numpy() for t in UInt8Model(model.to("cpu").eval())(images)]
    got = exported.run(images)
    return max(float(np.abs(got[n] - w).max()) for n, w in zip(OUTPUT_NAMES, want, strict=True))
