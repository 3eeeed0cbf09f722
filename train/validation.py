"""Validation during training: per-scene median errors on frames held out of the training split.

The held-out frames are the stream's ``part="val"`` (``data.val_fraction`` of each scene's
training frames, never trained on: single frames chosen by a hash of the key, or whole
sequences with ``data.val_by="sequence"``); the test split is not touched. Poses are
predicted as at test time: the model picks the scene itself (argmax).

Each scene's medians are compared with the do-nothing baseline of
:mod:`msapr.manifests.baseline` (the scene's mean training position and chordal-mean
rotation) on the same frames. The run's **score** is the mean over scenes of
``(median position / baseline's + median orientation / baseline's) / 2``: unit-free, so
metres and degrees, rooms and streets weigh alike, and below 1 only when the model beats
predicting the mean pose. ``RUN/best.pt`` is the checkpoint with the lowest score.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import torch
from msapr.geometry.pose import orientation_error_deg, position_error
from msapr.model.eval_loop import run_model

Scene = tuple[str, str]


def collect(model: torch.nn.Module, batches: Iterable[dict[str, Any]],
            prepare: Callable[[dict[str, Any]], dict[str, Any]],
            lut: torch.Tensor, amp_dtype: torch.dtype | None) -> dict[str, np.ndarray]:
    """Predictions and ground truth over ``batches``, as arrays
    (:func:`msapr.model.eval_loop.run_model`, the loop ``msapr eval`` uses too).

    ``prepare`` turns a uint8 stream batch into a float one on the model's device (the test
    crop); ``lut`` maps stream scene indices to the model's. Returns ``position (N, 3)``,
    ``orientation (N, 4)`` (w-first, c2w), ``position_gt``, ``orientation_gt``, ``scene``
    (true model index) and ``scene_pred`` (N,).
    """
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (
        "position", "orientation", "position_gt", "orientation_gt", "scene", "scene_pred")}
    for batch, out, _ in run_model(model, batches, prepare, amp_dtype=amp_dtype):
        parts["position"].append(out["position"].float().cpu().numpy())
        parts["orientation"].append(out["orientation"].float().cpu().numpy())
        parts["scene_pred"].append(out["scene"].cpu().numpy())
        parts["position_gt"].append(batch["position"].cpu().numpy())
        parts["orientation_gt"].append(batch["orientation"].cpu().numpy())
        parts["scene"].append(lut.to(batch["scene"].device)[batch["scene"]].cpu().numpy())
    widths = {"position": 3, "orientation": 4, "position_gt": 3, "orientation_gt": 4}

    def cat(key: str, chunks: list[np.ndarray]) -> np.ndarray:
        if chunks:
            return np.concatenate(chunks)
        return np.zeros((0, widths[key])) if key in widths else np.zeros(0, np.int64)

    return {k: cat(k, v) for k, v in parts.items()}


def summarize(pred: dict[str, np.ndarray], model_scenes: Sequence[Scene],
              baselines: dict[Scene, Any]) -> dict[str, Any]:
    """Per-scene medians, ratios to the baseline, scene accuracy, and the overall score."""
    pos_err = position_error(pred["position"], pred["position_gt"])
    ori_err = orientation_error_deg(pred["orientation"], pred["orientation_gt"])
    scenes: dict[str, dict[str, Any]] = {}
    ratios = []
    for idx in sorted(set(pred["scene"].tolist())):
        mask = pred["scene"] == idx
        key = model_scenes[idx]
        entry: dict[str, Any] = {
            "n": int(mask.sum()),
            "median_position_m": float(np.median(pos_err[mask])),
            "median_orientation_deg": float(np.median(ori_err[mask])),
            "scene_accuracy": float(np.mean(pred["scene_pred"][mask] == idx)),
        }
        base = baselines.get(key)
        if base is not None:
            bp, bo = base.errors(pred["position_gt"][mask], pred["orientation_gt"][mask])
            entry["baseline_position_m"] = float(np.median(bp))
            entry["baseline_orientation_deg"] = float(np.median(bo))
            entry["position_ratio"] = entry["median_position_m"] / max(float(np.median(bp)),
                                                                       1e-9)
            entry["orientation_ratio"] = entry["median_orientation_deg"] / max(
                float(np.median(bo)), 1e-9)
            ratios.append((entry["position_ratio"] + entry["orientation_ratio"]) / 2)
        scenes[f"{key[0]}/{key[1]}"] = entry
    n = len(pos_err)
    return {
        "n": n,
        "score": float(np.mean(ratios)) if ratios else None,
        "scene_accuracy": float(np.mean(pred["scene_pred"] == pred["scene"])) if n else None,
        "median_position_m": float(np.median(pos_err)) if n else None,
        "median_orientation_deg": float(np.median(ori_err)) if n else None,
        "scenes": scenes,
    }
