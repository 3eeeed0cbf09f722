"""`msapr map`: a rendered capture (walks of frames, no poses; the truth kept aside) is mapped
with pycolmap, scaled, split and packed; bad captures and bad scale files are clear errors.

One small capture (one room, 3 training walks and 1 test walk of 12 frames at 320x240) is
mapped once per module and reused; the later runs into the same output reuse its features
and matches, as a rerun after a kill does."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("av")

from msapr.mapping.capture import CaptureError

FRAMES = 12
WALKS = ("walk-01", "walk-02", "walk-03", "walk-04")


def _options(**kw):
    """Map options for the tests: one COLMAP thread, so a run makes the same model each time."""
    from msapr.mapping.run import MapOptions, ScaleChoice
    from msapr.mapping.sfm import SfmSettings
    from msapr.mapping.split import SplitRule

    scale = kw.pop("scale")
    return MapOptions(split=kw.pop("split", SplitRule(test_walks=("walk-04",))),
                      scale=ScaleChoice(**scale), sfm=SfmSettings(threads=1), **kw)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from msapr.synth import write_dataset

    root = tmp_path_factory.mktemp("capture") / "cap"
    write_dataset(root, layout="capture", scenes=1, train_seqs=3, test_seqs=1, frames=FRAMES,
                  size=(320, 240), seed=0)
    return root


@pytest.fixture(scope="module")
def mapped(capture, tmp_path_factory):
    """The capture mapped with every frame's true position known (``--align-to``)."""
    from msapr.mapping.run import map_capture

    out = tmp_path_factory.mktemp("mapped") / "map"
    result = map_capture(capture / "room00", out,
                         _options(scale={"align_to": capture / "truth.csv"}), log=lambda m: None)
    return out, result


def _truth(capture):
    from msapr.mapping.truth import read_truth

    return {k: v for (s, k), v in read_truth(capture / "truth.csv").items() if s == "room00"}


def test_capture_layout_has_walks_and_no_poses(capture):
    scene = capture / "room00"
    assert sorted(p.name for p in scene.iterdir()) == list(WALKS)
    assert all(len(list((scene / w).glob("*.png"))) == FRAMES for w in WALKS)
    assert not list(scene.rglob("*.txt"))  # the truth is kept outside the scene
    assert len(_truth(capture)) == FRAMES * len(WALKS)


def test_map_registers_every_frame_close_to_the_truth(mapped, capture):
    from msapr.mapping.truth import compare_with_truth

    out, _ = mapped
    summary = json.loads((out / "msapr-map.json").read_text())["scenes"]["room00"]
    assert summary["registered"] == summary["frames"] == FRAMES * len(WALKS)
    assert summary["unregistered"] == {}
    assert summary["units"] == "m" and summary["alignment"]["inliers"] == FRAMES * len(WALKS)
    report = compare_with_truth(out, capture / "truth.csv")["room00"]
    assert report["centre_error_median_of_extent"] < 0.01
    assert report["rotation_error_median_deg"] < 1.0
    assert report["scale"] == pytest.approx(1.0, abs=0.02)  # aligned to metres
    # The splits follow the walks: walk-04 is the test walk.
    splits = summary["splits"]
    assert {n for n, s in splits.items() if s == "test"} == {
        n for n in splits if n.startswith("walk-04/")}
    assert (out / "room00" / "sparse" / "images.bin").is_file()
    assert len(list((out / "room00" / "images").rglob("*.png"))) == FRAMES * len(WALKS)


def test_coverage_is_the_distance_to_the_nearest_training_view(mapped):
    """Each test frame's nearest training pose (distance over the scene's position spread
    plus angle over its angle spread, as eval's oracle picks it), recomputed here."""
    from msapr.geometry.pose import orientation_error_deg
    from msapr.manifests.baseline import TrainingPoses
    from msapr.mapping.truth import mapped_poses

    out, result = mapped
    poses = mapped_poses(out / "room00")
    train = [k for k in sorted(poses) if not k.startswith("walk-04/")]
    test = [k for k in sorted(poses) if k.startswith("walk-04/")]
    tc, tq = (np.array([poses[k][i] for k in train]) for i in (0, 1))
    qc, qq = (np.array([poses[k][i] for k in test]) for i in (0, 1))
    sp, sq = TrainingPoses(train, tc, tq).spread()
    dp = np.linalg.norm(qc[:, None] - tc[None], axis=2)
    dq = orientation_error_deg(qq[:, None], tq[None])
    best = (dp / sp + dq / sq).argmin(1)
    metres, degrees = dp[np.arange(len(test)), best], dq[np.arange(len(test)), best]
    (cov,) = result.scenes[0].coverage
    assert cov.seq == "walk-04" and cov.frames == FRAMES
    assert cov.median_m == pytest.approx(np.median(metres), rel=1e-4)
    assert cov.max_m == pytest.approx(metres.max(), rel=1e-4)
    assert cov.median_deg == pytest.approx(np.median(degrees), rel=1e-4)
    assert cov.p90_deg == pytest.approx(np.percentile(degrees, 90), rel=1e-4)
    assert metres.min() >= dp.min(1).min()  # never nearer than the nearest centre


