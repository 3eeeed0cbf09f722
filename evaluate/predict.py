"""Run a trained checkpoint on a user's image files: scene, position and orientation each.

Every image goes through the model's own test preprocessing
(:mod:`msapr.evaluate.preprocess`: the training resize, then the centre crop), so images of
any size work. A file that cannot be read is reported (``on_skip``) and skipped; the run
goes on. Output poses follow the project's convention: position = camera centre in world
coordinates (metres), orientation = unit quaternion ``(w, x, y, z)``, ``w >= 0``, of the
camera-to-world rotation.
"""

from __future__ import annotations

import csv
import io
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from msapr.config.errors import MsaprError
from msapr.config.version import MSAPR_VERSION
from msapr.console import Progress
from msapr.evaluate.preprocess import ImageReadError, expand_inputs, preprocess_file
from msapr.geometry.pose import POSE_CONVENTION
from msapr.geometry.pose_torch import canonical_quat
from msapr.model.checkpoint import load_model
from msapr.model.device import resolve_device
from msapr.model.inference import inference_model
from msapr.model.temperature import tempered
from msapr.model.threads import set_threads
from msapr.storage import atomic

CSV_COLUMNS = ("file", "dataset", "scene", "scene_prob", "x", "y", "z", "qw", "qx", "qy", "qz",
               "runner_up_dataset", "runner_up_scene", "runner_up_prob", "abstained")


Scenes = list[tuple[str, str]] | list[dict[str, str]]


def scene_pairs(scenes: Scenes) -> list[tuple[str, str]]:
    """``(dataset, scene)`` pairs in the model's index order, from ``load_model``'s tuples or
    a checkpoint file's ``{"dataset", "scene"}`` dicts."""
    return [(s["dataset"], s["scene"]) if isinstance(s, dict) else (s[0], s[1]) for s in scenes]


def scene_names(scenes: Scenes) -> list[str]:
    """``dataset/scene`` for each of a checkpoint's scenes, in the model's index order."""
    return [f"{d}/{s}" for d, s in scene_pairs(scenes)]


def scene_index(scenes: Scenes, name: str) -> int:
    """The model's index of ``name`` (``DATASET/SCENE``, or ``SCENE`` when that is unique)."""
    names = scene_names(scenes)
    if name in names:
        return names.index(name)
    matches = [i for i, (_, s) in enumerate(scene_pairs(scenes)) if s == name]
    if len(matches) == 1:
        return matches[0]
    listed = ", ".join(names)
    if matches:
        raise MsaprError(f"--scene {name!r} is ambiguous; name it as DATASET/SCENE: {listed}")
    raise MsaprError(f"--scene {name!r} is not a scene of this checkpoint; it has: {listed}")


def _sig(v: float) -> float:
    # float32 carries ~7 significant digits; printing more only adds noise to the files.
    return float(f"{v:.7g}")


@torch.inference_mode()
def forward_images(model: torch.nn.Module, images: torch.Tensor,
                   scene: int | None = None) -> dict[str, torch.Tensor]:
    """The model on a uint8 batch ``(B, 3, S, S)``: its output dict, on the CPU.

    ``scene`` forces the model's scene selection (and so the regression heads' inputs) to
    that index for the whole batch; otherwise each image uses its argmax scene.
    """
    device = next(model.parameters()).device
    x = images.to(device, non_blocking=True).float().div_(255.0)
    sel = None if scene is None else torch.full((x.shape[0],), scene, dtype=torch.long,
                                                device=device)
    out = model(x, scene=sel)
    return {k: v.detach().cpu() for k, v in out.items() if isinstance(v, torch.Tensor)}


def _batches(files: list[Path], batch_size: int, crop: int, resize_short: int,
             on_skip: Callable[[Path, str], None]
             ) -> Iterable[tuple[list[Path], torch.Tensor]]:
    paths: list[Path] = []
    images: list[torch.Tensor] = []
    for f in files:
        try:
            images.append(preprocess_file(f, crop, resize_short).image)
            paths.append(f)
        except ImageReadError as e:
            on_skip(f, str(e))
            continue
        except Exception as e:  # one odd file (an exotic mode, a Pillow bug) must not end the run
            on_skip(f, f"{f}: cannot use the image ({type(e).__name__}: {e})")
            continue
        if len(images) == batch_size:
            yield paths, torch.stack(images)
            paths, images = [], []
    if images:
        yield paths, torch.stack(images)


def _default_on_skip(path: Path, reason: str) -> None:
    print(f"skipped {reason}", file=sys.stderr)


@dataclass(frozen=True)
class Confidence:
    """How :func:`predict_files` states its scene probabilities: at ``temperature`` (the
    checkpoint's ``scene_temperature``; ``None``: as the model gives them), abstaining below
    ``min_scene_prob``."""

    temperature: float | None = None
    min_scene_prob: float = 0.0


def predict_files(model: torch.nn.Module, scenes: Scenes, files: list[Path], *,
                  crop: int, resize_short: int, scene: int | None = None, batch_size: int = 16,
                  on_skip: Callable[[Path, str], None] = _default_on_skip,
                  on_batch: Callable[[int], None] | None = None,
                  confidence: Confidence = Confidence()) -> list[dict]:
    """Predictions for ``files`` with a loaded model (see :func:`predict` for the rows).
    ``on_batch(n)``: called after each batch with its number of images."""
    pairs = scene_pairs(scenes)
    rows: list[dict] = []
    for paths, images in _batches(files, batch_size, crop, resize_short, on_skip):
        out = forward_images(model, images, scene)
        probs = tempered(out["scene_log_probs"], confidence.temperature).exp()
        chosen = out["scene"].long()
        quats = canonical_quat(out["orientation"].double())  # the convention: unit, w >= 0
        for i, path in enumerate(paths):
            k = int(chosen[i])
            rows.append({
                "file": str(path),
                "dataset": pairs[k][0],
                "scene": pairs[k][1],
                "scene_index": k,
                "scene_prob": _sig(float(probs[i, k])),
                "scene_forced": scene is not None,
                "position": [_sig(float(v)) for v in out["position"][i]],
                "orientation": [_sig(float(v)) for v in quats[i]],
                **_runner_up(probs[i], k, pairs),
                "abstained": float(probs[i, k]) < confidence.min_scene_prob,
            })
        if on_batch is not None:
            on_batch(len(paths))
    return rows


