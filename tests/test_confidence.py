"""Scene confidence: calibration error, temperature fitting, abstention, the names scripts
rely on (predictions.parquet columns, report.json keys), the checkpoint's temperature."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from msapr.evaluate.calibration import (
    coverage_curve,
    coverage_points,
    expected_calibration_error,
    reliability,
)
from msapr.evaluate.report import SCENE_KEYS, render_markdown
from msapr.evaluate.runner import predict_batches, write_outputs
from msapr.geometry import pose
from msapr.manifests.baseline import TrainingPoses
from msapr.manifests.io import column_array
from msapr.model.checkpoint import CheckpointError, load_model, read_checkpoint, save_checkpoint
from msapr.model.temperature import (
    Tempered,
    fit_temperature,
    log_softmax,
    scene_nll,
    tempered,
    tempered_log_probs,
)

# ----------------------------------------------------------------------------- calibration


def test_ece_of_calibrated_probabilities_is_zero():
    # Two bins, each image's stated probability the bin's observed accuracy exactly.
    conf = np.r_[np.full(4, 0.75), np.full(10, 0.9)]
    correct = np.r_[[True, True, True, False], [True] * 9 + [False]]
    assert expected_calibration_error(conf, correct) == pytest.approx(0.0, abs=1e-12)


def test_ece_of_an_overconfident_set_by_hand():
    # Every image at 0.9, six of ten right: one bin, |0.6 - 0.9|.
    conf, correct = np.full(10, 0.9), np.arange(10) < 6
    assert expected_calibration_error(conf, correct) == pytest.approx(0.3)
    # Two bins: 0.95 with 2/4 right (gap 0.45) and 0.55 with 4/4 right (gap 0.45)... weighted.
    conf = np.r_[np.full(4, 0.95), np.full(6, 0.55)]
    correct = np.r_[[True, True, False, False], [True] * 6]
    want = (4 * abs(0.5 - 0.95) + 6 * abs(1.0 - 0.55)) / 10
    assert expected_calibration_error(conf, correct) == pytest.approx(want)
    bins = reliability(conf, correct)
    assert [b["n"] for b in bins] == [6, 4]
    assert bins[1]["lo"] == pytest.approx(14 / 15) and bins[1]["accuracy"] == 0.5


def test_ece_without_images_is_none_and_bin_edges_are_half_open():
    assert expected_calibration_error(np.zeros(0), np.zeros(0, bool)) is None
    # 1/15 belongs to the first bin (lo, hi], 0 too; 1.0 to the last.
    bins = reliability(np.array([0.0, 1 / 15, 1.0]), np.array([True, False, True]))
    assert [(b["n"], round(b["lo"] * 15)) for b in bins] == [(2, 0), (1, 14)]


def test_coverage_curve_answers_the_most_confident_first():
    conf = np.array([0.2, 0.9, 0.6, 0.8])
    correct = np.array([False, True, False, True])
    cov, acc, thr = coverage_curve(conf, correct)
    np.testing.assert_allclose(cov, [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(acc, [1.0, 1.0, 2 / 3, 0.5])
    np.testing.assert_allclose(thr, [0.9, 0.8, 0.6, 0.2])
    points = coverage_points(conf, correct, (0.5, 1.0))
    assert points == [{"coverage": 0.5, "n": 2, "accuracy": 1.0, "min_scene_prob": 0.8},
                      {"coverage": 1.0, "n": 4, "accuracy": 0.5, "min_scene_prob": 0.2}]


# ----------------------------------------------------------------------------- temperature


@pytest.mark.parametrize("t0", [0.5, 2.5])
def test_temperature_fit_recovers_a_known_temperature(t0):
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, (4000, 5))
    p = np.exp(log_softmax(logits / t0))
    labels = (rng.random(len(p))[:, None] > np.cumsum(p, axis=1)).sum(axis=1)
    # The model's log-probabilities, not its logits: the same fit (log_softmax ignores shifts).
    t = fit_temperature(log_softmax(logits), labels)
    assert t == pytest.approx(t0, rel=0.1)
    assert scene_nll(log_softmax(logits), labels, t) <= scene_nll(log_softmax(logits), labels)
    assert fit_temperature(np.zeros((0, 5)), np.zeros(0, np.int64)) is None


def test_temperature_is_one_when_no_image_is_wrong():
    """Every argmax right: the NLL falls towards T -> 0, no evidence to sharpen on."""
    rng = np.random.default_rng(2)
    logits = rng.normal(0, 1, (300, 4))
    labels = logits.argmax(1)
    assert fit_temperature(log_softmax(logits), labels) == 1.0
    labels[0] = (labels[0] + 1) % 4  # one wrong answer: a finite optimum again
    assert 0.05 < fit_temperature(log_softmax(logits), labels) < 20


def test_temperature_floor_keeps_a_timid_fit_at_the_floor_and_lets_softening_through():
    """A floor at 1 (train.temperature_min's default) never sharpens: a fit whose optimum lies
    below it returns the floor exactly, one above it is the unconstrained fit."""
    rng = np.random.default_rng(3)
    logits = rng.normal(0, 3, (4000, 5))
    for t0, floor in [(0.5, 1.0), (0.5, 0.25), (2.5, 1.0)]:
        p = np.exp(log_softmax(logits / t0))
        labels = (rng.random(len(p))[:, None] > np.cumsum(p, axis=1)).sum(axis=1)
        free = fit_temperature(log_softmax(logits), labels)
        assert free == pytest.approx(t0, rel=0.1)
        t = fit_temperature(log_softmax(logits), labels, lowest=floor)
        assert t == (floor if free < floor else pytest.approx(free, rel=1e-6))


def test_tempering_keeps_the_argmax_and_equals_scaled_logits():
    rng = np.random.default_rng(1)
    logits = rng.normal(0, 2, (50, 4))
    lp = log_softmax(logits)
    np.testing.assert_allclose(tempered_log_probs(lp, 3.0), log_softmax(logits / 3.0),
                               atol=1e-12)
    assert (tempered_log_probs(lp, 3.0).argmax(1) == lp.argmax(1)).all()
    assert tempered_log_probs(lp, None) is not None
    x = torch.from_numpy(lp)
    assert tempered(x, None) is x
    np.testing.assert_allclose(tempered(x, 3.0).numpy(), log_softmax(logits / 3.0), atol=1e-12)


def test_tempered_model_scales_only_the_scene_log_probs(tiny_checkpoint):
    _, model, cfg, _ = tiny_checkpoint
    x = torch.rand(2, 3, cfg.augment.crop, cfg.augment.crop)
    with torch.no_grad():
        plain, warm = model(x), Tempered(model, 2.0)(x)
    torch.testing.assert_close(warm["scene_log_probs"],
                               torch.log_softmax(plain["scene_log_probs"] / 2.0, -1))
    torch.testing.assert_close(warm["position"], plain["position"])
    assert torch.equal(warm["scene"], plain["scene"])


def test_an_export_bakes_in_and_names_the_temperature(tiny_checkpoint):
    from msapr.evaluate.export import UInt8Model, export_metadata

    _, model, cfg, scenes = tiny_checkpoint
    images = torch.randint(0, 256, (2, 3, cfg.augment.crop, cfg.augment.crop),
                           dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        plain = UInt8Model(model).eval()(images)
        warm = UInt8Model(Tempered(model, 2.0)).eval()(images)
    torch.testing.assert_close(warm[0], torch.log_softmax(plain[0] / 2.0, -1))
    torch.testing.assert_close(warm[1], plain[1])
    assert export_metadata(cfg, scenes, 2.0)["scene_temperature"] == 2.0
    assert export_metadata(cfg, scenes)["scene_temperature"] is None


# ----------------------------------------------------------------------------- checkpoint


def test_checkpoint_without_temperature_loads_and_with_one_carries_it(tiny_checkpoint, tmp_path):
    path = tiny_checkpoint[0]
    assert "scene_temperature" not in read_checkpoint(path)
    assert load_model(path).scene_temperature is None
    ckpt = torch.load(path, weights_only=True)
    save_checkpoint({**ckpt, "scene_temperature": 1.7}, tmp_path / "t.pt")
    assert load_model(tmp_path / "t.pt").scene_temperature == 1.7
    for bad in (0.0, -1.0, float("nan"), "2", True):
        save_checkpoint({**ckpt, "scene_temperature": bad}, tmp_path / "bad.pt")
        with pytest.raises(CheckpointError, match="scene_temperature"):
            read_checkpoint(tmp_path / "bad.pt")


# ----------------------------------------------------------------------------- report

MODEL_SCENES = [("cam", "Kings"), ("cam", "Shop"), ("sev", "chess")]


class GuessingModel(torch.nn.Module):
    """Scene = pixel (0, 0) channel 0; its log-probabilities from pixel (0, 0) channel 1 (the
    chosen scene's probability spans 0.34 to 0.99); position from row 1."""

    def forward(self, images):
        scene = (images[:, 0, 0, 0] * 255).round().long()
        conf = 0.34 + 0.65 * images[:, 1, 0, 0]
        probs = ((1 - conf) / (len(MODEL_SCENES) - 1))[:, None].repeat(1, len(MODEL_SCENES))
        probs[torch.arange(len(images)), scene] = conf
        q = torch.nn.functional.normalize(images[:, 1, 1, :4] + 0.1, dim=-1)
        return {"position": images[:, 0, 1, :3] * 25.5, "orientation": q,
                "scene_log_probs": probs.log(), "scene": scene}


def _report(tmp_path, min_scene_prob, temperature=None):
    rng = np.random.default_rng(0)
    batches = []
    for b in range(4):
        true = rng.integers(0, len(MODEL_SCENES), 6)
        guess = np.where(rng.random(6) < 0.3, (true + 1) % len(MODEL_SCENES), true)
        img = torch.from_numpy(rng.integers(0, 255, (6, 3, 6, 6), dtype=np.uint8))
        img[:, 0, 0, 0] = torch.from_numpy(guess.astype(np.uint8))
        batches.append({"image": img, "scene": torch.from_numpy(true),
                        "position": torch.from_numpy(rng.normal(0, 5, (6, 3)).astype(np.float32)),
                        "orientation": torch.from_numpy(
                            pose.canonical_quat(rng.normal(size=(6, 4))).astype(np.float32)),
                        "key": [f"k{b}_{i}" for i in range(6)]})
    pred, _, _ = predict_batches(
        GuessingModel(), batches, model_scenes=MODEL_SCENES, data_scenes=MODEL_SCENES,
        to_model_index=np.arange(len(MODEL_SCENES)), temperature=temperature,
        prepare=lambda b: {**b, "image": b["image"].float() / 255})
    training = {s: TrainingPoses([f"t{i}" for i in range(5)], rng.normal(0, 5, (5, 3)),
                                 pose.canonical_quat(rng.normal(size=(5, 4))))
                for s in MODEL_SCENES}
    out = tmp_path / "report"
    meta = {"checkpoint": {"path": "run/best.pt", "step": 3}, "min_scene_prob": min_scene_prob,
            "scene_temperature": temperature}
    report = write_outputs(out, pred, {s: t.baseline() for s, t in training.items()},
                           meta=meta, runtime={}, training=training, make_plots=True,
                           min_scene_prob=min_scene_prob)
    return out, report, pq.read_table(out / "predictions.parquet")


def test_abstentions_are_counted_never_dropped(tmp_path):
    out, report, t = _report(tmp_path, min_scene_prob=0.6)
    assert t.num_rows == 24 == report["overall"]["n"]  # every image keeps its row
    for name in ("scene_prob", "runner_up_dataset", "runner_up_scene", "runner_up_prob",
                 "scene_nll", "abstained"):
        assert name in t.column_names
    prob = column_array(t, "scene_prob")
    abstained = column_array(t, "abstained").astype(bool)
    np.testing.assert_array_equal(abstained, prob < 0.6)
    assert 0 < abstained.sum() < t.num_rows
    assert json.loads(t.schema.metadata[b"msapr.min_scene_prob"]) == 0.6
    scene = np.asarray(column_array(t, "scene"), dtype=object)
    err = column_array(t, "position_error_m")
    on_disk = json.loads((out / "report.json").read_text())
    for e in on_disk["scenes"]:
        assert tuple(e) == SCENE_KEYS
        m = scene == e["scene"]
        assert e["abstained"] == int((m & abstained).sum())
        assert e["answered"]["n"] == int((m & ~abstained).sum()) == e["n"] - e["abstained"]
        if e["answered"]["n"]:
            assert e["answered"]["median_position_m"] == pytest.approx(
                float(np.median(err[m & ~abstained])))
        assert e["scene_nll"] == pytest.approx(float(column_array(t, "scene_nll")[m].mean()))
        assert e["scene_ece"] == pytest.approx(expected_calibration_error(
            prob[m], column_array(t, "scene_correct")[m].astype(bool)))
    assert on_disk["overall"]["abstained"] == int(abstained.sum())
    assert on_disk["calibration"]["min_scene_prob"] == 0.6
    assert {"plots/reliability.png", "plots/coverage.png"} <= set(on_disk["files"]["plots"])
    md = (out / "report.md").read_text()
    assert "## Scene confidence" in md and "below 0.6 abstain" in md and "| NLL" in md


def test_runner_up_is_the_second_most_probable_scene(tmp_path):
    _, _, t = _report(tmp_path, min_scene_prob=0.0)
    probs = column_array(t, "scene_probs")
    order = np.argsort(-probs, axis=1, kind="stable")
    names = [s for _, s in MODEL_SCENES]
    assert not column_array(t, "abstained").any()
    np.testing.assert_allclose(column_array(t, "scene_prob"), probs[np.arange(len(probs)),
                                                                   order[:, 0]], rtol=1e-6)
    np.testing.assert_allclose(column_array(t, "runner_up_prob"),
                               probs[np.arange(len(probs)), order[:, 1]], rtol=1e-6)
    second = column_array(t, "runner_up_scene")
    ties = np.isclose(probs[np.arange(len(probs)), order[:, 1]],
                      probs[np.arange(len(probs)), order[:, 2]])
    assert all(s == names[o] for s, o, tie in zip(second, order[:, 1], ties, strict=True)
               if not tie)


def test_temperature_changes_probabilities_not_choices(tmp_path):
    _, plain, a = _report(tmp_path / "a", 0.0)
    _, warm, b = _report(tmp_path / "b", 0.0, temperature=3.0)
    np.testing.assert_array_equal(column_array(a, "pred_scene_index"),
                                  column_array(b, "pred_scene_index"))
    assert column_array(b, "scene_prob").max() < column_array(a, "scene_prob").max()
    assert warm["scene_temperature"] == 3.0
    assert "temperature 3 fitted" in render_markdown(warm)
    assert "no temperature applied" in render_markdown(plain)


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def calibrated(packed, tmp_path_factory):
    """A tiny model trained for two steps with frames held out: its run folder."""
    from msapr.config.run import preset
    from msapr.config.structured import merge
    from msapr.train.loop import train

    cfg = merge(preset("tiny"), {
        "augment": {"crop": 32},
        "train": {"steps": 2, "batch_size": 4, "val_every": 2, "checkpoint_every": 1,
                  "keep_checkpoints": 1, "device": "cpu"},
        "data": {"workers": 0, "val_fraction": 0.2}})
    return train(cfg, [packed], tmp_path_factory.mktemp("calrun") / "run", progress=False).parent


@pytest.mark.slow
def test_training_stores_a_temperature_that_eval_applies(calibrated, packed, tmp_path):
    import os

    from msapr.cli.app import app
    from typer.testing import CliRunner

    last = read_checkpoint(calibrated / "last.pt")
    t = last["scene_temperature"]
    assert 0.05 <= t <= 20 and list(last)[-1] == "scene_temperature"
    assert os.path.samefile(calibrated / "last.pt", calibrated / "step-0000002.pt")
    assert "scene_temperature" in read_checkpoint(calibrated / "best.pt")
    from msapr.train.metrics_jsonl import read_metrics

    fitted = {r["checkpoint"]: r for r in read_metrics(calibrated / "metrics.jsonl",
                                                         "temperature")}
    assert fitted["last.pt"]["scene_temperature"] == pytest.approx(t)
    assert fitted["last.pt"]["step"] == 2 and fitted["last.pt"]["held_out"] > 0
    out = tmp_path / "r"
    res = CliRunner().invoke(app, ["eval", str(calibrated / "last.pt"), "--data", str(packed),
                                   "--out", str(out), "--device", "cpu", "--workers", "0",
                                   "--timing-images", "0", "--no-plots", "--quiet",
                                   "--min-scene-prob", "0.3"])
    assert res.exit_code == 0, res.output
    report = json.loads((out / "report.json").read_text())
    assert report["scene_temperature"] == pytest.approx(t)
    table = pq.read_table(out / "predictions.parquet")
    abstained = column_array(table, "abstained").astype(bool)
    assert report["overall"]["abstained"] == int(abstained.sum())
    assert sum(e["abstained"] for e in report["scenes"]) == int(abstained.sum())
    assert table.num_rows == report["overall"]["n"]
    assert "abstained" in res.output