def test_the_map_packs_as_a_dataset_with_its_scale_recorded(mapped, tmp_path):
    from collections import Counter

    from msapr.manifests.coverage import pack_coverage
    from msapr.manifests.io import position_units, read_manifests, read_source
    from msapr.pipeline.pack import PackOptions, pack

    out, _ = mapped
    packed = tmp_path / "pack"
    pack(packed, [str(out)], PackOptions(workers=0))
    rows = read_manifests(packed).to_pylist()
    assert Counter(r["split"] for r in rows) == {"train": 3 * FRAMES, "test": FRAMES}
    assert {r["seq"] for r in rows} == set(WALKS)
    (dataset,) = {r["dataset"] for r in rows}
    source = read_source(packed, dataset)
    assert source["format"] == "map" and source["capture"]["units"] == "m"
    assert position_units(packed, dataset) == "m"
    (cov,) = pack_coverage(packed)
    assert cov.seq == "walk-04" and cov.frames == FRAMES


def test_one_known_distance_gives_metres_and_gravity_up(mapped, capture, tmp_path):
    from msapr.geometry.pose import quat_to_matrix
    from msapr.mapping.run import map_capture
    from msapr.mapping.truth import mapped_poses

    truth = _truth(capture)
    a, b = "walk-01/000000", "walk-03/000011"
    metres = float(np.linalg.norm(truth[a][0] - truth[b][0]))
    distances = tmp_path / "d.csv"
    distances.write_text(f"image_a,image_b,distance_m\n{a}.png,{b}.png,{metres:.4f}\n")
    out, _ = mapped
    map_capture(capture / "room00", out, _options(scale={"scale_from": distances}),
                log=lambda m: None)
    poses = mapped_poses(out / "room00")
    # Another pair's distance, in metres within 2%.
    c, d = "walk-02/000005", "walk-04/000007"
    want = np.linalg.norm(truth[c][0] - truth[d][0])
    assert np.linalg.norm(poses[c][0] - poses[d][0]) == pytest.approx(want, rel=0.02)
    # The cameras are held upright: their mean up axis (-y) is the world's +z.
    up = -quat_to_matrix(np.array([q for _, q in poses.values()]))[:, :, 1].mean(0)
    assert up[2] / np.linalg.norm(up) > 0.99
    summary = json.loads((out / "msapr-map.json").read_text())["scenes"]["room00"]
    assert summary["scale_source"] == "1 known distance"


