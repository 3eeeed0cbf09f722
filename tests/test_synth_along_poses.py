"""msapr synth --trajectory: rendering along given poses, in every input format.

Each test writes a small pose file of its own (no dataset's labels are used), renders it at
a tiny size and reads the result back with msapr's readers: the poses read back must be
the poses read from the file (positions to the bit, rotations to float64 rounding, which
every reader's normalisation leaves), with the file's scenes, splits, sequences and frame
order, and the rendered world must hold every camera.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from msapr.config.errors import MsaprError
from msapr.geometry.pose import (
    c2w_matrix,
    matrix_to_quat,
    quat_c2w_from_w2c,
    quat_to_matrix,
)
from msapr.pipeline.sources import SourceOptions, load_source
from msapr.synth import plan_trajectory, write_plan
from msapr.synth.along_poses import MIN_EYE, read_trajectory
from msapr.synth.camera_paths import camera_rotations
from msapr.synth.scenes import FIT_CLEARANCE

SIZE = (32, 24)  # rendering is not what these tests check; small images keep them fast
ROT_TOL = 2e-15  # float64 rounding of the readers' quaternion normalisation


def _frame(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A random rigid frame (rotation, shift): the file's world is not the renderer's."""
    rng = np.random.default_rng(seed)
    return quat_to_matrix(rng.normal(size=4)), rng.uniform(-50, 50, 3)


