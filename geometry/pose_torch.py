"""The pose convention of :mod:`msapr.geometry.pose` on torch tensors: batched and
differentiable, for augmentation, the loss and training statistics.

Quaternions are ``(w, x, y, z)``; conversions wrap :mod:`kornia.geometry.conversions`
(w-first, batched), with the project's canonical sign (``w >= 0``) applied on top.
"""

from __future__ import annotations

import torch
from kornia.geometry import conversions as kc

_NORM_EPS = 1e-12


def canonical_quat(q: torch.Tensor) -> torch.Tensor:
    """Normalise ``q`` (..., 4, w-first) and flip its sign so that ``w >= 0``."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_NORM_EPS)
    sign = torch.where(q[..., :1] < 0, -torch.ones_like(q[..., :1]), torch.ones_like(q[..., :1]))
    return q * sign


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4, w-first; normalised here)."""
    shape = q.shape[:-1]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_NORM_EPS)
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
    return torch.stack((aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw), dim=-1)


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """The inverse rotation of a unit w-first quaternion (the vector part negated)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def orientation_error_deg(q: torch.Tensor, q_gt: torch.Tensor) -> torch.Tensor:
    """Angle in degrees between rotations: ``2 acos(|<q, q_gt>|)`` with the argument clamped
    (normalised first; ``q`` and ``-q`` give 0; never NaN)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_NORM_EPS)
    q_gt = q_gt / q_gt.norm(dim=-1, keepdim=True).clamp_min(_NORM_EPS)
    d = (q * q_gt).sum(-1).abs().clamp(max=1.0)
    return torch.rad2deg(2.0 * torch.acos(d))


def position_error(x: torch.Tensor, x_gt: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between camera centres (metres)."""
    return (x - x_gt).norm(dim=-1)
