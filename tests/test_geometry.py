"""Pose math: hand values, round trips, the frame conversions, and the numpy module against
its torch twin (kornia): the same conventions, the same numbers."""

import numpy as np
import pytest
import torch
from msapr.geometry import pose, pose_torch


def _rot(axis, deg):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def test_matrix_quaternion_round_trip_and_hand_values():
    r = _rot("z", 90)
    q = pose.matrix_to_quat(r)
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    rng = np.random.default_rng(0)
    qs = pose.canonical_quat(rng.normal(size=(100, 4)))
    back = pose.matrix_to_quat(pose.quat_to_matrix(qs))
    np.testing.assert_allclose(back, qs, atol=1e-9)
    assert (back[:, 0] >= 0).all()
    for diag in ([1.0, -1, -1], [-1.0, 1, -1], [-1.0, -1, 1]):  # half turns: trace -1
        q = pose.matrix_to_quat(np.diag(diag))
        np.testing.assert_allclose(pose.quat_to_matrix(q), np.diag(diag), atol=1e-12)


def test_c2w_matrix_orthonormalised():
    t = np.eye(4)
    t[:3, :3] = _rot("y", 30) * 1.01  # not orthonormal, as 7Scenes' files
    t[:3, 3] = [1, 2, 3]
    x, q = pose.pose_from_c2w_matrix(t)
    np.testing.assert_allclose(x, [1, 2, 3])
    np.testing.assert_allclose(pose.quat_to_matrix(q), _rot("y", 30), atol=1e-12)
    np.testing.assert_allclose(pose.c2w_matrix(x, q)[:3, :3], _rot("y", 30), atol=1e-12)


def test_w2c_to_project_convention():
    r_c2w = _rot("x", 20) @ _rot("z", 40)
    centre = np.array([0.5, -1.0, 2.0])
    r_w2c = r_c2w.T
    t = -r_w2c @ centre
    x, q = pose.pose_from_w2c(pose.matrix_to_quat(r_w2c), t)
    np.testing.assert_allclose(x, centre, atol=1e-12)
    np.testing.assert_allclose(pose.quat_to_matrix(q), r_c2w, atol=1e-12)
    q2 = pose.quat_c2w_from_w2c(pose.matrix_to_quat(r_w2c))
    np.testing.assert_allclose(q2, q, atol=1e-12)


def test_orientation_error():
    q = np.array([[1.0, 0, 0, 0]])
    assert pose.orientation_error_deg(q, -q)[0] == pytest.approx(0.0, abs=1e-6)
    q90 = pose.matrix_to_quat(_rot("x", 90))
    assert pose.orientation_error_deg(q[0], q90) == pytest.approx(90.0)
    near = torch.tensor([1.0, 1e-9, 0, 0], dtype=torch.float32)
    err = pose_torch.orientation_error_deg(near, torch.tensor([1.0, 0, 0, 0]))
    assert torch.isfinite(err) and err < 1e-3


def test_quat_multiply_is_matrix_product_and_conjugate_inverts():
    rng = np.random.default_rng(1)
    a, b = pose.canonical_quat(rng.normal(size=(2, 4)))
    for ab in (pose.quat_multiply(a, b),
               pose_torch.quat_multiply(torch.tensor(a), torch.tensor(b)).numpy()):
        np.testing.assert_allclose(pose.quat_to_matrix(ab),
                                   pose.quat_to_matrix(a) @ pose.quat_to_matrix(b), atol=1e-12)
    np.testing.assert_allclose(pose.quat_multiply(a, pose.quat_conjugate(a)), [1, 0, 0, 0],
                               atol=1e-12)


def test_turn_to_ray_points_the_optical_axis_along_the_ray_without_roll():
    rng = np.random.default_rng(4)
    q = pose.canonical_quat(rng.normal(size=(40, 4)))
    ray = np.c_[rng.uniform(-50, 50, 40), rng.uniform(-40, 40, 40), rng.uniform(60, 200, 40)]
    turned = pose.turn_to_ray(q, ray)
    r, t = pose.quat_to_matrix(q), pose.quat_to_matrix(turned)
    unit = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    np.testing.assert_allclose(t[:, :, 2], np.einsum("nij,nj->ni", r, unit), atol=1e-12)
    # No roll: the turned x axis stays perpendicular to the original y (down) axis.
    np.testing.assert_allclose(np.einsum("ni,ni->n", t[:, :, 0], r[:, :, 1]), 0, atol=1e-12)
    assert (turned[:, 0] >= 0).all()
    np.testing.assert_allclose(pose.turn_to_ray(q, np.array([0.0, 0.0, 3.0])), q, atol=1e-15)
    # Hand value: a ray to the right (+x) is a yaw about the camera's y axis.
    np.testing.assert_allclose(pose.quat_to_matrix(pose.turn_to_ray(
        np.array([1.0, 0, 0, 0]), np.array([1.0, 0, 1]))), _rot("y", 45), atol=1e-12)


def test_chordal_mean_of_a_rotation_and_its_negative_is_that_rotation():
    q = pose.matrix_to_quat(_rot("z", 30))
    np.testing.assert_allclose(pose.chordal_mean_quat(np.stack([q, -q, q])), q, atol=1e-12)
    with pytest.raises(ValueError, match="non-empty"):
        pose.chordal_mean_quat(np.zeros((0, 4)))


@pytest.mark.parametrize("shape", [(4,), (9, 4), (3, 5, 4), (4000, 4)])
def test_numpy_module_equals_its_torch_twin(shape):
    """Same conventions, same numbers: ``canonical_quat`` and ``quat_to_matrix`` bit for bit;
    the rest to an ulp or two (torch's vectorised float64 sqrt is not correctly rounded, and
    norms sum in another order)."""
    rng = np.random.default_rng(len(shape))
    q = rng.normal(size=shape)
    t = torch.as_tensor(q)
    np.testing.assert_array_equal(pose.canonical_quat(q), pose_torch.canonical_quat(t).numpy())
    r = pose.quat_to_matrix(q)
    np.testing.assert_array_equal(r, pose_torch.quat_to_matrix(t).numpy())
    noisy = r + rng.normal(scale=1e-3, size=r.shape)  # off-rotation inputs, every branch
    for m in (r, noisy):
        np.testing.assert_allclose(pose.matrix_to_quat(m),
                                   pose_torch.matrix_to_quat(torch.as_tensor(m)).numpy(),
                                   rtol=0, atol=4e-16)
    q2 = rng.normal(size=shape)
    np.testing.assert_allclose(
        pose.orientation_error_deg(q, q2),
        pose_torch.orientation_error_deg(t, torch.as_tensor(q2)).numpy(), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(pose.position_error(q[..., :3], q2[..., :3]),
                               pose_torch.position_error(t[..., :3],
                                                         torch.as_tensor(q2[..., :3])).numpy(),
                               rtol=1e-15)


def test_geometry_pose_does_not_need_torch():
    import subprocess
    import sys

    code = ("import sys; import msapr.geometry.pose, msapr.geometry.checks; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
