"""The project's one pose convention, and the numpy conversions every reader, metric and
renderer shares (float64, batched over leading axes, no torch).

Convention (stated once, here, and in every manifest's schema metadata):

* position ``x``: the camera centre in world coordinates, metres, shape ``(..., 3)``;
* orientation ``q``: a unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of the
  **camera-to-world** rotation ``R_c2w``, so that ``X_world = R_c2w @ X_cam + x``;
* camera axes: x right, y down, z forward (the viewing direction), as OpenCV, COLMAP,
  7Scenes and Cambridge Landmarks use.

Readers convert whatever a dataset stores into this convention at the edge
(``msapr.pipeline.sources``); nothing downstream ever sees another one.

The quaternion <-> matrix conversions follow :mod:`kornia.geometry.conversions` operation for
operation (the torch twins in :mod:`msapr.geometry.pose_torch` call kornia):
``quat_to_matrix`` gives the same float64 bits, ``matrix_to_quat`` the same to 1 ulp (torch's
vectorised float64 square root on AVX-512 is not correctly rounded; numpy's is), as
``tests/test_geometry.py`` checks.
"""

from __future__ import annotations

import numpy as np

POSE_CONVENTION = (
    "position: camera centre in world coordinates (metres); "
    "orientation: unit quaternion (w, x, y, z), w >= 0, of the camera-to-world rotation; "
    "camera axes: x right, y down, z forward"
)

_NORM_EPS = 1e-12  # below this norm a quaternion is left unscaled (as kornia does)
_SQRT_EPS = 1e-8  # kornia's floor on the matrix -> quaternion square-root radicands


