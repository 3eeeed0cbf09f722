"""model.scene_shortlist: K = N is the paper's computation; K < N decodes K scenes, keeps a
distribution over all N, forces the true scene in during training, grows with add_scenes,
saves and exports."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from msapr.config.errors import MsaprError
from msapr.config.run import ModelConfig, preset
from msapr.model import PoseLoss, build_model
from msapr.model.shortlist import combine, select


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def cfg(k: int = 0) -> ModelConfig:
    base = dataclasses.replace(preset("tiny").model, backbone_weights="none")
    return dataclasses.replace(base, scene_shortlist=k)


def images(b: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, 3, 96, 96, generator=torch.Generator().manual_seed(seed))


def pair(n: int, k: int, generations: int = 0):
    """An exact model and a shortlist model with the same weights (the shortlist's own
    classifier drawn after)."""
    torch.manual_seed(0)
    exact = build_model(cfg(0), n, load_backbone_weights=False)
    short = build_model(cfg(k), n, load_backbone_weights=False)
    for _ in range(generations):
        exact.add_scenes(2)
        short.add_scenes(2)
    missing, unexpected = short.load_state_dict(exact.state_dict(), strict=False)
    assert not unexpected and all(m.startswith("scene_shortlist.") for m in missing)
    return exact.eval(), short.eval()


@pytest.mark.parametrize("generations", [0, 1])
def test_k_equal_n_is_the_exact_computation(generations):
    exact, short = pair(5, 5 + 2 * generations, generations)
    x = images(3)
    with torch.no_grad():
        for scene in (None, torch.tensor([0, 4, 2])):
            a, b = exact(x, scene), short(x, scene)
            for key in ("scene_log_probs", "position", "orientation"):
                torch.testing.assert_close(b[key], a[key], rtol=1e-5, atol=1e-5)
            assert torch.equal(a["scene"], b["scene"])
    assert torch.equal(b["shortlist"], torch.arange(exact.num_scenes).expand(3, -1))


def test_k_larger_than_n_decodes_every_scene():
    exact, short = pair(4, 50)
    with torch.no_grad():
        a, b = exact(images(2)), short(images(2))
    torch.testing.assert_close(b["scene_log_probs"], a["scene_log_probs"], rtol=1e-5,
                               atol=1e-5)


def test_shortlist_distribution_is_over_all_scenes_and_answers_a_decoded_scene():
    torch.manual_seed(1)
    model = build_model(cfg(3), 12, load_backbone_weights=False).eval()
    with torch.no_grad():
        out = model(images(6), return_attention=True)
    lp = out["scene_log_probs"]
    assert lp.shape == (6, 12) and out["shortlist"].shape == (6, 3)
    torch.testing.assert_close(lp.logsumexp(-1), torch.zeros(6), atol=1e-5, rtol=0)
    assert (out["shortlist"] == out["scene"].unsqueeze(-1)).any(-1).all()
    assert torch.equal(out["scene"], lp.argmax(-1))
    assert torch.equal(out["shortlist"], out["shortlist"].sort(-1).values)
    # the shortlist is the pooled classifier's top 3
    top = out["shortlist_log_probs"].topk(3, -1).indices.sort(-1).values
    assert torch.equal(out["shortlist"], top)
    dec = out["attention"]["position_decoder"]
    assert dec.shape[:2] == (6, 12)
    decoded = torch.zeros(6, 12, dtype=torch.bool).scatter(1, out["shortlist"], True)
    assert (dec[~decoded] == 0).all() and (dec[decoded].sum(-1) > 0.99).all()


def test_training_forces_the_true_scene_in_and_the_loss_trains_the_shortlist():
    torch.manual_seed(2)
    model = build_model(cfg(2), 9, load_backbone_weights=False).train()
    scene = torch.tensor([8, 0, 5, 3])
    out = model(images(4), scene)
    assert (out["shortlist"] == scene.unsqueeze(-1)).any(-1).all()
    terms = PoseLoss(preset("tiny").loss)(out, torch.zeros(4, 3),
                                          torch.tensor([[1.0, 0, 0, 0]]).expand(4, 4), scene)
    assert terms["shortlist_nll"] > 0
    torch.testing.assert_close(
        terms["loss"], terms["pose"] + terms["scene_nll"] + terms["shortlist_nll"])
    terms["loss"].backward()
    assert model.scene_shortlist.classifier.weight.grad.abs().sum() > 0
    q = model.position.queries.weight.grad
    used = out["shortlist"].unique()
    assert (q[used].abs().sum(-1) > 0).all()
    unused = torch.ones(9, dtype=torch.bool)
    unused[used] = False
    assert (q[unused] == 0).all()  # scenes not decoded get no gradient through the decoder


@pytest.mark.parametrize("trains_backbone", [True, False])
def test_the_shortlist_trains_the_backbone_only_when_asked(trains_backbone):
    torch.manual_seed(3)
    model = build_model(dataclasses.replace(cfg(2), shortlist_trains_backbone=trains_backbone),
                        5, load_backbone_weights=False).train()
    out = model(images(2), torch.tensor([1, 4]))
    out["shortlist_log_probs"][:, 1].sum().backward()  # a shortlist term alone
    assert model.scene_shortlist.classifier.weight.grad.abs().sum() > 0
    grads = [p.grad for p in model.backbone.parameters()]
    reached = any(g is not None and g.abs().sum() > 0 for g in grads)
    assert reached == trains_backbone


def test_select_and_combine():
    logits = torch.tensor([[0.0, 3.0, 1.0, 2.0]])
    assert select(logits, 2, None).tolist() == [[1, 3]]
    assert select(logits, 2, torch.tensor([0])).tolist() == [[0, 1]]
    pooled = torch.log_softmax(logits, -1)
    index = torch.tensor([[1, 3]])
    lp = combine(pooled, index, torch.tensor([[0.0, 0.0]]))
    p, q = pooled.exp()[0], lp.exp()[0]
    torch.testing.assert_close(q[[0, 2]], p[[0, 2]])
    torch.testing.assert_close(q[[1, 3]], (p[1] + p[3]).expand(2) / 2)


def test_add_scenes_grows_the_shortlist_and_keeps_its_rows():
    torch.manual_seed(3)
    model = build_model(cfg(2), 3, load_backbone_weights=False)
    w = model.scene_shortlist.classifier.weight.detach().clone()
    assert model.add_scenes(4) == 7
    grown = model.scene_shortlist.classifier
    assert grown.out_features == 7 and torch.equal(grown.weight[:3], w)
    with torch.no_grad():
        out = model.eval()(images(2))
    assert out["scene_log_probs"].shape == (2, 7) and out["shortlist"].shape == (2, 2)


def test_saved_config_rebuilds_the_shortlist():
    """A checkpoint's config (``dataclasses.asdict`` of the run) alone rebuilds the model."""
    from msapr.config.run import run_config_from_dict

    run = dataclasses.replace(preset("tiny"), model=cfg(2))
    torch.manual_seed(4)
    model = build_model(run.model, 4, load_backbone_weights=False).eval()
    rebuilt = run_config_from_dict(dataclasses.asdict(run))
    assert rebuilt.model.scene_shortlist == 2
    again = build_model(rebuilt.model, 4, load_backbone_weights=False).eval()
    again.load_state_dict(model.state_dict())  # strict: the same parameters
    with torch.no_grad():
        a, b = model(images(2)), again(images(2))
    torch.testing.assert_close(b["scene_log_probs"], a["scene_log_probs"])


def test_export_with_a_shortlist(tmp_path):
    from msapr.evaluate.export import check_export, export_metadata, export_program, save_pt2

    run = preset("tiny")
    torch.manual_seed(5)
    model = build_model(cfg(2), 6, load_backbone_weights=False).eval()
    out = tmp_path / "m.pt2"
    save_pt2(export_program(model, run.augment.crop),
             export_metadata(dataclasses.replace(run, model=cfg(2)),
                             [("d", f"s{i}") for i in range(6)]), out)
    assert check_export(model, out, batch=3) < 1e-4


@pytest.mark.parametrize("value", [-1, 100_001])
def test_bad_shortlist_sizes_are_refused(value):
    with pytest.raises(MsaprError, match=r"model\.scene_shortlist"):
        cfg(value).validate()