def _runner_up(probs: torch.Tensor, chosen: int, pairs: list[tuple[str, str]]) -> dict:
    """The most probable scene besides ``chosen`` and its probability (``None`` names and
    probability 0 for a model of one scene)."""
    others = probs.double().clone()
    others[chosen] = -1.0
    if len(pairs) < 2:
        return {"runner_up_dataset": None, "runner_up_scene": None, "runner_up_prob": 0.0}
    j = int(torch.argmax(others))
    return {"runner_up_dataset": pairs[j][0], "runner_up_scene": pairs[j][1],
            "runner_up_prob": _sig(float(probs[j]))}


def rows_to_csv(rows: list[dict]) -> str:
    """The CSV text of prediction rows: one line per image, columns ``CSV_COLUMNS``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([r["file"], r["dataset"], r["scene"], r["scene_prob"], *r["position"],
                    *r["orientation"], r["runner_up_dataset"] or "", r["runner_up_scene"] or "",
                    r["runner_up_prob"], str(r["abstained"]).lower()])
    return buf.getvalue()


def predict(checkpoint: str | Path, inputs: list[str | Path], scene: str | None = None,
            out_csv: str | Path | None = None, out_json: str | Path | None = None, *,
            batch_size: int = 16, device: str = "auto", precision: str = "fp32",
            on_skip: Callable[[Path, str], None] = _default_on_skip, threads: int = 0,
            progress: bool = False, min_scene_prob: float = 0.0,
            temperature: bool = True) -> list[dict]:
    """Predict scene and pose for image files and directories of images.

    ``inputs``: files and directories (a directory stands for its image files, sorted by
    name). ``scene``: ``DATASET/SCENE`` (or a unique ``SCENE``) forces the scene selection;
    ``scene_prob`` is then the classifier's probability of that scene. Probabilities are at
    the checkpoint's ``scene_temperature`` when it has one and ``temperature`` is on.
    ``min_scene_prob``: a row whose ``scene_prob`` is below it has ``abstained`` true (it is
    kept, with its pose: what to do with it is the caller's call).

    Returns one dict per readable image, in input order::

        {"file", "dataset", "scene", "scene_index", "scene_prob", "scene_forced",
         "position": [x, y, z], "orientation": [w, x, y, z],
         "runner_up_dataset", "runner_up_scene", "runner_up_prob", "abstained"}

    Unreadable files are passed to ``on_skip(path, reason)`` and left out. ``out_csv`` gets
    the columns ``CSV_COLUMNS``; ``out_json`` gets the rows together with the scenes, the
    preprocessing used and the skipped files. Both are written atomically. ``precision``:
    ``fp32`` or ``bf16`` (:func:`msapr.model.inference.for_inference`). ``threads``: CPU
    compute threads (0: :func:`msapr.model.threads.choose_threads`); ``progress``: show the
    images done and the time left (stderr).
    """
    # Output paths first: a run must not end in a traceback after all its work.
    for path, option, example in ((out_csv, "--csv", "predictions.csv"),
                                  (out_json, "--json", "predictions.json")):
        if path is not None:
            atomic.check_output_file(Path(path), option, example)
    if not 0.0 <= min_scene_prob <= 1.0:
        raise MsaprError(f"--min-scene-prob must be in [0, 1], got {min_scene_prob}")
    files = expand_inputs(inputs)
    if not files:
        raise MsaprError("no input images: name image files or directories that hold some")
    set_threads(threads, workers=0)  # images are read in this process
    loaded = load_model(checkpoint, device=str(resolve_device(device)))
    model, cfg, scenes = loaded
    model = inference_model(model, precision)
    confidence = Confidence(loaded.scene_temperature if temperature else None, min_scene_prob)
    forced = None if scene is None else scene_index(scenes, scene)
    skipped: list[dict[str, str]] = []

    bar = Progress("predicting", len(files), unit="images", enabled=progress)

    def skip(path: Path, reason: str) -> None:
        skipped.append({"file": str(path), "error": reason})
        on_skip(path, reason)
        bar.advance()

    crop, resize_short = cfg.augment.crop, cfg.augment.resize_short
    with bar:
        rows = predict_files(model, scenes, files, crop=crop, resize_short=resize_short,
                             scene=forced, batch_size=batch_size, on_skip=skip,
                             on_batch=bar.advance, confidence=confidence)
    if out_csv is not None:
        atomic.write_text(Path(out_csv), rows_to_csv(rows))
    if out_json is not None:
        doc: dict[str, Any] = {
            "checkpoint": str(checkpoint),
            "scenes": scene_names(scenes),
            "preprocess": {"resize_short": resize_short, "crop": crop},
            "pose_convention": POSE_CONVENTION,
            "msapr_version": MSAPR_VERSION,
            "scene_temperature": confidence.temperature,
            "min_scene_prob": min_scene_prob,
            "abstained": sum(r["abstained"] for r in rows),
            "predictions": rows,
            "skipped": skipped,
        }
        atomic.write_json(Path(out_json), doc, indent=2)
    return rows
