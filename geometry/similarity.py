"""Similarity transforms (scale, rotation, translation) between two sets of 3D points.

A similarity ``(s, R, t)`` maps a point ``p`` to ``s R p + t``; applied to a camera in the
project's convention (:mod:`msapr.geometry.pose`: centre ``x``, camera-to-world rotation
``R_c2w``) it gives the centre ``s R x + t`` and the rotation ``R R_c2w``. Structure from
motion knows its world up to such a transform; these functions fix it from known positions,
a known distance, or the cameras' own down axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from msapr.geometry.pose import matrix_to_quat, quat_to_matrix


class NoConsensusError(ValueError):
    """No three point pairs agree on one similarity (the pairs contradict each other)."""


@dataclass(frozen=True)
class Similarity:
    """``p -> scale * rotation @ p + translation`` (``rotation`` (3, 3), ``translation`` (3,))."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def identity(cls) -> Similarity:
        return cls(1.0, np.eye(3), np.zeros(3))

    def points(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) points mapped."""
        return self.scale * np.asarray(p, np.float64) @ self.rotation.T + self.translation

    def poses(self, position: np.ndarray, orientation: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Project-convention poses (centres (N, 3), w-first c2w quaternions (N, 4)) mapped."""
        r = self.rotation @ quat_to_matrix(orientation)
        return self.points(position), matrix_to_quat(r)

    def then(self, other: Similarity) -> Similarity:
        """This transform followed by ``other``."""
        return Similarity(other.scale * self.scale, other.rotation @ self.rotation,
                          other.scale * other.rotation @ self.translation + other.translation)

    def matrix(self) -> np.ndarray:
        """The (3, 4) matrix ``[s R | t]``."""
        return np.hstack([self.scale * self.rotation, self.translation[:, None]])


def fit_similarity(src: np.ndarray, dst: np.ndarray) -> Similarity:
    """The least-squares similarity taking ``src`` (N, 3) onto ``dst`` (N, 3), N >= 3
    (Umeyama 1991: minimises ``sum |dst_i - (s R src_i + t)|^2`` with ``det R = +1``).

    Raises ``ValueError`` for fewer than 3 points or points on one line (no unique fit).
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"need two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var_s = (a**2).sum() / len(src)
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    if var_s <= 0 or d[1] <= 1e-12 * max(d[0], 1e-300):
        raise ValueError("the points lie on one line (or one point): no unique similarity")
    sign = np.ones(3)
    sign[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    rot = u @ np.diag(sign) @ vt
    scale = float((d * sign).sum() / var_s)
    return Similarity(scale, rot, mu_d - scale * rot @ mu_s)


def fit_similarity_robust(src: np.ndarray, dst: np.ndarray, max_error: float, *,
                          trials: int = 500, seed: int = 0) -> tuple[Similarity, np.ndarray]:
    """A similarity fitted to the largest consistent subset of the point pairs (RANSAC over
    minimal sets of 3, then least squares on the inliers), and the inlier mask (N,).

    A pair is an inlier when ``|dst - T(src)| <= max_error`` (``dst``'s units). With exactly
    3 pairs the fit is exact and every pair is an inlier. Raises ``ValueError`` as
    :func:`fit_similarity` does, or when no three pairs fit.
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    n = len(src)
    if n <= 3:
        return fit_similarity(src, dst), np.ones(n, bool)
    rng = np.random.default_rng(seed)
    best = np.zeros(n, bool)
    for _ in range(trials):
        pick = rng.choice(n, 3, replace=False)
        try:
            t = fit_similarity(src[pick], dst[pick])
        except ValueError:
            continue
        inliers = np.linalg.norm(t.points(src) - dst, axis=1) <= max_error
        if inliers.sum() > best.sum():
            best = inliers
            if best.all():
                break
    if best.sum() < 3:
        raise NoConsensusError("no three point pairs agree on one similarity")
    fit = fit_similarity(src[best], dst[best])
    # One refinement: the least-squares fit on the inliers can take in a few more.
    again = np.linalg.norm(fit.points(src) - dst, axis=1) <= max_error
    if again.sum() > best.sum():
        best, fit = again, fit_similarity(src[again], dst[again])
    return fit, best


def rotation_to_z_up(up: np.ndarray, forward: np.ndarray | None = None) -> np.ndarray:
    """The rotation (3, 3) that turns direction ``up`` into +z and, when given, the
    horizontal part of ``forward`` into +x (else any x perpendicular to z)."""
    z = np.asarray(up, np.float64)
    z = z / np.linalg.norm(z)
    f = None if forward is None else np.asarray(forward, np.float64)
    if f is not None:
        f = f - (f @ z) * z
    if f is None or np.linalg.norm(f) < 1e-9:
        f = np.eye(3)[int(np.argmin(np.abs(z)))]
        f = f - (f @ z) * z
    x = f / np.linalg.norm(f)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: the new axes in old coordinates
