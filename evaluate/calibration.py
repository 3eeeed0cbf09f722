"""Whether the scene probabilities mean what they say, and what abstaining buys.

* **Top-label calibration**: the images binned by the probability of the scene the model
  chose (``scene_prob``, :data:`ECE_BINS` equal-width bins on ``[0, 1]``, each ``(lo, hi]``);
  a bin's accuracy is the share of its images whose scene was right. The expected
  calibration error (ECE) is the image-weighted mean of ``|accuracy - mean scene_prob|``
  over the bins: 0 when every stated probability is the observed accuracy.
* **Coverage / accuracy**: answer only the images whose ``scene_prob`` reaches a threshold;
  as the threshold rises, fewer images are answered (coverage) and, for a useful
  probability, more of them right (accuracy).

Inputs are per-image arrays (the ``scene_prob`` and ``scene_correct`` columns of
``predictions.parquet``); every result is plain JSON data, ``None`` where there are no images.
"""

from __future__ import annotations

from typing import Any

import numpy as np

ECE_BINS = 15
COVERAGE_POINTS = tuple(round(0.1 * k, 1) for k in range(1, 11))


def _bin_index(confidence: np.ndarray, bins: int) -> np.ndarray:
    """Each confidence's bin, ``(lo, hi]`` intervals (a confidence of 0 joins the first)."""
    return np.clip(np.ceil(confidence * bins).astype(np.int64) - 1, 0, bins - 1)


def reliability(confidence: np.ndarray, correct: np.ndarray, bins: int = ECE_BINS
                ) -> list[dict[str, Any]]:
    """The non-empty bins: ``{"lo", "hi", "n", "confidence" (mean), "accuracy"}``."""
    confidence = np.asarray(confidence, np.float64)
    correct = np.asarray(correct, bool)
    index = _bin_index(confidence, bins)
    out = []
    for b in range(bins):
        mask = index == b
        if mask.any():
            out.append({"lo": b / bins, "hi": (b + 1) / bins, "n": int(mask.sum()),
                        "confidence": float(confidence[mask].mean()),
                        "accuracy": float(correct[mask].mean())})
    return out


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray,
                               bins: int = ECE_BINS) -> float | None:
    """Top-label ECE (module docstring); ``None`` without images."""
    table = reliability(confidence, correct, bins)
    n = sum(b["n"] for b in table)
    if not n:
        return None
    return float(sum(b["n"] * abs(b["accuracy"] - b["confidence"]) for b in table) / n)


def coverage_curve(confidence: np.ndarray, correct: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every image answered in turn, most confident first: ``(coverage, accuracy,
    threshold)`` arrays, entry ``k`` for the ``k + 1`` most confident images (``threshold``:
    the lowest ``scene_prob`` answered)."""
    confidence = np.asarray(confidence, np.float64)
    correct = np.asarray(correct, bool)
    order = np.argsort(-confidence, kind="stable")
    k = np.arange(1, len(order) + 1)
    accuracy = np.cumsum(correct[order]) / np.maximum(k, 1)
    return k / max(len(order), 1), accuracy, confidence[order]


def coverage_points(confidence: np.ndarray, correct: np.ndarray,
                    points: tuple[float, ...] = COVERAGE_POINTS) -> list[dict[str, Any]]:
    """The curve at the given coverages: ``{"coverage", "n", "accuracy", "min_scene_prob"}``,
    the most confident ``ceil(coverage * N)`` images answered; empty without images."""
    cov, acc, thr = coverage_curve(confidence, correct)
    if not len(cov):
        return []
    out = []
    for c in points:
        n = max(int(np.ceil(c * len(cov) - 1e-9)), 1)
        out.append({"coverage": float(c), "n": n, "accuracy": float(acc[n - 1]),
                    "min_scene_prob": float(thr[n - 1])})
    return out


def calibration_summary(confidence: np.ndarray, correct: np.ndarray) -> dict[str, Any]:
    """The report's ``calibration`` block for a set of images: ECE, the reliability bins
    and the coverage / accuracy points."""
    return {"ece": expected_calibration_error(confidence, correct), "bins": ECE_BINS,
            "reliability": reliability(confidence, correct),
            "coverage_accuracy": coverage_points(confidence, correct)}