def test_without_a_scale_every_report_says_sfm_units(mapped, capture, tmp_path):
    from msapr.cli.app import app
    from msapr.evaluate.report import fmt_pose
    from msapr.mapping.run import map_capture
    from typer.testing import CliRunner

    out, _ = mapped
    result = map_capture(capture / "room00", out, _options(scale={"units": "sfm"}),
                         log=lambda m: None)
    assert result.scenes[0].summary["units"] == "sfm"
    r = CliRunner().invoke(app, ["pack", str(out), "--out", str(tmp_path / "pack")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["inspect", str(tmp_path / "pack"), "--coverage"])
    assert r.exit_code == 0, r.output
    assert "positions in SfM units" in r.output and "scale from room00: none" in r.output
    assert "walk-04" in r.output and " SfM" in r.output.split("test sequences")[1]
    assert fmt_pose(0.5, 3.0, "sfm") == "0.5 SfM/3.00°"
    assert fmt_pose(0.5, 3.0) == "0.50m/3.00°"


def test_a_rerun_after_a_kill_finishes_the_map(mapped, capture):
    """A run killed after the frames were prepared (a walk left unfinished, no output yet)
    is finished by the same command; the finished walks' frames are not written again."""
    from msapr.mapping.run import map_capture

    out, _ = mapped
    work = out / "work" / "room00" / "images"
    kept = (work / "walk-01" / "000003.png").stat().st_mtime_ns
    shutil.rmtree(out / "room00")
    (out / "msapr-map.json").unlink()
    (work / "walk-02" / ".done.json").unlink()
    (work / "walk-02" / "000004.png").unlink()
    result = map_capture(capture / "room00", out,
                         _options(scale={"align_to": capture / "truth.csv"}), log=lambda m: None)
    assert result.scenes[0].summary["registered"] == FRAMES * len(WALKS)
    assert (work / "walk-01" / "000003.png").stat().st_mtime_ns == kept
    assert (work / "walk-02" / "000004.png").is_file()
    assert json.loads((out / "msapr-map.json").read_text())["scenes"]["room00"]


def test_merge_places_the_models_matching_could_not_join(capture, tmp_path):
    """With no pairs across walks, the walks map apart; --merge places the models of 5 frames
    or more by their known positions, and the scene packs as one."""
    from msapr.mapping.run import MapOptions, ScaleChoice, map_capture
    from msapr.mapping.sfm import SfmSettings
    from msapr.mapping.split import SplitRule
    from msapr.mapping.truth import compare_with_truth
    from msapr.pipeline.sources import SourceOptions, load_source

    def run(out, merge):  # one thread: COLMAP then makes the same models on every run
        options = MapOptions(split=SplitRule(test_walks=("walk-04",)),
                             scale=ScaleChoice(align_to=capture / "truth.csv"),
                             sfm=SfmSettings(threads=1, cross_pairs=0), merge=merge)
        return map_capture(capture / "room00", out, options, log=lambda m: None).scenes[0]

    alone = run(tmp_path / "alone", merge=False).summary
    assert alone["registered"] < FRAMES * len(WALKS) and alone["other_models"]
    merged = run(tmp_path / "merged", merge=True).summary
    placed = [m["frames"] for m in merged["merged_models"]]
    assert placed and all(n >= 5 for n in placed)
    assert merged["registered"] - sum(placed) >= max(placed)  # the largest model, kept first
    assert len(merged["unregistered"]) == FRAMES * len(WALKS) - merged["registered"]
    report = compare_with_truth(tmp_path / "merged", capture / "truth.csv")["room00"]
    assert report["registered"] == merged["registered"]  # no frame in two models
    assert report["centre_error_median_of_extent"] < 0.02
    records = load_source(str(tmp_path / "merged"), SourceOptions()).records
    assert len(records) == merged["registered"]
    assert sum(r.split == "test" for r in records) == sum(
        s == "test" for s in merged["splits"].values())
    with pytest.raises(CaptureError, match="--align-to"):
        MapOptions(split=SplitRule(test_walks=("walk-04",)),
                   scale=ScaleChoice(units="sfm"), merge=True)


def test_videos_are_sampled_to_their_sharpest_frames(tmp_path):
    from msapr.mapping.capture import read_scene
    from msapr.mapping.frames import FrameSampling, prepare_scene
    from msapr.synth import write_dataset

    root = write_dataset(tmp_path / "cap", layout="capture", scenes=1, train_seqs=1,
                         test_seqs=1, frames=20, size=(160, 120), video=True)
    scene = read_scene(root / "room00")
    assert [(w.name, w.kind) for w in scene.walks] == [("walk-01", "video"),
                                                        ("walk-02", "video")]
    # 20 frames at 10 per second, 2 kept per second: 4 windows of 5 frames.
    prepared = prepare_scene(scene, tmp_path / "images", FrameSampling(fps=2.0), lambda m: None)
    names = [f.name for f in prepared.frames]
    assert len(names) == 8 and all(n.endswith(".jpg") for n in names)
    indices = [int(n.split("/")[1][:6]) for n in names if n.startswith("walk-01/")]
    assert [i // 5 for i in indices] == [0, 1, 2, 3]  # one frame from each window
    every = prepare_scene(scene, tmp_path / "every", FrameSampling(every=10), lambda m: None)
    assert len(every.frames) == 4


# ------------------------------------------------------------------------------ bad input


def _scene(tmp_path, walks):
    """A capture scene folder with ``walks``: name -> number of small PNG frames (or bytes for
    a file walk)."""
    from PIL import Image

    scene = tmp_path / "scene"
    for name, what in walks.items():
        if isinstance(what, bytes):
            (scene / name).parent.mkdir(parents=True, exist_ok=True)
            (scene / name).write_bytes(what)
            continue
        (scene / name).mkdir(parents=True)
        for i in range(what):
            Image.new("RGB", (32, 24), (i * 20 % 255, 80, 120)).save(
                scene / name / f"{i:06d}.png")
    return scene


def test_an_empty_walk_is_named(tmp_path):
    from msapr.mapping.capture import read_scene

    scene = _scene(tmp_path, {"walk-01": 4, "walk-02": 0})
    with pytest.raises(CaptureError, match="walk-02"):
        read_scene(scene)


def test_an_undecodable_video_is_named(tmp_path):
    from msapr.mapping.capture import read_scene
    from msapr.mapping.frames import FrameSampling, prepare_scene

    scene = _scene(tmp_path, {"walk-01": 4, "walk-02.mp4": b"not a video at all"})
    with pytest.raises(CaptureError, match=r"walk-02.mp4"):
        prepare_scene(read_scene(scene), tmp_path / "images", FrameSampling(), lambda m: None)


def test_too_few_frames_is_a_clear_error(tmp_path):
    from msapr.mapping.run import map_capture

    scene = _scene(tmp_path, {"walk-01": 1, "walk-02": 1})
    with pytest.raises(CaptureError, match="usable frames"):
        map_capture(scene, tmp_path / "out", _options(scale={"units": "sfm"}),
                    log=lambda m: None)


def test_split_and_scale_must_be_chosen(tmp_path):
    from msapr.mapping.run import ScaleChoice
    from msapr.mapping.split import SplitRule

    with pytest.raises(CaptureError, match="--test-walk"):
        SplitRule()
    with pytest.raises(CaptureError, match="--allow-interleaved"):
        SplitRule(test_frames_every=5)
    with pytest.raises(CaptureError, match="--scale-from"):
        ScaleChoice()
    with pytest.raises(CaptureError, match="--scale-from"):
        ScaleChoice(scale_from=tmp_path / "a.csv", units="sfm")


def test_the_command_names_the_missing_choice(tmp_path):
    from msapr.cli.app import app
    from typer.testing import CliRunner

    scene = _scene(tmp_path, {"walk-01": 3, "walk-02": 3})
    r = CliRunner().invoke(app, ["map", str(scene), "--out", str(tmp_path / "o"),
                                 "--units", "sfm"])
    assert isinstance(r.exception, CaptureError) and "--test-walk" in str(r.exception)
    r = CliRunner().invoke(app, ["map", str(scene), "--out", str(tmp_path / "o"),
                                 "--test-walk", "walk-02"])
    assert isinstance(r.exception, CaptureError) and "--scale-from" in str(r.exception)
    assert not (tmp_path / "o").exists()


def test_a_test_walk_that_is_not_there_is_named(tmp_path):
    from msapr.mapping.capture import read_scene
    from msapr.mapping.split import SplitRule

    scene = read_scene(_scene(tmp_path, {"walk-01": 3, "walk-02": 3}))
    with pytest.raises(CaptureError, match="walk-09"):
        SplitRule(test_walks=("walk-09",)).walk_splits(scene)
    assert SplitRule(test_every=2).walk_splits(scene) == {"walk-01": "train",
                                                          "walk-02": "test"}
    rule = SplitRule(test_frames_every=3, allow_interleaved=True)
    assert [rule.frame_split("mixed", i) for i in range(4)] == ["test", "train", "train",
                                                                 "test"]


def test_the_output_may_not_be_inside_the_capture(tmp_path):
    from msapr.mapping.run import map_capture

    scene = _scene(tmp_path, {"walk-01": 3, "walk-02": 3})
    with pytest.raises(CaptureError, match="inside the capture"):
        map_capture(scene, scene / "out", _options(scale={"units": "sfm"}))


# ------------------------------------------------------------------ scale and alignment


def _walk_poses(n=20, seed=0):
    """Camera centres along a loop and upright orientations (c2w quaternions)."""
    from msapr.geometry.pose import matrix_to_quat

    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    centres = np.stack([2 * np.cos(t), np.sin(t), 0.1 * rng.standard_normal(n)], 1)
    rots = []
    for a in t:  # camera z forward horizontal, y down = world -z
        z = np.array([-np.sin(a), np.cos(a), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        rots.append(np.stack([np.cross(y, z), y, z], 1))
    return [f"walk-01/{i:06d}.png" for i in range(n)], centres, matrix_to_quat(np.array(rots))


def test_contradicting_distances_are_named():
    from msapr.mapping.align import Distance, scale_from_distances

    names, centres, q = _walk_poses()
    d01 = float(np.linalg.norm(centres[0] - centres[5]))
    d23 = float(np.linalg.norm(centres[2] - centres[9]))
    rows = [Distance(None, names[0], names[5], 3 * d01, "d.csv:2"),
            Distance(None, names[2], names[9], 3 * d23, "d.csv:3"),
            Distance(None, names[1], names[7], 0.5, "d.csv:4")]
    with pytest.raises(CaptureError, match=r"d.csv:4"):
        scale_from_distances(names, centres, q, rows, "s", {})
    fit = scale_from_distances(names, centres, q, rows[:2], "s", {})
    assert fit.transform.scale == pytest.approx(3.0)


def test_an_unknown_or_unregistered_frame_in_a_scale_file_is_named():
    from msapr.mapping.align import Distance, scale_from_distances

    names, centres, q = _walk_poses()
    rows = [Distance(None, "walk-01/000000.png", "walk-07/000001.png", 1.0, "d.csv:2")]
    with pytest.raises(CaptureError, match=r"d.csv:2.*walk-07/000001.png"):
        scale_from_distances(names, centres, q, rows, "s", {})
    with pytest.raises(CaptureError, match=r"not registered.*blur"):
        scale_from_distances(names, centres, q, rows, "s", {"walk-07/000001": "blur"})


def test_alignment_leaves_out_wrong_known_positions_and_refuses_contradictions():
    from msapr.geometry.similarity import Similarity, rotation_to_z_up
    from msapr.mapping.align import KnownPosition, align_to_known

    names, centres, _ = _walk_poses()
    turn = rotation_to_z_up(np.array([0.2, -0.4, 1.0]), np.array([0.3, 1.0, 0.0]))
    truth = Similarity(2.5, turn, np.array([1.0, -2.0, 0.5]))
    known = [KnownPosition(None, n, tuple(p), f"k.csv:{i + 2}")
             for i, (n, p) in enumerate(zip(names, truth.points(centres), strict=True))]
    known[3] = KnownPosition(None, names[3], (40.0, 0.0, 0.0), "k.csv:5")
    fit = align_to_known(names, centres, known, "s", {}, max_error=0.1)
    assert fit.details["outliers"] == ["k.csv:5"]
    assert fit.transform.scale == pytest.approx(2.5, rel=1e-6)
    rng = np.random.default_rng(1)
    scrambled = [KnownPosition(None, k.image, tuple(rng.uniform(-9, 9, 3)), k.where)
                 for k in known]
    with pytest.raises(CaptureError, match="contradict"):
        align_to_known(names, centres, scrambled, "s", {}, max_error=0.1)
    with pytest.raises(CaptureError, match="at least 3"):
        align_to_known(names, centres, known[:2], "s", {}, max_error=0.1)
    # A position for a video frame that sampling did not keep is left out and counted.
    extra = [*known, KnownPosition(None, "walk-01/000999.jpg", (0.0, 0.0, 0.0), "k.csv:99")]
    fit = align_to_known(names, centres, extra, "s", {}, 0.1, frozenset({"walk-01"}))
    assert fit.details["not_sampled"] == 1
    with pytest.raises(CaptureError, match=r"k.csv:99.*not a frame"):  # photos: a typo
        align_to_known(names, centres, extra, "s", {}, 0.1, frozenset({"walk-02"}))


def test_similarity_fit_recovers_a_known_transform():
    from msapr.geometry.similarity import Similarity, fit_similarity, rotation_to_z_up

    rng = np.random.default_rng(0)
    src = rng.standard_normal((30, 3))
    rot = rotation_to_z_up(np.array([0.3, -0.2, 0.9]), np.array([1.0, 0.5, 0.0]))
    t = Similarity(0.7, rot, np.array([3.0, 1.0, -2.0]))
    fit = fit_similarity(src, t.points(src))
    assert fit.scale == pytest.approx(0.7)
    np.testing.assert_allclose(fit.rotation, rot, atol=1e-9)
    np.testing.assert_allclose(fit.points(src), t.points(src), atol=1e-9)
    np.testing.assert_allclose(rot @ (np.array([0.3, -0.2, 0.9]) / np.linalg.norm(
        [0.3, -0.2, 0.9])), [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError, match="one line"):
        fit_similarity(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 0, 0]))


def test_frame_pairs_cover_each_walk_and_join_the_walks():
    from msapr.mapping.pairs import frame_pairs

    walks = {w: [f"{w}/{i:06d}.png" for i in range(10)] for w in ("a", "b", "c")}
    pairs, stride = frame_pairs(walks, overlap=2, cross_pairs=10_000)
    assert stride == 1
    within = {p for p in pairs if p[0].split("/")[0] == p[1].split("/")[0]}
    assert len(within) == 3 * (9 + 8)  # each frame with its next two
    assert len(pairs) - len(within) == 3 * 100  # every pair across walks
    few, stride = frame_pairs(walks, overlap=2, cross_pairs=40)
    assert stride > 1 and len(few) - len(within) <= 40
    assert {p[0].split("/")[0] + p[1].split("/")[0] for p in few} >= {"ab", "ac", "bc"}
    none, stride = frame_pairs(walks, overlap=2, cross_pairs=0)
    assert stride == 0 and set(none) == within