def _walk(n: int, seed: int, span: float, frame_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` hand-held-like poses (centres (n, 3), c2w quaternions (n, 4)) in a frame whose
    up is z before the random rigid frame ``frame_seed`` is applied."""
    rng = np.random.default_rng(seed)
    xy = np.cumsum(rng.normal(0, span / np.sqrt(n) / 2, (n, 2)), axis=0)
    p = np.column_stack([xy, 1.6 + rng.normal(0, 0.1, n)])
    r = camera_rotations(np.array([0.0, 0.0, 1.0]), (0, 1), rng.uniform(-np.pi, np.pi, n),
                         np.deg2rad(rng.uniform(-20, 20, n)), np.deg2rad(rng.uniform(-4, 4, n)))
    rot, shift = _frame(frame_seed)
    return p @ rot.T + shift, matrix_to_quat(rot @ r)


# (scene, split, seq, frame names): unequal sequences, one frame name without padding
# ("img10" after "img9") so that the natural order is tested, a test split.
LAYOUT = [
    ("hall", "train", "seq-01", [f"frame-{i:06d}" for i in range(12)]),
    ("hall", "train", "seq-03", [f"frame-{i:06d}" for i in range(0, 10, 2)]),
    ("hall", "test", "seq-02", [f"frame-{i:06d}" for i in range(4)]),
    ("yard", "train", "seq-01", [f"frame-{i:06d}" for i in range(3)]),
    ("yard", "test", "seq-02", [f"frame-{i:06d}" for i in range(3)]),
]


def _rows(span: float = 3.0):
    """Rows ``(scene, split, seq, frame, centre, q_c2w)`` of LAYOUT with poses."""
    rows = []
    for k, (scene, split, seq, frames) in enumerate(LAYOUT):
        p, q = _walk(len(frames), k, span, frame_seed=0 if scene == "hall" else 1)
        rows += [(scene, split, seq, f, p[i], q[i]) for i, f in enumerate(frames)]
    return rows


def _num(v) -> str:
    return repr(float(v))


def write_reference_csv(folder: Path, rows, convention: str) -> Path:
    """The reference implementation's label CSV format (one file per scene and split)."""
    folder.mkdir(parents=True)
    for scene in sorted({r[0] for r in rows}):
        for split in ("train", "test"):
            with open(folder / f"labels_{scene}_{split}.csv", "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["scene", "split", "seq", "img_path", "t1", "t2", "t3",
                            "q1", "q2", "q3", "q4"])
                for sc, sp, seq, frame, p, q in rows:
                    if (sc, sp) == (scene, split):
                        qq = q if convention == "c2w" else q * [1, -1, -1, -1]
                        w.writerow([sc, sp, seq, f"{sc}/{seq}/{frame}.color.png",
                                    *map(_num, p), *map(_num, qq)])
    return folder


def write_7scenes_poses(root: Path, rows) -> Path:
    """7Scenes scene folders with split lists and pose files only (no images)."""
    for scene in sorted({r[0] for r in rows}):
        seqs = {split: sorted({r[2] for r in rows if r[0] == scene and r[1] == split})
                for split in ("train", "test")}
        (root / scene).mkdir(parents=True)
        for split, fname in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
            (root / scene / fname).write_text(
                "".join(f"sequence{int(s[4:])}\n" for s in seqs[split]))
        for sc, _, seq, frame, p, q in rows:
            if sc == scene:
                (root / scene / seq).mkdir(exist_ok=True)
                m = c2w_matrix(p, q)
                (root / scene / seq / f"{frame}.pose.txt").write_text(
                    "".join(" ".join(_num(v) for v in row) + "\n" for row in m))
    return root


def write_cambridge_lists(root: Path, rows) -> Path:
    """Cambridge scene folders with their two label files only (w2c quaternions)."""
    head = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    for scene in sorted({r[0] for r in rows}):
        (root / scene).mkdir(parents=True)
        for split in ("train", "test"):
            lines = [f"{seq.replace('-0', '')}/{frame}.png "
                     + " ".join(map(_num, (*p, *(q * [1, -1, -1, -1])))) + "\n"
                     for sc, sp, seq, frame, p, q in rows if (sc, sp) == (scene, split)]
            (root / scene / f"dataset_{split}.txt").write_text(head + "".join(lines))
    return root


def write_table(path: Path, rows) -> Path:
    """A generic table: own column names, xyzw quaternions of the world-to-camera rotation,
    the w2c translation for position, frames named img0..img10 (not zero-padded)."""
    cols = {k: [] for k in ("file", "scene", "split", "sequence", "tx", "ty", "tz",
                            "qx", "qy", "qz", "qw")}
    for sc, sp, seq, frame, p, q in rows:
        q_w2c = q * [1, -1, -1, -1]
        t = -quat_to_matrix(q_w2c) @ p
        name = f"img{int(frame.split('-')[1])}"
        for k, v in zip(cols, (f"{sc}/{seq}/{name}.jpg", sc, sp, seq, *t, *q_w2c[1:], q_w2c[0]),
                        strict=True):
            cols[k].append(v)
    if path.suffix == ".parquet":
        pq.write_table(pa.table(cols), path)
    else:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for i in range(len(cols["file"])):
                w.writerow([_num(cols[k][i]) if isinstance(cols[k][i], float) else cols[k][i]
                            for k in cols])
    return path


TABLE_OPTIONS = {"convention": "w2c", "position": "translation", "quat_order": "xyzw"}
CASES = {
    "csv-c2w": (lambda d, rows: write_reference_csv(d / "labels", rows, "c2w"),
                {"convention": "c2w"}, "7scenes"),
    "csv-w2c": (lambda d, rows: write_reference_csv(d / "labels", rows, "w2c"),
                {"convention": "w2c"}, "cambridge"),
    "7scenes": (lambda d, rows: write_7scenes_poses(d / "poses", rows), {}, "7scenes"),
    "cambridge": (lambda d, rows: write_cambridge_lists(d / "lists", rows), {}, "cambridge"),
    "table-csv": (lambda d, rows: write_table(d / "poses.csv", rows), TABLE_OPTIONS,
                  "cambridge"),
    "table-parquet": (lambda d, rows: write_table(d / "poses.parquet", rows), TABLE_OPTIONS,
                      "7scenes"),
}


def _by_sequence(records):
    """{(scene, split, seq): [(frame, position, orientation), ...]} in reading order."""
    out: dict = {}
    for r in records:
        out.setdefault((r.scene, r.split, r.seq), []).append(
            (r.frame, np.array(r.position), np.array(r.orientation)))
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_poses_in_are_poses_out_in_every_format(tmp_path, case):
    make, opts, layout = CASES[case]
    spec = make(tmp_path, _rows())
    options = SourceOptions(**opts)
    given = _by_sequence(read_trajectory(spec, options))
    plan = plan_trajectory(spec, layout=layout, options=options)
    out = write_plan(tmp_path / "out", plan, size=SIZE)
    back = load_source(str(out), SourceOptions(name="twin"))
    assert back.format == layout and not back.rejects
    got = _by_sequence(back.records)
    # Same scenes and, per scene and split, the same sequences of the same lengths.
    shape = lambda d: sorted((k[0], k[1], len(v)) for k, v in d.items())  # noqa: E731
    assert shape(got) == shape(given)
    for scene, split in {(k[0], k[1]) for k in given}:
        ins = [v for k, v in sorted(given.items()) if k[:2] == (scene, split)]
        outs = [v for k, v in sorted(got.items()) if k[:2] == (scene, split)]
        for a, b in zip(ins, outs, strict=True):
            # Frame order: the table's img10 comes after img9, not after img1.
            order = np.argsort([int("".join(c for c in f if c.isdigit())) for f, *_ in a],
                               kind="stable")
            a = [a[i] for i in order]
            for (_, p_in, q_in), (_, p_out, q_out) in zip(a, b, strict=True):
                assert np.array_equal(p_in, p_out)  # bit for bit
                np.testing.assert_allclose(q_out, q_in, rtol=0, atol=ROT_TOL)
    # The image of every pose is there.
    assert all(Path(r.path).is_file() for r in back.records)


def test_sequence_and_frame_numbers_kept_and_every_kth_pose(tmp_path):
    spec = write_reference_csv(tmp_path / "labels", _rows(), "c2w")
    plan = plan_trajectory(spec, layout="7scenes", every=2, options=SourceOptions(
        convention="c2w", scenes=["hall"]))
    (hall,) = plan.scenes
    seqs = {(s.split, s.folder): s.frames for s in hall.sequences}
    assert seqs == {
        ("train", "seq-01"): tuple(f"frame-{i:06d}" for i in range(0, 12, 2)),
        ("train", "seq-03"): ("frame-000000", "frame-000004", "frame-000008"),
        ("test", "seq-02"): ("frame-000000", "frame-000002"),
    }
    by_scene = plan_trajectory(spec, layout="7scenes", every={"hall": 2, "yard": 3},
                               options=SourceOptions(convention="c2w"))
    assert [[len(s.frames) for s in sc.sequences] for sc in by_scene.scenes] == [
        [6, 3, 2], [1, 1]]
    with pytest.raises(MsaprError, match="a step for each scene"):
        plan_trajectory(spec, layout="7scenes", every={"hall": 2},
                        options=SourceOptions(convention="c2w"))
    out = write_plan(tmp_path / "out", plan, size=SIZE)
    assert (out / "hall" / "TrainSplit.txt").read_text() == "sequence1\nsequence3\n"
    assert (out / "hall" / "TestSplit.txt").read_text() == "sequence2\n"


@pytest.mark.parametrize(("layout", "span"), [("7scenes", 3.0), ("cambridge", 120.0)])
def test_the_world_is_built_around_the_cameras(tmp_path, layout, span):
    """Cameras in any frame, a room or a street long: every camera stands inside the world,
    above its floor and clear of every box; the world's up is the cameras' up."""
    spec = write_reference_csv(tmp_path / "labels", _rows(span), "c2w")
    plan = plan_trajectory(spec, layout=layout, options=SourceOptions(convention="c2w"))
    kind = "indoor" if layout == "7scenes" else "outdoor"
    for sc in plan.scenes:
        rot, _ = _frame(0 if sc.name == "hall" else 1)
        world_up = sc.scene.up
        # The file's up (z before the random frame) maps onto the world's up.
        np.testing.assert_allclose(sc.to_render[:3, :3] @ rot[:, 2], world_up, atol=0.03)
        c2w = np.concatenate([s.c2w() for s in sc.sequences])
        cams = (sc.to_render @ c2w)[:, :3, 3]
        height = cams @ world_up
        assert height.min() >= MIN_EYE - 1e-9
        walk = sc.scene.walkable
        h0, h1 = walk.horizontal
        assert np.all(cams[:, h0] >= walk.lo[0]) and np.all(cams[:, h0] <= walk.hi[0])
        assert np.all(cams[:, h1] >= walk.lo[1]) and np.all(cams[:, h1] <= walk.hi[1])
        for q in sc.scene.quads:
            if q.material.kind in ("wall", "floor", "ceiling", "ground"):
                side = q.facing * (cams[:, q.axis] - q.coord)
                assert np.all(side > 0), f"{sc.name}: a camera behind a {q.material.kind}"
                continue
            gap = np.maximum(np.maximum(q.lo - cams, cams - q.hi), 0.0)
            assert np.linalg.norm(gap, axis=1).min() >= FIT_CLEARANCE[kind] - 1e-9


def test_cli_renders_a_trajectory_and_names_bad_options(tmp_path):
    from msapr.cli.app import app
    from typer.testing import CliRunner

    spec = write_reference_csv(tmp_path / "labels", _rows(), "c2w")
    run = lambda *a: CliRunner().invoke(app, ["synth", *map(str, a)])  # noqa: E731
    r = run(tmp_path / "o1", "--trajectory", spec, "--frames", "5")
    assert isinstance(r.exception, MsaprError) and "--frames" in str(r.exception)
    r = run(tmp_path / "o2", "--trajectory", spec)
    assert isinstance(r.exception, MsaprError) and "--convention" in str(r.exception)
    r = run(tmp_path / "o3", "--every", "2")
    assert isinstance(r.exception, MsaprError) and "--trajectory" in str(r.exception)
    r = run(tmp_path / "o4", "--trajectory", spec, "--convention", "c2w", "--every", "0")
    assert isinstance(r.exception, MsaprError) and "--every 0" in str(r.exception)
    for bad in ("o1", "o2", "o3", "o4"):
        assert not (tmp_path / bad).exists()
    r = run(tmp_path / "ok", "--trajectory", spec, "--convention", "c2w", "--scene", "yard",
            "--layout", "cambridge", "--size", "32x24", "--every", "2")
    assert r.exit_code == 0, r.output
    assert "wrote 4 images (1 scene, 2 sequences" in r.output
    assert sorted(p.name for p in (tmp_path / "ok").iterdir()) == ["yard"]


def test_look_alike_scenes_share_a_hue(tmp_path):
    from msapr.synth import plan_dataset

    def hues(look_alike):
        plan = plan_dataset(layout="cambridge", scenes=3, frames=1, look_alike=look_alike)
        return [sc.scene.quads[0].material.palette.mean(0) for sc in plan.scenes]

    apart, alike = hues(False), hues(True)
    spread = lambda cs: max(np.abs(a - b).max() for a in cs for b in cs)  # noqa: E731
    assert spread(alike) < spread(apart)


def test_unreadable_trajectories_are_named(tmp_path):
    with pytest.raises(MsaprError, match=r"--trajectory .*nowhere"):
        plan_trajectory(tmp_path / "nowhere", layout="7scenes")
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "images.txt").write_text("# empty COLMAP model\n")
    with pytest.raises(MsaprError, match="--trajectory"):
        plan_trajectory(tmp_path / "model", layout="7scenes")
    rows = _rows()
    bad = [(("a/b", *r[1:]) if r[0] == "yard" else r) for r in rows]
    spec = write_table(tmp_path / "bad.csv", bad)
    with pytest.raises(MsaprError, match="scene 'a/b' cannot name a folder"):
        plan_trajectory(spec, layout="7scenes", options=SourceOptions(**TABLE_OPTIONS))


def test_quaternions_convert_as_the_formats_say():
    # The helpers above write w2c as the conjugate; the readers agree with the geometry.
    q = matrix_to_quat(_frame(3)[0])
    np.testing.assert_allclose(quat_c2w_from_w2c(q * [1, -1, -1, -1]), q, atol=1e-15)
