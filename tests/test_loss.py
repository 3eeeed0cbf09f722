"""PoseLoss against hand computations on fixed tensors."""

from __future__ import annotations

import math

import pytest
import torch
from msapr.config.run import LossConfig
from msapr.config.structured import ConfigError
from msapr.model import PoseLoss

# Two samples. Position errors: |(0, 0, 1)| = 1 and |(3, 4, 0)| = 5, so L_x = 3.
# Predicted quaternions (2, 0, 0, 0) and (0, 0, 0, 3) normalise to (1, 0, 0, 0) and
# (0, 0, 0, 1); against (1, 0, 0, 0) and (0, 1, 0, 0) the distances are 0 and sqrt(2), so
# L_q = sqrt(2) / 2.
OUTPUTS = {
    "position": torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]),
    "orientation": torch.tensor([[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 3.0]]),
    "scene_log_probs": torch.log(torch.tensor([[0.5, 0.5], [0.25, 0.75]])),
}
POSITION = torch.tensor([[1.0, 2.0, 4.0], [3.0, 4.0, 0.0]])
ORIENTATION = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
SCENE = torch.tensor([0, 1])
L_X, L_Q = 3.0, math.sqrt(2) / 2
NLL = -(math.log(0.5) + math.log(0.75)) / 2


def test_learned_weighting_equals_hand_computation():
    loss = PoseLoss(LossConfig(learn_weights=True, s_x=0.5, s_q=-1.0))
    t = loss(OUTPUTS, POSITION, ORIENTATION, SCENE)
    pose = L_X * math.exp(-0.5) + 0.5 + L_Q * math.exp(1.0) - 1.0
    assert t["position"].item() == pytest.approx(L_X)
    assert t["orientation"].item() == pytest.approx(L_Q)
    assert t["scene_nll"].item() == pytest.approx(NLL)
    assert t["pose"].item() == pytest.approx(pose)
    assert t["loss"].item() == pytest.approx(pose + NLL)
    assert (t["s_x"].item(), t["s_q"].item()) == (0.5, -1.0)
    assert all(v.dim() == 0 for v in t.values())


def test_learned_weights_get_the_analytic_gradient():
    loss = PoseLoss(LossConfig(learn_weights=True, s_x=0.5, s_q=-1.0))
    loss(OUTPUTS, POSITION, ORIENTATION, SCENE)["loss"].backward()
    assert loss.s_x.grad.item() == pytest.approx(1 - L_X * math.exp(-0.5))
    assert loss.s_q.grad.item() == pytest.approx(1 - L_Q * math.exp(1.0))


def test_fixed_betas_and_scene_weight():
    loss = PoseLoss(LossConfig(learn_weights=False, beta_x=2.0, beta_q=0.5, scene_weight=0.1))
    t = loss(OUTPUTS, POSITION, ORIENTATION, SCENE)
    assert t["pose"].item() == pytest.approx(2.0 * L_X + 0.5 * L_Q)
    assert t["loss"].item() == pytest.approx(2.0 * L_X + 0.5 * L_Q + 0.1 * NLL)
    assert not loss.s_x.requires_grad and not loss.s_q.requires_grad


def test_scene_smoothing_is_the_cross_entropy_against_smoothed_targets():
    e = 0.2
    t = PoseLoss(LossConfig(learn_weights=False, beta_x=0.0, beta_q=0.0, scene_smoothing=e))(
        OUTPUTS, POSITION, ORIENTATION, SCENE)
    # Targets (0.9, 0.1) and (0.1, 0.9): the true scene 1 - e plus its e / N share.
    ce = -((0.9 * math.log(0.5) + 0.1 * math.log(0.5))
           + (0.1 * math.log(0.25) + 0.9 * math.log(0.75))) / 2
    assert t["loss"].item() == pytest.approx(ce)
    assert t["scene_nll"].item() == pytest.approx(NLL)  # the measure stays the plain NLL


def test_scene_smoothing_must_be_below_one():
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ConfigError, match=r"loss\.scene_smoothing"):
            LossConfig(scene_smoothing=bad).validate()


def test_loss_weights_are_parameters_in_the_state_dict():
    loss = PoseLoss(LossConfig(s_x=-3.0, s_q=-6.5))
    assert {n for n, _ in loss.named_parameters()} == {"s_x", "s_q"}
    state = loss.state_dict()
    assert (state["s_x"].item(), state["s_q"].item()) == (-3.0, -6.5)
    fixed = PoseLoss(LossConfig(learn_weights=False))
    fixed.load_state_dict(state)  # the same keys whichever the mode
    assert fixed.s_q.item() == -6.5


def test_position_gradient_points_from_prediction_to_target():
    out = {k: v.clone().requires_grad_(k == "position") for k, v in OUTPUTS.items()}
    PoseLoss(LossConfig(learn_weights=False, beta_q=0.0))(
        out, POSITION, ORIENTATION, SCENE)["loss"].backward()
    # d/dx mean ||x0 - x|| = -(x0 - x) / (2 ||x0 - x||) for each of the two samples.
    want = -(POSITION - OUTPUTS["position"]) / (2 * torch.tensor([[1.0], [5.0]]))
    torch.testing.assert_close(out["position"].grad, want)
