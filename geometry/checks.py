"""Batched sanity checks on the numbers a dataset's pose files hold.

Each check takes a whole file's (or sequence's) values at once and returns, per row, ``None``
for a usable pose or the reason it is not; readers turn the reasons into faults and convert
the usable rows in one batched call to :mod:`msapr.geometry.pose`.
"""

from __future__ import annotations

import math

import numpy as np

# Label files' quaternions are normalised whatever their norm (as PoseNet-style code does:
# Cambridge's own lists hold norms from 0.98 to 2.0); a norm further than this from 1 is
# more than print rounding, and such rows are counted so that a user sees them.
RENORM_TOL = 1e-3
# Singular values of a stored rotation block: 7Scenes' matrices drift from orthonormal by
# far less than this; a block further off is not a rotation (a scale, a shear, garbage).
ROTATION_TOL = 1e-2


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def check_quaternions(q: np.ndarray) -> tuple[np.ndarray, list[str | None], np.ndarray]:
    """Normalise quaternions (N, 4) of any finite, non-zero norm.

    Returns the normalised array (bad rows left as they were), one reason or ``None`` per
    row (a zero or non-finite quaternion is no rotation), and the mask of the usable rows
    whose norm was more than :data:`RENORM_TOL` from 1. The component order does not matter.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    reasons: list[str | None] = [None] * len(q)
    finite = np.isfinite(q).all(axis=1)
    norm = np.linalg.norm(np.where(finite[:, None], q, 0.0), axis=1)
    zero = finite & (norm < 1e-12)
    for i in np.flatnonzero(~finite):
        reasons[i] = f"quaternion is not finite ({_fmt(q[i])})"
    for i in np.flatnonzero(zero):
        reasons[i] = f"quaternion ({_fmt(q[i])}) is zero: not a rotation"
    ok = finite & ~zero
    out = q.copy()
    out[ok] = q[ok] / norm[ok, None]
    return out, reasons, ok & (np.abs(norm - 1.0) > RENORM_TOL)


def check_finite(values: np.ndarray, what: str) -> list[str | None]:
    """Reject rows (N, ...) holding NaN or inf."""
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    reasons: list[str | None] = [None] * len(values)
    for i in np.flatnonzero(~np.isfinite(values).all(axis=1)):
        reasons[i] = f"{what} is not finite ({_fmt(values[i])})"
    return reasons


def check_c2w_matrices(m: np.ndarray) -> list[str | None]:
    """Reject 4x4 matrices (N, 4, 4) that are not finite rigid transforms.

    The rotation block may be slightly off orthonormal (it is projected later); its
    singular values must be within ``ROTATION_TOL`` of 1 and its determinant positive, and
    the last row must be ``0 0 0 1``.
    """
    m = np.asarray(m, dtype=np.float64).reshape(-1, 4, 4)
    reasons: list[str | None] = [None] * len(m)
    finite = np.isfinite(m).reshape(len(m), -1).all(axis=1)
    for i in np.flatnonzero(~finite):
        reasons[i] = "matrix holds NaN or inf"
    good = np.flatnonzero(finite)
    if len(good) == 0:
        return reasons
    r = m[good, :3, :3]
    sv = np.linalg.svd(r, compute_uv=False)
    det = np.linalg.det(r)
    last = np.abs(m[good, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad_last = last > 1e-6
    bad_rot = (np.abs(sv - 1.0).max(axis=1) > ROTATION_TOL) | (det <= 0)
    for j in np.flatnonzero(bad_last | bad_rot):
        i = good[j]
        if bad_last[j]:
            reasons[i] = f"last row is {_fmt(m[i, 3])}, not 0 0 0 1: not a rigid transform"
        else:
            reasons[i] = (
                f"rotation block is not a rotation (singular values {_fmt(sv[j])}, "
                f"determinant {det[j]:.6g}; tolerance {ROTATION_TOL:g})"
            )
    return reasons


# A stored pose (a record after its reader, a shard's label, a manifest row) is in the
# canonical form msapr writes: unit quaternion to float rounding, w >= 0. Readers normalise
# what they read, so a norm this far from 1 is a reader bug or a hand-made label.
STORED_NORM_TOL = 1e-3
# The largest camera coordinate msapr stores (metres, each axis): beyond any Earth-bound
# frame (UTM northings stay below 1e7 m). Positions train in float32, whose spacing at 1e7
# is already a metre; a 1e300 from a broken file would overflow to inf in the loss. Re-centre
# or rescale such coordinates before packing.
MAX_COORDINATE_M = 1e7


def stored_pose_fault(position, orientation) -> str | None:
    """Why ``(position (3,), orientation (4,) w-first c2w)`` is not a stored pose, or None.

    Plain Python floats in, no array needed (one pose per call: labels and records)."""
    p, q = list(position), list(orientation)
    if len(p) != 3 or len(q) != 4:
        return f"pose has {len(p)} position and {len(q)} orientation values (expected 3 and 4)"
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (*p, *q)):
        return f"pose values are not all numbers ({p} {q})"
    if not all(math.isfinite(v) for v in (*p, *q)):
        return f"non-finite pose {p} {q}"
    if any(abs(v) > MAX_COORDINATE_M for v in p):
        return (f"position {p} lies beyond {MAX_COORDINATE_M:g} m of the origin on an axis, "
                "msapr's bound for camera coordinates (metres); re-centre or rescale them "
                "(a value this large is usually a unit or parsing error)")
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > STORED_NORM_TOL or q[0] < 0:
        return f"orientation {q} is not a unit quaternion with w >= 0 (norm {norm:.6f})"
    return None
