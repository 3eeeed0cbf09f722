import numpy as np
import pytest
import torch
from msapr.model import pose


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
    q = pose.np_matrix_to_quat(r)
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    rng = np.random.default_rng(0)
    qs = rng.normal(size=(100, 4))
    qs = pose.np_canonical_quat(qs)
    back = pose.np_matrix_to_quat(pose.np_quat_to_matrix(qs))
    np.testing.assert_allclose(back, qs, atol=1e-9)
    assert (back[:, 0] >= 0).all()


def test_c2w_matrix_orthonormalised():
    t = np.eye(4)
    t[:3, :3] = _rot("y", 30) * 1.01  # not orthonormal, as 7Scenes' files
    t[:3, 3] = [1, 2, 3]
    x, q = pose.pose_from_c2w_matrix(t)
    np.testing.assert_allclose(x, [1, 2, 3])
    np.testing.assert_allclose(pose.np_quat_to_matrix(q), _rot("y", 30), atol=1e-12)


def test_w2c_to_project_convention():
    r_c2w = _rot("x", 20) @ _rot("z", 40)
    centre = np.array([0.5, -1.0, 2.0])
    r_w2c = r_c2w.T
    t = -r_w2c @ centre
    x, q = pose.pose_from_w2c(pose.np_matrix_to_quat(r_w2c), t)
    np.testing.assert_allclose(x, centre, atol=1e-12)
    np.testing.assert_allclose(pose.np_quat_to_matrix(q), r_c2w, atol=1e-12)
    q2 = pose.quat_c2w_from_w2c(pose.np_matrix_to_quat(r_w2c))
    np.testing.assert_allclose(q2, q, atol=1e-12)


def test_orientation_error():
    q = np.array([[1.0, 0, 0, 0]])
    assert pose.np_orientation_error_deg(q, -q)[0] == pytest.approx(0.0, abs=1e-6)
    q90 = pose.np_matrix_to_quat(_rot("x", 90))
    assert pose.np_orientation_error_deg(q[0], q90) == pytest.approx(90.0)
    near = torch.tensor([1.0, 1e-9, 0, 0], dtype=torch.float32)
    err = pose.orientation_error_deg(near, torch.tensor([1.0, 0, 0, 0]))
    assert torch.isfinite(err) and err < 1e-3


def test_quat_multiply_is_matrix_product():
    rng = np.random.default_rng(1)
    a, b = pose.np_canonical_quat(rng.normal(size=(2, 4)))
    ab = pose.quat_multiply(torch.tensor(a), torch.tensor(b)).numpy()
    np.testing.assert_allclose(
        pose.np_quat_to_matrix(ab), pose.np_quat_to_matrix(a) @ pose.np_quat_to_matrix(b),
        atol=1e-12,
    )
