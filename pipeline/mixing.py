"""How often each scene is drawn: the mixing policies and the seeded scene draws.

Each sample a stream emits is drawn from scene ``s`` with probability ``p_s`` exactly,
independently of the other draws (the draws are seeded, so the sequence is the same on every
run). Within a scene, samples come in the scene's own shuffled order (see
:mod:`msapr.pipeline.schedule`). Policies (``DataConfig.mixing``), for scenes of ``n_s``
selected samples:

* ``natural``: ``p_s ~ n_s`` (as if all scenes were one data set);
* ``uniform``: ``p_s = 1/S`` over the scenes that have samples (the reference's scene
  balancing, which oversamples small scenes up to the largest one);
* ``temperature``: ``p_s ~ n_s ** (1/T)`` (``T = 1`` is natural, large ``T`` uniform);
* ``weights``: explicit ``DataConfig.weights``; a ``"dataset/scene"`` entry is that scene's
  weight, a ``"dataset"`` entry is shared by the dataset's scenes that have no entry of their
  own, in proportion to their size. Weights are normalised; a selected scene that gets no
  weight, or an entry that names no selected scene, is an error.

An **epoch** is, under every policy, the smallest number of draws in which every scene is
drawn at least as many times as it has samples, in expectation: ``E = max_s n_s / p_s``.
Under ``natural`` that is the number of samples; under ``uniform`` it is the number of
scenes times the largest scene's size (the reference's balanced epoch). ``data.epoch_samples``
overrides it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from msapr.config.errors import MsaprError
from msapr.config.run import DataConfig

_CHUNK = 1 << 20  # draws generated at once when fast-forwarding


def scene_probabilities(cfg: DataConfig, scenes: Sequence[tuple[str, str]],
                        sizes: Sequence[int]) -> list[float]:
    """``p_s`` for each scene (model index order) under ``cfg.mixing``; scenes of size 0 get 0."""
    n = np.asarray(sizes, dtype=np.float64)
    has = n > 0
    if not has.any():
        raise MsaprError("no scene has samples to mix")
    if cfg.mixing == "natural":
        w = n
    elif cfg.mixing == "uniform":
        w = has.astype(np.float64)
    elif cfg.mixing == "temperature":
        w = np.where(has, n ** (1.0 / cfg.temperature), 0.0)
    elif cfg.mixing == "weights":
        w = _explicit_weights(cfg.weights, scenes, n)
    else:
        raise MsaprError(f"data.mixing={cfg.mixing!r} is not a known policy")
    w = np.where(has, w, 0.0)
    if not w.sum() > 0:
        raise MsaprError("data.weights gives every scene with samples a weight of 0")
    return (w / w.sum()).tolist()


def _explicit_weights(weights: dict[str, float], scenes: Sequence[tuple[str, str]],
                      n: np.ndarray) -> np.ndarray:
    if not weights:
        raise MsaprError('data.mixing="weights" needs data.weights, e.g. '
                         '{"7scenes": 1, "cambridge/KingsCollege": 2}')
    names = {f"{d}/{s}" for d, s in scenes} | {d for d, _ in scenes}
    for key, value in weights.items():
        if key not in names:
            raise MsaprError(f"data.weights: {key!r} names no selected dataset or scene; "
                             f"selected: {', '.join(sorted(names))}")
        if not (value >= 0 and math.isfinite(value)):
            raise MsaprError(f"data.weights: {key!r} = {value} must be a finite number >= 0")
    w = np.zeros(len(scenes))
    shared: dict[str, list[int]] = {}
    for i, (d, s) in enumerate(scenes):
        if f"{d}/{s}" in weights:
            w[i] = weights[f"{d}/{s}"]
        elif d in weights:
            shared.setdefault(d, []).append(i)
        elif n[i] > 0:
            raise MsaprError(f"data.weights gives scene {d}/{s} no weight: add {d!r} or "
                             f"'{d}/{s}' (0 to never draw it)")
    for d, members in shared.items():
        total = n[members].sum()
        for i in members:
            w[i] = weights[d] * (n[i] / total if total > 0 else 0.0)
    return w


def epoch_samples(probs: Sequence[float], sizes: Sequence[int], override: int = 0) -> int:
    """Draws per epoch: ``override`` when > 0, else ``ceil(max_s n_s / p_s)`` (module doc)."""
    if override > 0:
        return int(override)
    return max(math.ceil(n / p - 1e-9) for n, p in zip(sizes, probs, strict=True) if p > 0)


class SceneDraws:
    """The seeded sequence of scene draws of one consumer (a rank's loader worker).

    Draw ``m`` is ``searchsorted(cdf, u_m)`` for the ``m``-th double ``u_m`` of a PCG64
    stream seeded with ``(seed, consumer)``; doubles are generated one 64-bit output each,
    so drawing in chunks of any size gives the same sequence, which is what makes
    :meth:`skip` (used on resume) exact.
    """

    def __init__(self, probs: Sequence[float], seed: int, consumer: int):
        p = np.asarray(probs, dtype=np.float64)
        cdf = np.cumsum(p) / p.sum()
        cdf[int(np.flatnonzero(p > 0)[-1]):] = 1.0  # rounding never selects a p = 0 scene
        self._cdf = cdf
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(
            [int(seed) & 0xFFFFFFFFFFFFFFFF, 0x6D1C, int(consumer)])))

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` scene indices (int64)."""
        return np.searchsorted(self._cdf, self._rng.random(n), side="right")

    def skip(self, n: int) -> np.ndarray:
        """Advance past ``n`` draws; returns how many of them fell on each scene."""
        counts = np.zeros(len(self._cdf), dtype=np.int64)
        while n > 0:
            k = min(n, _CHUNK)
            counts += np.bincount(self.take(k), minlength=len(self._cdf))
            n -= k
        return counts
