"""Temperature scaling of the scene classifier: ``p = softmax(logits / T)``.

The model returns log-probabilities, ``log_softmax(logits)``; as ``log_softmax`` ignores a
shift of its input, ``log_softmax(log_probs / T)`` equals ``log_softmax(logits / T)``, so a
temperature applies to what every consumer already has. ``T > 1`` softens an overconfident
classifier, ``T < 1`` sharpens a timid one; the argmax, and so the chosen scene and its
pose, never changes.

:func:`fit_temperature` picks the ``T`` that minimises the mean negative log-probability of
the true scenes (a golden-section search over ``log T`` in :data:`LOG_T_RANGE`: the loss is
convex in ``1 / T``, so unimodal there; the search is deterministic and cheap), no lower
than a given floor. The training run fits it on its held-out frames
(:mod:`msapr.train.temperature`), by default never below 1 (``train.temperature_min``),
and stores it in the checkpoint as ``scene_temperature``; ``msapr eval``, ``msapr predict``
and ``msapr export`` apply it.
"""

from __future__ import annotations

import math

import numpy as np
import torch

LOG_T_RANGE = (math.log(0.05), math.log(20.0))
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def log_softmax(a: np.ndarray) -> np.ndarray:
    """Row-wise ``log_softmax`` of ``(N, S)`` scores, in float64."""
    a = np.asarray(a, np.float64)
    top = np.max(a, axis=-1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    return a - top - np.log(np.sum(np.exp(a - top), axis=-1, keepdims=True))


def tempered_log_probs(log_probs: np.ndarray, temperature: float | None) -> np.ndarray:
    """``log_softmax(log_probs / T)`` (float64); ``None`` or ``1`` leaves them as given."""
    lp = np.asarray(log_probs, np.float64)
    return lp if temperature in (None, 1.0) else log_softmax(lp / float(temperature))


def tempered(log_probs: torch.Tensor, temperature: float | None) -> torch.Tensor:
    """:func:`tempered_log_probs` on a tensor (its dtype and device kept)."""
    if temperature in (None, 1.0):
        return log_probs
    return torch.log_softmax(log_probs / float(temperature), dim=-1)


def scene_nll(log_probs: np.ndarray, labels: np.ndarray, temperature: float | None = None
              ) -> float | None:
    """Mean ``-log p(true scene)`` over ``N`` images (``labels`` = the true scene indices);
    ``None`` without images."""
    labels = np.asarray(labels, np.int64)
    if not labels.size:
        return None
    lp = tempered_log_probs(log_probs, temperature)
    return float(-np.mean(lp[np.arange(labels.size), labels]))


def fit_temperature(log_probs: np.ndarray, labels: np.ndarray, iterations: int = 60, *,
                    lowest: float = 0.05) -> float | None:
    """The temperature in ``[lowest, exp(LOG_T_RANGE[1])]`` minimising :func:`scene_nll` of
    ``log_probs (N, S)`` against ``labels (N,)``; ``None`` without images to fit on.

    When every image's argmax is its true scene the negative log-probability falls all the
    way to ``T -> 0`` (each true scene's probability rises towards 1 as the scores sharpen):
    the images hold no evidence of how sure a wrong answer is, and the minimiser would make
    the model certain of everything. ``1`` (the model as trained) is returned then.
    ``lowest`` (at least ``exp(LOG_T_RANGE[0])``) is returned exactly where the optimum lies
    at or below it: the loss is unimodal in ``log T``, so it then rises from ``lowest`` on."""
    labels = np.asarray(labels, np.int64)
    if not labels.size:
        return None
    lp = np.asarray(log_probs, np.float64)
    if bool(np.all(np.argmax(lp, axis=-1) == labels)):
        return 1.0

    def loss(u: float) -> float:
        return scene_nll(lp, labels, math.exp(u))

    lo, hi = max(math.log(lowest), LOG_T_RANGE[0]), LOG_T_RANGE[1]
    if lo > LOG_T_RANGE[0] and loss(lo) <= loss(lo + 1e-6):
        return float(lowest)
    a, b = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    fa, fb = loss(a), loss(b)
    for _ in range(iterations):
        if fa <= fb:
            hi, b, fb = b, a, fa
            a = hi - _GOLDEN * (hi - lo)
            fa = loss(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + _GOLDEN * (hi - lo)
            fb = loss(b)
    return float(math.exp((lo + hi) / 2))


class Tempered(torch.nn.Module):
    """``model`` with its ``scene_log_probs`` at ``temperature`` (``None``: unchanged): what
    ``msapr export`` wraps, so the exported program carries the checkpoint's temperature.
    The other outputs, the chosen scene included, are the model's."""

    def __init__(self, model: torch.nn.Module, temperature: float | None) -> None:
        super().__init__()
        self.model = model
        self.scene_temperature = None if temperature is None else float(temperature)

    def forward(self, images: torch.Tensor, *args, **kwargs) -> dict[str, torch.Tensor]:
        out = dict(self.model(images, *args, **kwargs))
        out["scene_log_probs"] = tempered(out["scene_log_probs"], self.scene_temperature)
        return out
