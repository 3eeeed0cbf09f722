"""msapr eval: error functions, baseline, report pipeline and outputs."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from msapr.config.errors import MsaprError
from msapr.config.version import MSAPR_VERSION
from msapr.evaluate import metrics
from msapr.evaluate.plots import horizontal_basis
from msapr.evaluate.report import SCENE_KEYS, fmt_pose
from msapr.evaluate.runner import match_scenes, predict_batches, write_outputs
from msapr.geometry import pose, pose_torch
from msapr.geometry.pose import chordal_mean_quat
from msapr.manifests.baseline import (
    TrainingPoses,
    baselines_from_packs,
    fit_baseline,
    training_poses_from_packs,
)
from msapr.manifests.io import column_array
from msapr.manifests.schema import MANIFEST_SCHEMA


def _qz(deg):
    """w-first quaternion of a rotation by ``deg`` about z."""
    a = np.deg2rad(deg) / 2
    return np.array([np.cos(a), 0.0, 0.0, np.sin(a)])


# ----------------------------------------------------------------------------- errors


def test_orientation_error_hand_values():
    q = np.stack([_qz(0), _qz(90), _qz(30)])
    q_gt = np.stack([_qz(0), _qz(0), _qz(-30)])
    np.testing.assert_allclose(pose.orientation_error_deg(q, q_gt), [0, 90, 60], atol=1e-9)
    # q and -q are the same rotation; the norm of the inputs does not matter.
    np.testing.assert_allclose(pose.orientation_error_deg(-3 * q, q), 0, atol=1e-6)
    # 350 deg about z is 10 deg the other way.
    assert pose.orientation_error_deg(_qz(350)[None], _qz(0)[None])[0] == pytest.approx(10)


def test_orientation_error_nearly_equal_quaternions_is_finite():
    q = np.array([[0.5, 0.5, 0.5, 0.5]])
    for eps in (0.0, 1e-16, 1e-12, 1e-8):
        e = pose.orientation_error_deg(q + eps, q)
        assert np.isfinite(e).all() and 0 <= e[0] < 1e-3
    # float32 inputs whose dot product rounds above 1 (the reference's NaN)
    t = torch.tensor([[0.9999999, 1e-4, 0.0, 0.0]], dtype=torch.float32)
    assert torch.isfinite(pose_torch.orientation_error_deg(t, t)).all()


def test_position_error_is_euclidean_distance_of_centres():
    np.testing.assert_allclose(
        pose.position_error([[0, 0, 0], [1, 1, 1]], [[3, 4, 0], [1, 1, 1]]), [5, 0])


def test_error_summary_and_recalls_by_hand():
    pos = np.array([0.01, 0.2, 0.4, 6.0])
    ori = np.array([1.0, 1.0, 4.0, 1.0])
    s = metrics.error_summary(pos, ori)
    assert s["n"] == 4
    assert s["median_position_m"] == pytest.approx(0.3)
    assert s["mean_position_m"] == pytest.approx(6.61 / 4)
    assert s["p90_position_m"] == pytest.approx(0.4 + 0.7 * 5.6)  # linear interpolation
    assert s["median_orientation_deg"] == pytest.approx(1.0)
    assert s["recall"] == {"5cm/5deg": 0.25, "25cm/2deg": 0.5, "50cm/5deg": 0.75,
                           "5m/10deg": 0.75}
    empty = metrics.error_summary(np.zeros(0), np.zeros(0))
    assert empty["median_position_m"] is None and empty["recall"]["5m/10deg"] is None


def test_scene_summary_splits_by_scene_correctness():
    s = metrics.scene_summary([1.0, 2.0, 30.0], [1.0, 2.0, 90.0], [True, True, False])
    assert s["scene_accuracy"] == pytest.approx(2 / 3)
    assert s["scene_right"] == {"n": 2, "median_position_m": 1.5, "median_orientation_deg": 1.5}
    assert s["scene_wrong"] == {"n": 1, "median_position_m": 30.0,
                                "median_orientation_deg": 90.0}


def test_dataset_number_is_mean_of_per_scene_medians():
    scenes = [{"median_position_m": 0.1, "median_orientation_deg": 4.0},
              {"median_position_m": 0.3, "median_orientation_deg": 8.0},
              {"median_position_m": None, "median_orientation_deg": None}]
    assert metrics.average_of_medians(scenes) == {
        "avg_median_position_m": pytest.approx(0.2), "avg_median_orientation_deg": 6.0}


def test_paper_cell_format():
    assert fmt_pose(0.11, 4.476) == "0.11m/4.48°"
    assert fmt_pose(0.012, 1.0) == "0.012m/1.00°"
    assert fmt_pose(None, None) == "-/-"


# ----------------------------------------------------------------------------- baseline


def test_chordal_mean_hand_cases():
    # +-30 deg about z average to the identity, whatever the quaternions' signs.
    q = np.stack([_qz(30), -_qz(-30)])
    np.testing.assert_allclose(chordal_mean_quat(q), [1, 0, 0, 0], atol=1e-12)
    # 0 and 90 deg about z: 45 deg about z.
    np.testing.assert_allclose(chordal_mean_quat(np.stack([_qz(0), _qz(90)])), _qz(45),
                               atol=1e-12)
    b = fit_baseline(np.array([[0, 0, 0], [2, 4, 6.0]]), np.stack([_qz(10), _qz(10)]))
    np.testing.assert_allclose(b.position, [1, 2, 3])
    pe, oe = b.errors(np.array([[1, 2, 3.0]]), _qz(40)[None])
    assert pe[0] == pytest.approx(0) and oe[0] == pytest.approx(30)


def _write_manifest(path, rows):
    """A minimal pack at ``path.parent.parent``: this one manifest and its registry."""
    from msapr.manifests.schema import SCENES_SCHEMA

    cols = {f.name: [] for f in MANIFEST_SCHEMA}
    for i, r in enumerate(rows):
        full = {"key": f"{r['dataset']}_{r['scene']}_s_{i:06d}", "shard": "x.tar",
                "offset": 512, "size": 1, "scene_id": 0, "split": "train", "seq": "s",
                "width": 8, "height": 8, "hfov_deg": None, "sha256": "0", "source": "x.png",
                **r}
        for k in cols:
            cols[k].append(full[k])
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols, schema=MANIFEST_SCHEMA), path)
    names = sorted({(r["dataset"], r["scene"]) for r in rows})
    registry = [{"scene_id": i, "dataset": d, "scene": s, "n_train": 1, "n_test": 0,
                 "position_min": [0.0] * 3, "position_max": [0.0] * 3,
                 "position_mean": [0.0] * 3} for i, (d, s) in enumerate(names)]
    pq.write_table(pa.Table.from_pylist(registry, schema=SCENES_SCHEMA),
                   path.parent.parent / "scenes.parquet")


def test_baselines_from_manifests_and_missing_scene_error(tmp_path):
    rows = [{"dataset": "d", "scene": "a", "position": [0.0, 0.0, 0.0],
             "orientation": list(_qz(30))},
            {"dataset": "d", "scene": "a", "position": [2.0, 0.0, 0.0],
             "orientation": list(_qz(-30))},
            {"dataset": "d", "scene": "b", "position": [5.0, 5.0, 5.0],
             "orientation": list(_qz(90))}]
    _write_manifest(tmp_path / "manifests" / "d-train.parquet", rows)
    got = baselines_from_packs([tmp_path], [("d", "a"), ("d", "b")])
    np.testing.assert_allclose(got[("d", "a")].position, [1, 0, 0])
    np.testing.assert_allclose(got[("d", "a")].orientation, [1, 0, 0, 0], atol=1e-12)
    assert got[("d", "b")].n_train == 1
    with pytest.raises(MsaprError, match="d/zzz"):
        baselines_from_packs([tmp_path], [("d", "a"), ("d", "zzz")])


def test_nearest_training_pose_by_hand():
    # A scene whose training cameras stand 1 m apart on x, each turned a further 10 deg.
    train = TrainingPoses(["t0", "t1", "t2"], np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]),
                          np.stack([_qz(0), _qz(10), _qz(20)]))
    assert train.spread() == pytest.approx((1.0, 10.0))
    q = np.array([[0, 0, 0], [1.2, 0, 0], [0.1, 0, 0], [5, 0, 0.0]])
    near = train.nearest(q, np.stack([_qz(0), _qz(11), _qz(19), _qz(30)]))
    # the exact pose; the nearest in both; 0.1 m and 19 deg from t0 (0.1 + 1.9 spreads)
    # loses to 0.9 m and 9 deg from t1 (0.9 + 0.9); beyond the walk's end: its last pose
    assert near.key == ["t0", "t1", "t1", "t2"] and near.index.tolist() == [0, 1, 1, 2]
    np.testing.assert_allclose(near.position_error, [0, 0.2, 0.9, 3], atol=1e-12)
    np.testing.assert_allclose(near.orientation_error, [0, 1, 9, 10], atol=1e-9)
    # a camera that never moves: spread 1 instead of 0, the answer its one pose
    still = TrainingPoses(["only"], np.zeros((1, 3)), _qz(0)[None])
    assert still.spread() == (1.0, 1.0) and still.nearest(q, np.tile(_qz(5), (4, 1))).key == [
        "only"] * 4


def test_nearest_training_pose_is_the_same_in_any_chunking():
    rng = np.random.default_rng(3)
    train = TrainingPoses([f"t{i}" for i in range(300)], rng.normal(0, 2, (300, 3)),
                          pose.canonical_quat(rng.normal(size=(300, 4))))
    p, q = rng.normal(0, 2, (70, 3)), pose.canonical_quat(rng.normal(size=(70, 4)))
    sp, sq = train.spread()
    brute = (pose.position_error(p[:, None], train.position[None]) / sp
             + pose.orientation_error_deg(q[:, None], train.orientation[None]) / sq).argmin(1)
    for chunk in (1, 7, 512):
        assert train.nearest(p, q, chunk=chunk).index.tolist() == brute.tolist()


def test_training_poses_from_manifests_keep_keys_and_order(tmp_path):
    rows = [{"dataset": "d", "scene": s, "position": [float(i), 0.0, 0.0],
             "orientation": list(_qz(i))} for i, s in enumerate("abab")]
    _write_manifest(tmp_path / "manifests" / "d-train.parquet", rows)
    got = training_poses_from_packs([tmp_path], [("d", "b"), ("d", "a")])
    assert got[("d", "a")].key == ["d_a_s_000000", "d_a_s_000002"]
    np.testing.assert_allclose(got[("d", "b")].position[:, 0], [1, 3])
    with pytest.raises(MsaprError, match="d/c"):
        training_poses_from_packs([tmp_path], [("d", "c")])


# ----------------------------------------------------------------------------- plots


def test_horizontal_plane_from_camera_up():
    # Cameras looking along +x with world z up (Cambridge-like): c2w columns x_c, y_c, z_c.
    r = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.0]])
    q = np.repeat(pose.matrix_to_quat(r)[None], 50, 0)
    rng = np.random.default_rng(0)
    p = np.c_[rng.normal(0, 10, 50), rng.normal(0, 3, 50), rng.normal(0, 0.1, 50)]
    basis = horizontal_basis(p, q)
    np.testing.assert_allclose(basis @ [0, 0, 1], 0, atol=1e-9)  # both axes horizontal
    np.testing.assert_allclose(np.cross(basis[0], basis[1]), [0, 0, 1], atol=1e-9)  # from above
    assert abs(basis[0][0]) > 0.99  # main direction of travel first


# ----------------------------------------------------------------------------- pipeline

MODEL_SCENES = [("cam", "Kings"), ("cam", "Shop"), ("sev", "chess"), ("sev", "fire")]
DATA_SCENES = [("cam", "Kings"), ("sev", "chess"), ("sev", "fire")]  # stream's order


class FakeModel(torch.nn.Module):
    """Reads its answer from the image: pixel (0, 0) channel 0 = scene index, channel 1 = 255
    when it should pick the wrong scene; position = three pixels of row 1 / 10."""

    def forward(self, images):
        scene = (images[:, 0, 0, 0] * 255).round().long()
        wrong = images[:, 1, 0, 0] > 0.5
        scene = torch.where(wrong, (scene + 1) % len(MODEL_SCENES), scene)
        pos = images[:, 0, 1, :3] * 25.5
        q = torch.nn.functional.normalize(images[:, 1, 1, :4] + 0.1, dim=-1)
        logp = torch.full((len(images), len(MODEL_SCENES)), -5.0)
        logp[torch.arange(len(images)), scene] = 0.0
        return {"position": pos, "orientation": q, "scene_log_probs": logp.log_softmax(-1),
                "scene": scene}


def _batches(rng, n_batches=4, bs=5):
    to_model = match_scenes(DATA_SCENES, MODEL_SCENES)
    out = []
    for b in range(n_batches):
        data_idx = rng.integers(0, len(DATA_SCENES), bs)
        img = torch.from_numpy(rng.integers(0, 255, (bs, 3, 6, 6), dtype=np.uint8))
        img[:, 0, 0, 0] = torch.from_numpy(to_model[data_idx].astype(np.uint8))
        img[:, 1, 0, 0] = torch.from_numpy(np.where(rng.random(bs) < 0.2, 255, 0)
                                           .astype(np.uint8))
        out.append({"image": img, "scene": torch.from_numpy(data_idx),
                    "position": torch.from_numpy(rng.normal(0, 5, (bs, 3)).astype(np.float32)),
                    "orientation": torch.from_numpy(
                        pose.canonical_quat(rng.normal(size=(bs, 4))).astype(np.float32)),
                    "key": [f"k{b:02d}_{i}" for i in range(bs)]})
    return out, to_model


@pytest.fixture(scope="module")
def fake_report(tmp_path_factory):
    rng = np.random.default_rng(0)
    batches, to_model = _batches(rng)
    pred, timing, kept = predict_batches(
        FakeModel(), batches, model_scenes=MODEL_SCENES, data_scenes=DATA_SCENES,
        to_model_index=to_model, prepare=lambda b: {**b, "image": b["image"].float() / 255},
        keep_for_timing=3)
    assert kept.shape == (3, 3, 6, 6) and timing["n_timed_batch"] == 15
    training = {s: TrainingPoses([f"{s[1]}_t{i}" for i in range(10)], rng.normal(0, 5, (10, 3)),
                                 pose.canonical_quat(rng.normal(size=(10, 4))))
                for s in DATA_SCENES}
    baselines = {s: t.baseline() for s, t in training.items()}
    out = tmp_path_factory.mktemp("eval") / "report"
    meta = {"checkpoint": {"path": "run/best.pt", "step": 7}, "packs": ["p"], "split": "test"}
    report = write_outputs(out, pred, baselines, meta=meta, runtime=timing, training=training)
    return out, report, pred


def test_report_lists_every_scene_with_documented_keys(fake_report):
    out, report, pred = fake_report
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    assert [(e["dataset"], e["scene"]) for e in on_disk["scenes"]] == sorted(
        set(zip(pred.dataset, pred.scene, strict=True)))
    for e in on_disk["scenes"]:
        assert tuple(e) == SCENE_KEYS
        assert MODEL_SCENES[e["scene_id"]] == (e["dataset"], e["scene"])
        assert set(e["recall"]) == {"5cm/5deg", "25cm/2deg", "50cm/5deg", "5m/10deg"}
    assert [d["dataset"] for d in on_disk["datasets"]] == ["cam", "sev"]
    assert on_disk["overall"]["n"] == len(pred.key) == 20
    assert {"avg_median_position_m", "avg_median_orientation_deg", "scene_accuracy"} <= set(
        on_disk["datasets"][0])


class FakeShortlistModel(FakeModel):
    """FakeModel with a shortlist of two, the chosen scene and the next index: an image sent
    to the wrong scene (true + 1) decodes true + 1 and true + 2, never its true scene."""

    def forward(self, images):
        out = super().forward(images)
        n = len(MODEL_SCENES)
        out["shortlist"] = torch.stack([out["scene"], (out["scene"] + 1) % n], -1).sort(-1).values
        return out


def test_shortlist_recall_is_reported_per_scene(fake_report, tmp_path):
    _, plain, _ = fake_report
    assert plain["overall"]["shortlist_recall"] is None
    assert all(e["shortlist_recall"] is None for e in plain["scenes"])
    rng = np.random.default_rng(0)
    batches, to_model = _batches(rng)
    pred, _, _ = predict_batches(
        FakeShortlistModel(), batches, model_scenes=MODEL_SCENES, data_scenes=DATA_SCENES,
        to_model_index=to_model, prepare=lambda b: {**b, "image": b["image"].float() / 255})
    baselines = {s: fit_baseline(rng.normal(0, 5, (4, 3)),
                                 pose.canonical_quat(rng.normal(size=(4, 4))))
                 for s in DATA_SCENES}
    report = write_outputs(tmp_path / "r", pred, baselines, meta={}, runtime={},
                           make_plots=False)
    t = pq.read_table(tmp_path / "r" / "predictions.parquet")
    hit = np.asarray(t["in_shortlist"].to_pylist())
    # The true scene is decoded exactly when the scene was classified right.
    np.testing.assert_array_equal(hit, np.asarray(t["scene_correct"].to_pylist()))
    assert 0 < hit.mean() < 1
    for e in report["scenes"]:
        assert e["shortlist_recall"] == pytest.approx(e["scene_accuracy"])
    assert report["overall"]["shortlist_recall"] == pytest.approx(hit.mean())
    assert "Shortlist recall" in (tmp_path / "r" / "report.md").read_text()


def test_report_medians_recomputed_from_predictions_parquet(fake_report):
    out, report, _ = fake_report
    t = pq.read_table(out / "predictions.parquet")
    names = json.loads(t.schema.metadata[b"msapr.model_scenes"])
    assert names == [list(s) for s in MODEL_SCENES]
    assert t.schema.metadata[b"msapr.version"] == MSAPR_VERSION.encode()
    d = np.asarray(column_array(t, "dataset"), dtype=object)
    s = np.asarray(column_array(t, "scene"), dtype=object)
    probs = column_array(t, "scene_probs")
    np.testing.assert_allclose(probs.sum(1), 1, rtol=1e-3)
    pos = pose.position_error(column_array(t, "position"), column_array(t, "position_gt"))
    np.testing.assert_allclose(pos, column_array(t, "position_error_m"))
    for e in report["scenes"]:
        m = (d == e["dataset"]) & (s == e["scene"])
        assert e["n"] == m.sum()
        assert e["median_position_m"] == np.median(column_array(t, "position_error_m")[m])
        assert e["median_orientation_deg"] == np.median(
            column_array(t, "orientation_error_deg")[m])
        assert e["baseline_median_position_m"] == np.median(
            column_array(t, "baseline_position_error_m")[m])
        assert e["scene_accuracy"] == column_array(t, "scene_correct")[m].mean()
        assert e["nearest_train_median_position_m"] == np.median(
            column_array(t, "nearest_train_position_error_m")[m])
        assert e["nearest_train_median_orientation_deg"] == np.median(
            column_array(t, "nearest_train_orientation_error_deg")[m])
    # the nearest training key names a training sample of the image's own scene
    keys = column_array(t, "nearest_train_key")
    assert all(k.startswith(f"{sc}_t") for k, sc in zip(keys, s, strict=True))
    for ds in report["datasets"]:
        entries = [e for e in report["scenes"] if e["dataset"] == ds["dataset"]]
        assert ds["avg_median_position_m"] == pytest.approx(
            np.mean([e["median_position_m"] for e in entries]))


def test_report_names_where_each_scenes_misclassified_images_went(fake_report):
    out, report, _ = fake_report
    t = pq.read_table(out / "predictions.parquet")
    true = list(zip(column_array(t, "dataset"), column_array(t, "scene"), strict=True))
    chosen = list(zip(column_array(t, "pred_dataset"), column_array(t, "pred_scene"),
                      strict=True))
    assert any(a != b for a, b in zip(true, chosen, strict=True)), "the fake needs some wrong"
    md = (out / "report.md").read_text()
    for e in report["scenes"]:
        wrong = [c for a, c in zip(true, chosen, strict=True)
                 if a == (e["dataset"], e["scene"]) and c != a]
        got = [(w["dataset"], w["scene"], w["n"]) for w in e["misclassified_as"]]
        assert sorted(got) == sorted((d, s, wrong.count((d, s))) for d, s in set(wrong))
        assert [n for *_, n in got] == sorted((n for *_, n in got), reverse=True)
        assert sum(n for *_, n in got) == e["scene_wrong"]["n"]
        if got:
            row = next(line for line in md.splitlines()
                       if line.startswith(f"| {e['dataset']}/{e['scene']} | {e['n']} | "
                                          f"{len(wrong)} |"))
            assert all(f"{s} ({n})" in row for _, s, n in got)
    assert "## Misclassified images" in md


def test_markdown_and_plots_written(fake_report):
    out, report, _ = fake_report
    md = (out / "report.md").read_text()
    assert "| Method | Kings | Average |" in md and "| Method | chess | fire | Average |" in md
    assert "Mean-pose baseline" in md and "m/" in md and "°" in md
    assert "| Nearest training pose |" in md
    for rel in report["files"]["plots"]:
        assert (out / rel).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    names = {p.split("/")[-1] for p in report["files"]["plots"]}
    assert {"confusion.png", "cdf_cam.png", "trajectory_sev_fire.png"} <= names


def test_report_folder_is_replaced_whole_and_foreign_folders_refused(fake_report, tmp_path):
    pred = fake_report[2]
    baselines = {s: fit_baseline(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
                 for s in DATA_SCENES}
    out = tmp_path / "report"
    write_outputs(out, pred, baselines, meta={}, runtime={}, make_plots=False)
    stale = out / "plots" / "trajectory_old_scene.png"
    stale.write_bytes(b"x")
    report = write_outputs(out, pred, baselines, meta={}, runtime={}, make_plots=False)
    assert not stale.exists() and (out / "report.json").exists()
    # without the training poses the oracle's numbers are missing, not made up
    assert all(e["nearest_train_median_position_m"] is None for e in report["scenes"])
    assert "Nearest training pose" not in (out / "report.md").read_text()
    assert not list(out.parent.glob(".*tmp*")) and not list(out.parent.glob(".*old*"))
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(MsaprError, match="non-empty folder"):
        write_outputs(foreign, pred, baselines, meta={}, runtime={}, make_plots=False)
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_scene_mismatch_names_the_unknown_scenes():
    with pytest.raises(MsaprError) as e:
        match_scenes([("sev", "chess"), ("sev", "stairs"), ("x", "y")], MODEL_SCENES, "ck.pt")
    msg = str(e.value)
    assert "sev/stairs" in msg and "x/y" in msg and "ck.pt" in msg and "--scene" in msg
    assert "sev/chess," not in msg.split("knows:")[0]
    np.testing.assert_array_equal(match_scenes(DATA_SCENES, MODEL_SCENES), [0, 2, 3])


def test_cli_prints_tables_and_file_locations(fake_report, capsys):
    from msapr.cli.eval_cmd import _print

    out, report, _ = fake_report
    _print(report, out)
    text = capsys.readouterr().out
    assert "Mean-pose baseline" in text and "Average" in text and "chess" in text
    assert str(out / "report.json") in text.replace("\n", "")


def test_cli_bad_checkpoint_is_a_clear_error(tmp_path):
    from msapr.cli.app import app
    from typer.testing import CliRunner

    (tmp_path / "pack").mkdir()
    bogus = tmp_path / "x.pt"
    bogus.write_bytes(b"not a checkpoint")
    r = CliRunner().invoke(app, ["eval", str(bogus), "--data", str(tmp_path / "pack"),
                                 "--out", str(tmp_path / "r")])
    assert isinstance(r.exception, MsaprError) and "x.pt" in str(r.exception)
    assert not (tmp_path / "r").exists()


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def trained(packed, tmp_path_factory):
    """A tiny model trained for one step on every scene of ``packed``: its last.pt."""
    from msapr.config.run import preset
    from msapr.config.structured import merge
    from msapr.train.loop import train

    cfg = merge(preset("tiny"), {
        "augment": {"crop": 32},
        "train": {"steps": 1, "batch_size": 4, "val_every": 0, "checkpoint_every": 1,
                  "device": "cpu"},
        "data": {"workers": 0}})
    return train(cfg, [packed], tmp_path_factory.mktemp("evalrun") / "run", progress=False)


@pytest.fixture(scope="module")
def e2e(trained, packed, tmp_path_factory):
    from msapr.evaluate.runner import EvalOptions, evaluate

    out = tmp_path_factory.mktemp("evalreport") / "report"
    report = evaluate(trained, [packed], out, EvalOptions(batch_size=5, device="cpu",
                                                           timing_images=2, workers=0))
    return out, report


@pytest.mark.slow
def test_e2e_report_lists_every_scene_of_the_data(e2e, packed):
    from msapr.manifests.io import read_manifests

    out, report = e2e
    test_rows = read_manifests(packed, splits=["test"])
    data_scenes = sorted(set(zip(test_rows["dataset"].to_pylist(),
                                 test_rows["scene"].to_pylist(), strict=True)))
    assert [(e["dataset"], e["scene"]) for e in report["scenes"]] == data_scenes
    on_disk = json.loads((out / "report.json").read_text())
    for e in on_disk["scenes"]:
        assert tuple(e) == SCENE_KEYS and e["n"] == 12
        assert e["median_position_m"] >= 0 and 0 <= e["median_orientation_deg"] <= 180
        assert e["baseline_n_train"] == 24
    assert on_disk["overall"]["n"] == test_rows.num_rows
    assert on_disk["checkpoint"]["step"] == 1
    rt = on_disk["runtime"]
    assert rt["n_timed_batch1"] == 2 and rt["ms_per_image_batch"] > 0
    assert rt["batch_size"] == 5

    t = pq.read_table(out / "predictions.parquet")
    assert sorted(t["key"].to_pylist()) == sorted(test_rows["key"].to_pylist())
    d = np.asarray(t["dataset"].to_pylist(), dtype=object)
    s = np.asarray(t["scene"].to_pylist(), dtype=object)
    for e in on_disk["scenes"]:
        m = (d == e["dataset"]) & (s == e["scene"])
        assert e["median_position_m"] == pytest.approx(
            float(np.median(column_array(t, "position_error_m")[m])), rel=1e-12)
        assert e["median_orientation_deg"] == pytest.approx(
            float(np.median(column_array(t, "orientation_error_deg")[m])), rel=1e-12)
    for rel in on_disk["files"]["plots"]:
        assert (out / rel).is_file()


@pytest.mark.slow
def test_e2e_subset_keeps_the_models_scene_index(e2e, trained, packed, tmp_path):
    from msapr.evaluate.runner import EvalOptions, evaluate

    full = e2e[1]
    one = evaluate(trained, [packed], tmp_path / "r", EvalOptions(
        scenes=["cambridge/Plaza01"], batch_size=7, device="cpu", timing_images=0, workers=0,
        make_plots=False))
    (entry,) = one["scenes"]
    same = next(e for e in full["scenes"] if e["scene"] == "Plaza01")
    assert entry["scene_id"] == same["scene_id"] == 3
    assert entry["median_position_m"] == pytest.approx(same["median_position_m"], rel=1e-5)
    assert entry["scene_accuracy"] == same["scene_accuracy"]


def test_e2e_checkpoint_of_other_scenes_is_a_clear_error(tiny_checkpoint, packed, tmp_path):
    from msapr.evaluate.runner import EvalOptions, evaluate

    path = tiny_checkpoint[0]
    with pytest.raises(MsaprError) as e:
        evaluate(path, [packed], tmp_path / "r", EvalOptions(device="cpu", workers=0))
    msg = str(e.value)
    assert "7scenes/room00" in msg and "cambridge/Plaza01" in msg and "synth/room_a" in msg
    assert not (tmp_path / "r").exists()
