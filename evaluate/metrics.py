"""Pose-regression metrics: per-image errors, per-scene summaries, per-dataset averages.

Conventions: positions are camera centres in world coordinates (metres), shape ``(N, 3)``;
orientations are quaternions ``(w, x, y, z)`` of the camera-to-world rotation, ``(N, 4)``
(any sign, any norm: they are normalised and ``q`` equals ``-q``). The per-image errors are
:func:`msapr.geometry.pose.position_error` and :func:`~msapr.geometry.pose.orientation_error_deg`,
the only place pose math lives.

Summaries follow the paper: the **median** per scene is the headline number, and a dataset's
number is the **average over its scenes of the per-scene medians** (not the median of the
pooled images, which would weight large scenes more). Empty selections give ``None``, never
NaN, so every summary serialises to strict JSON.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

# (name, metres, degrees): an image counts as localised when both errors are within bounds.
# 5 cm/5 deg is the classic indoor threshold; the other three are the outdoor benchmark bands.
RECALL_THRESHOLDS: tuple[tuple[str, float, float], ...] = (
    ("5cm/5deg", 0.05, 5.0),
    ("25cm/2deg", 0.25, 2.0),
    ("50cm/5deg", 0.50, 5.0),
    ("5m/10deg", 5.0, 10.0),
)


def _stat(fn, a: np.ndarray) -> float | None:
    return float(fn(a)) if a.size else None


def error_summary(pos_err: np.ndarray, ori_err: np.ndarray) -> dict[str, Any]:
    """Median, mean and 90th percentile (linear interpolation) of both errors, and recalls.

    Returns ``{"n", "median_position_m", "median_orientation_deg", "mean_position_m",
    "mean_orientation_deg", "p90_position_m", "p90_orientation_deg", "recall": {name: frac}}``;
    every statistic is ``None`` when there are no images.
    """
    pos_err = np.asarray(pos_err, np.float64)
    ori_err = np.asarray(ori_err, np.float64)
    if pos_err.shape != ori_err.shape:
        raise ValueError(f"error arrays differ in shape: {pos_err.shape} vs {ori_err.shape}")
    p90 = lambda a: np.percentile(a, 90)  # noqa: E731
    return {
        "n": int(pos_err.size),
        "median_position_m": _stat(np.median, pos_err),
        "median_orientation_deg": _stat(np.median, ori_err),
        "mean_position_m": _stat(np.mean, pos_err),
        "mean_orientation_deg": _stat(np.mean, ori_err),
        "p90_position_m": _stat(p90, pos_err),
        "p90_orientation_deg": _stat(p90, ori_err),
        "recall": recalls(pos_err, ori_err),
    }


def recalls(pos_err: np.ndarray, ori_err: np.ndarray) -> dict[str, float | None]:
    """Fraction of images with position <= m metres AND orientation <= d degrees, per band."""
    pos_err = np.asarray(pos_err, np.float64)
    ori_err = np.asarray(ori_err, np.float64)
    if not pos_err.size:
        return {name: None for name, _, _ in RECALL_THRESHOLDS}
    return {
        name: float(np.mean((pos_err <= m) & (ori_err <= d)))
        for name, m, d in RECALL_THRESHOLDS
    }


def scene_summary(
    pos_err: np.ndarray, ori_err: np.ndarray, scene_correct: np.ndarray
) -> dict[str, Any]:
    """One scene's summary: :func:`error_summary` plus scene accuracy and the split by it.

    ``scene_correct`` (N,) bool says whether the model's predicted scene was this one. Adds
    ``scene_accuracy`` and ``scene_right`` / ``scene_wrong``: ``{"n", "median_position_m",
    "median_orientation_deg"}`` over the images whose scene was classified right / wrong
    (a wrong scene sends the image through another scene's query, which is how multi-scene
    models fail worst).
    """
    correct = np.asarray(scene_correct, bool)
    pos_err = np.asarray(pos_err, np.float64)
    ori_err = np.asarray(ori_err, np.float64)
    out = error_summary(pos_err, ori_err)
    out["scene_accuracy"] = _stat(np.mean, correct.astype(np.float64))
    for name, mask in (("scene_right", correct), ("scene_wrong", ~correct)):
        out[name] = {
            "n": int(mask.sum()),
            "median_position_m": _stat(np.median, pos_err[mask]),
            "median_orientation_deg": _stat(np.median, ori_err[mask]),
        }
    return out


def average_of_medians(
    scenes: Iterable[dict[str, Any]],
    keys: Sequence[str] = ("median_position_m", "median_orientation_deg"),
) -> dict[str, float | None]:
    """The paper's per-dataset number: the plain mean over scenes of each per-scene value.

    ``scenes`` are per-scene summaries; returns ``{"avg_" + key: mean}`` per key, ``None``
    where no scene has a value.
    """
    scenes = list(scenes)
    out = {}
    for key in keys:
        values = [s[key] for s in scenes if s.get(key) is not None]
        out[f"avg_{key}"] = float(np.mean(values)) if values else None
    return out


def confusion_matrix(true_index: np.ndarray, pred_index: np.ndarray, rows: Sequence[int],
                     num_classes: int) -> np.ndarray:
    """Counts ``(len(rows), num_classes)``: row ``r`` = images whose true scene is ``rows[r]``,
    column ``c`` = predicted scene index ``c`` (the model's scene indices)."""
    true_index = np.asarray(true_index, np.int64)
    pred_index = np.asarray(pred_index, np.int64)
    out = np.zeros((len(rows), num_classes), np.int64)
    for r, idx in enumerate(rows):
        sel = pred_index[true_index == idx]
        out[r] = np.bincount(sel, minlength=num_classes)[:num_classes]
    return out