def _f64(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def quat_norm(q: np.ndarray) -> np.ndarray:
    """``||q||`` over the last axis ``(..., 4) -> (...)`` (summed in component order)."""
    q = _f64(q)
    return np.sqrt(((q[..., 0] * q[..., 0] + q[..., 1] * q[..., 1]) + q[..., 2] * q[..., 2])
                   + q[..., 3] * q[..., 3])


def normalize_quat(q: np.ndarray) -> np.ndarray:
    """``q / ||q||`` (``(..., 4)``); a norm below 1e-12 divides by 1e-12 instead."""
    q = _f64(q)
    return q / np.maximum(quat_norm(q), _NORM_EPS)[..., None]


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """Normalise ``q`` (..., 4, w-first) and flip its sign so that ``w >= 0``."""
    q = normalize_quat(q)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4, w-first; normalised here).

    Normalised twice, as the torch twin is (its own normalisation, then kornia's): the two
    give bit-identical matrices.
    """
    q = normalize_quat(normalize_quat(q))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    tx, ty, tz = 2.0 * x, 2.0 * y, 2.0 * z
    twx, twy, twz = tx * w, ty * w, tz * w
    txx, txy, txz = tx * x, ty * x, tz * x
    tyy, tyz, tzz = ty * y, tz * y, tz * z
    flat = np.stack((1.0 - (tyy + tzz), txy - twz, txz + twy,
                     txy + twz, 1.0 - (txx + tzz), tyz - twx,
                     txz - twy, tyz + twx, 1.0 - (txx + tyy)), axis=-1)
    return flat.reshape(*q.shape[:-1], 3, 3)


def _sqrt2(r: np.ndarray) -> np.ndarray:
    """``2 sqrt(r)``, with radicands at or below the floor giving ``2 sqrt(floor)``."""
    out = np.where(r > _SQRT_EPS, np.sqrt(np.where(r > _SQRT_EPS, r, 1.0)) * 2.0,
                   2.0 * _SQRT_EPS**0.5)
    return np.where(np.isnan(r), r, out)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Canonical quaternions (..., 4, w-first, ``w >= 0``) from rotation matrices (..., 3, 3)."""
    r = _f64(r)
    m = r.reshape(*r.shape[:-2], 9)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = (m[..., i] for i in range(9))
    tiny = np.finfo(np.float64).tiny

    def div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return a / np.maximum(b, tiny)

    trace = m00 + m11 + m22
    s0 = _sqrt2(trace + 1.0)
    q0 = (0.25 * s0, div(m21 - m12, s0), div(m02 - m20, s0), div(m10 - m01, s0))
    s1 = _sqrt2(1.0 + m00 - m11 - m22)
    q1 = (div(m21 - m12, s1), 0.25 * s1, div(m01 + m10, s1), div(m02 + m20, s1))
    s2 = _sqrt2(1.0 + m11 - m00 - m22)
    q2 = (div(m02 - m20, s2), div(m01 + m10, s2), 0.25 * s2, div(m12 + m21, s2))
    s3 = _sqrt2(1.0 + m22 - m00 - m11)
    q3 = (div(m10 - m01, s3), div(m02 + m20, s3), div(m12 + m21, s3), 0.25 * s3)
    c2, c1, c0 = m11 > m22, (m00 > m11) & (m00 > m22), trace > 0.0
    q = np.stack([np.where(c0, a, np.where(c1, b, np.where(c2, c, d)))
                  for a, b, c, d in zip(q0, q1, q2, q3, strict=True)], axis=-1)
    return canonical_quat(q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of w-first quaternions: the rotation ``R(a) @ R(b)``."""
    a, b = _f64(a), _f64(b)
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return np.stack((aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw), axis=-1)


def turn_to_ray(q: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """The orientation of the camera ``q`` (..., 4, camera-to-world) turned in place to look
    along ``ray`` (..., 3), a direction in its own frame (x right, y down, z forward; ``z >
    0``): a yaw about the camera's y axis, then a pitch about the turned x axis, no roll, so
    the turned camera's x axis stays perpendicular to the original y axis. Canonical
    (``w >= 0``). A zero-offset ray ``(0, 0, z)`` leaves ``q`` as it is."""
    ray = _f64(ray)
    rx, ry, rz = ray[..., 0], ray[..., 1], ray[..., 2]
    yaw = np.arctan2(rx, rz)
    pitch = np.arctan2(ry, np.hypot(rx, rz))  # positive: looking down (y is down)
    zero = np.zeros_like(yaw)
    q_yaw = np.stack((np.cos(yaw / 2), zero, np.sin(yaw / 2), zero), axis=-1)
    q_pitch = np.stack((np.cos(pitch / 2), -np.sin(pitch / 2), zero, zero), axis=-1)
    return canonical_quat(quat_multiply(_f64(q), quat_multiply(q_yaw, q_pitch)))


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """The inverse rotation of a unit w-first quaternion (the vector part negated)."""
    return _f64(q) * np.array([1.0, -1.0, -1.0, -1.0])


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD projection, det +1) to each (..., 3, 3) matrix."""
    u, _, vt = np.linalg.svd(_f64(r))
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def orientation_error_deg(q: np.ndarray, q_gt: np.ndarray) -> np.ndarray:
    """Angle in degrees between rotations: ``2 acos(|<q, q_gt>|)`` with the argument clamped.

    Both inputs are normalised first; ``q`` and ``-q`` give 0; nearly equal quaternions give
    a small finite angle, never NaN. ``(..., 4), (..., 4) -> (...)``.
    """
    d = np.abs((normalize_quat(q) * normalize_quat(q_gt)).sum(-1))
    return np.degrees(2.0 * np.arccos(np.minimum(d, 1.0)))


def position_error(x: np.ndarray, x_gt: np.ndarray) -> np.ndarray:
    """Euclidean distance between camera centres (metres): ``(..., 3), (..., 3) -> (...)``."""
    return np.linalg.norm(_f64(x) - _f64(x_gt), axis=-1)


def pose_from_c2w_matrix(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion) from 4x4 (or 3x4) camera-to-world matrices (..., 4, 4).

    The rotation block is orthonormalised first (7Scenes' stored rotations are not exactly
    orthonormal).
    """
    t = _f64(t)
    return t[..., :3, 3].copy(), matrix_to_quat(orthonormalize(t[..., :3, :3]))


def pose_from_w2c(q_w2c: np.ndarray, t_w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion) from a world-to-camera rotation quaternion and translation.

    ``X_cam = R_w2c @ X_world + t`` (COLMAP's ``qvec``/``tvec``), so the camera centre is
    ``C = -R_w2c^T t`` and the camera-to-world rotation is ``R_w2c^T``.
    """
    r_c2w = np.swapaxes(quat_to_matrix(q_w2c), -1, -2)
    centre = -(r_c2w @ _f64(t_w2c)[..., None])[..., 0]
    return centre, matrix_to_quat(r_c2w)


def quat_c2w_from_w2c(q_w2c: np.ndarray) -> np.ndarray:
    """Camera-to-world quaternion (canonical) from a world-to-camera one (w-first)."""
    return canonical_quat(quat_conjugate(q_w2c))


def c2w_matrix(position: np.ndarray, q: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world matrices (..., 4, 4) from project-convention poses."""
    position = _f64(position)
    out = np.zeros((*position.shape[:-1], 4, 4))
    out[..., :3, :3] = quat_to_matrix(q)
    out[..., :3, 3] = position
    out[..., 3, 3] = 1.0
    return out


def chordal_mean_quat(q: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations given as w-first quaternions ``(N, 4)`` -> ``(4,)``.

    ``argmin_R sum_i ||R - R_i||_F^2`` over SO(3) = SVD projection of ``sum_i R_i``; unlike
    averaging quaternions it needs no sign alignment (``q`` and ``-q`` give one matrix).
    """
    q = _f64(q)
    if q.ndim != 2 or q.shape[1] != 4 or not len(q):
        raise ValueError(f"need a non-empty (N, 4) quaternion array, got shape {q.shape}")
    return matrix_to_quat(orthonormalize(quat_to_matrix(q).sum(axis=0)))
