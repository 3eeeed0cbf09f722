"""The project's one pose convention, and the conversions every reader, loss and metric shares.

Convention (stated once, here, and in every manifest's schema metadata):

* position ``x``: the camera centre in world coordinates, metres, shape ``(..., 3)``;
* orientation ``q``: a unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of the
  **camera-to-world** rotation ``R_c2w``, so that ``X_world = R_c2w @ X_cam + x``;
* camera axes: x right, y down, z forward (the viewing direction), as OpenCV, COLMAP,
  7Scenes and Cambridge Landmarks use.

Readers convert whatever a dataset stores into this convention at the edge (see
``msapr.pipeline.sources``); nothing downstream ever sees another one. The torch functions
wrap :mod:`kornia.geometry.conversions` (batched, differentiable, w-first); the numpy
functions are float64 wrappers around the same code, for readers and metrics.
"""

from __future__ import annotations

import numpy as np
import torch
from kornia.geometry import conversions as kc

# Re-exported: the text lives in a torch-free module so manifest code can import it cheaply.
from msapr.model.convention import POSE_CONVENTION as POSE_CONVENTION

# ----------------------------------------------------------------------------- torch


def canonical_quat(q: torch.Tensor) -> torch.Tensor:
    """Normalise ``q`` (..., 4, w-first) and flip its sign so that ``w >= 0``."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where(q[..., :1] < 0, -torch.ones_like(q[..., :1]), torch.ones_like(q[..., :1]))
    return q * sign


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4, w-first; normalised here)."""
    shape = q.shape[:-1]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return kc.quaternion_to_rotation_matrix(q.reshape(-1, 4)).reshape(*shape, 3, 3)


def matrix_to_quat(r: torch.Tensor) -> torch.Tensor:
    """Canonical quaternions (..., 4, w-first, ``w >= 0``) from rotation matrices (..., 3, 3)."""
    shape = r.shape[:-2]
    q = kc.rotation_matrix_to_quaternion(r.reshape(-1, 3, 3).contiguous())
    return canonical_quat(q).reshape(*shape, 4)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of w-first quaternions: the rotation ``R(a) @ R(b)``."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """The inverse rotation of a unit w-first quaternion."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def orientation_error_deg(q: torch.Tensor, q_gt: torch.Tensor) -> torch.Tensor:
    """Angle in degrees between rotations: ``2 acos(|<q, q_gt>|)`` with the argument clamped.

    Both inputs are normalised first; ``q`` and ``-q`` give 0; nearly equal quaternions
    give a small finite angle, never NaN.
    """
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    q_gt = q_gt / q_gt.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    d = (q * q_gt).sum(-1).abs().clamp(max=1.0)
    return torch.rad2deg(2.0 * torch.acos(d))


def position_error(x: torch.Tensor, x_gt: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between camera centres (metres)."""
    return (x - x_gt).norm(dim=-1)


# ----------------------------------------------------------------------------- numpy


def _np(fn, *arrays: np.ndarray) -> np.ndarray:
    tensors = [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in arrays]
    return fn(*tensors).numpy()


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD projection, det +1) to each (..., 3, 3) matrix."""
    u, _, vt = np.linalg.svd(np.asarray(r, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def np_canonical_quat(q: np.ndarray) -> np.ndarray:
    return _np(canonical_quat, q)


def np_quat_to_matrix(q: np.ndarray) -> np.ndarray:
    return _np(quat_to_matrix, q)


def np_matrix_to_quat(r: np.ndarray) -> np.ndarray:
    return _np(matrix_to_quat, r)


def np_orientation_error_deg(q: np.ndarray, q_gt: np.ndarray) -> np.ndarray:
    return _np(orientation_error_deg, q, q_gt)


def np_position_error(x: np.ndarray, x_gt: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(x, np.float64) - np.asarray(x_gt, np.float64), axis=-1)


def pose_from_c2w_matrix(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion) from 4x4 (or 3x4) camera-to-world matrices (..., 4, 4).

    The rotation block is orthonormalised first (7Scenes' stored rotations are not exactly
    orthonormal).
    """
    t = np.asarray(t, dtype=np.float64)
    r = orthonormalize(t[..., :3, :3])
    return t[..., :3, 3].copy(), np_matrix_to_quat(r)


def pose_from_w2c(q_w2c: np.ndarray, t_w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion) from a world-to-camera rotation quaternion and translation.

    ``X_cam = R_w2c @ X_world + t`` (COLMAP's ``qvec``/``tvec``), so the camera centre is
    ``C = -R_w2c^T t`` and the camera-to-world rotation is ``R_w2c^T``.
    """
    r_w2c = np_quat_to_matrix(q_w2c)
    r_c2w = np.swapaxes(r_w2c, -1, -2)
    centre = -(r_c2w @ np.asarray(t_w2c, np.float64)[..., None])[..., 0]
    return centre, np_matrix_to_quat(r_c2w)


def quat_c2w_from_w2c(q_w2c: np.ndarray) -> np.ndarray:
    """Camera-to-world quaternion (canonical) from a world-to-camera one (w-first)."""
    q = np.asarray(q_w2c, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])
    return np_canonical_quat(q)


def c2w_matrix(position: np.ndarray, q: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world matrices (..., 4, 4) from project-convention poses."""
    position = np.asarray(position, np.float64)
    out = np.zeros((*position.shape[:-1], 4, 4))
    out[..., :3, :3] = np_quat_to_matrix(q)
    out[..., :3, 3] = position
    out[..., 3, 3] = 1.0
    return out
