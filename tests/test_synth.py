"""msapr synth: layouts exactly as the datasets' own formats, exact poses, exact rendering.

The readers here are written from the public format descriptions only (docs/reference.md
"Dataset formats"), independently of msapr's own readers and writers.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import SYNTH_SIZE, SYNTH_SMALL
from msapr.config.errors import MsaprError
from msapr.synth import (
    Camera,
    Renderer,
    build_scene,
    plan_dataset,
    write_dataset,
)
from PIL import Image

# ----------------------------------------------------------------------------- tiny readers


def read_7scenes(root: Path) -> dict:
    """{scene: {"train": [k...], "test": [k...], "frames": {(seq, stem): 4x4}}} from disk."""
    out = {}
    for scene in sorted(p for p in root.iterdir() if p.is_dir()):
        entry = {"frames": {}}
        for split, fname in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
            lines = (scene / fname).read_text().split()
            assert all(re.fullmatch(r"sequence\d+", s) for s in lines), lines
            entry[split] = [int(s[len("sequence") :]) for s in lines]
        for seq in sorted(scene.glob("seq-*")):
            for pose in sorted(seq.glob("frame-*.pose.txt")):
                m = np.array(
                    [[float(v) for v in line.split()] for line in pose.read_text().splitlines()]
                )
                entry["frames"][seq.name, pose.name[: -len(".pose.txt")]] = m
        out[scene.name] = entry
    return out


def read_cambridge(root: Path) -> dict:
    """{scene: {split: [(image, centre (3,), q_w2c (4,) w-first)]}} from the label files."""
    out = {}
    for scene in sorted(p for p in root.iterdir() if p.is_dir()):
        out[scene.name] = {}
        for split in ("train", "test"):
            lines = (scene / f"dataset_{split}.txt").read_text().split("\n")
            assert lines[:3] == [
                "Visual Landmark Dataset V1",
                "ImageFile, Camera Position [X Y Z W P Q R]",
                "",
            ]
            rows = []
            for line in lines[3:]:
                if not line:
                    continue
                name, *vals = line.split(" ")
                assert len(vals) == 7, line
                v = np.array([float(x) for x in vals])
                rows.append((name, v[:3], v[3:]))
            out[scene.name][split] = rows
    return out


def quat_to_rot(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z): the textbook formula."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def files(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ----------------------------------------------------------------------------- layouts


def test_7scenes_layout_is_exactly_the_native_one(synth_7scenes):
    root = synth_7scenes
    assert sorted(p.name for p in root.iterdir()) == ["room00", "room01"]
    n = SYNTH_SMALL["frames"]
    for scene in root.iterdir():
        assert (scene / "TrainSplit.txt").read_text() == "sequence1\nsequence2\n"
        assert (scene / "TestSplit.txt").read_text() == "sequence3\n"
        expected = {"TrainSplit.txt", "TestSplit.txt"}
        for k in (1, 2, 3):
            for f in range(n):
                expected |= {
                    f"seq-{k:02d}/frame-{f:06d}.color.png",
                    f"seq-{k:02d}/frame-{f:06d}.pose.txt",
                }
        assert {str(p.relative_to(scene)) for p in scene.rglob("*") if p.is_file()} == expected
        img = Image.open(scene / "seq-01" / "frame-000000.color.png")
        assert (img.format, img.mode, img.size) == ("PNG", "RGB", SYNTH_SIZE)
        rows = (scene / "seq-01" / "frame-000000.pose.txt").read_text().splitlines()
        assert len(rows) == 4 and all(len(r.split()) == 4 for r in rows)
        assert [float(v) for v in rows[3].split()] == [0, 0, 0, 1]


def test_cambridge_layout_is_exactly_the_native_one(synth_cambridge):
    root = synth_cambridge
    assert sorted(p.name for p in root.iterdir()) == ["Plaza00", "Plaza01"]
    n = SYNTH_SMALL["frames"]
    line_re = re.compile(r"seq\d+/frame\d{5}\.png( -?\d\.\d+e[+-]\d+){7}")
    for scene in root.iterdir():
        listed = {}
        for split in ("train", "test"):
            text = (scene / f"dataset_{split}.txt").read_text()
            head, _, body = text.partition("\n\n")
            assert head == "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]"
            assert text.endswith("\n")
            for line in body.splitlines():
                assert line_re.fullmatch(line), line
                listed[line.split(" ")[0]] = split
        expected = {
            f"seq{k}/frame{f + 1:05d}.png": "train" if k <= 2 else "test"
            for k in (1, 2, 3)
            for f in range(n)
        }
        assert listed == expected
        on_disk = {str(p.relative_to(scene)) for p in scene.rglob("*.png")}
        assert on_disk == set(expected)
        img = Image.open(scene / "seq3" / "frame00001.png")
        assert (img.format, img.mode, img.size) == ("PNG", "RGB", SYNTH_SIZE)


# ----------------------------------------------------------------------------- poses


def test_7scenes_pose_files_hold_the_exact_render_poses(synth_7scenes, synth_7scenes_plan):
    data = read_7scenes(synth_7scenes)
    for sc in synth_7scenes_plan.scenes:
        assert data[sc.name]["train"] == [1, 2] and data[sc.name]["test"] == [3]
        for seq in sc.sequences:
            for stem, m in zip(seq.frames, seq.c2w(), strict=True):
                read = data[sc.name]["frames"][seq.folder, stem]
                assert np.array_equal(read, m)  # bit for bit: 17 significant digits
                # ... and it is camera-to-world: the translation is the camera centre.
                assert np.allclose(read[:3, 3], seq.position[seq.frames.index(stem)])
                assert np.allclose(
                    read[:3, :3], quat_to_rot(seq.orientation[seq.frames.index(stem)])
                )


def test_cambridge_label_files_hold_centre_and_world_to_camera_quaternion(
    synth_cambridge, synth_cambridge_plan
):
    data = read_cambridge(synth_cambridge)
    for sc in synth_cambridge_plan.scenes:
        rows = {name: (c, q) for split in ("train", "test") for name, c, q in data[sc.name][split]}
        for seq in sc.sequences:
            for i, stem in enumerate(seq.frames):
                centre, q_w2c = rows[f"{seq.folder}/{stem}.png"]
                assert np.array_equal(centre, seq.position[i])
                r_c2w = quat_to_rot(seq.orientation[i])
                assert np.allclose(quat_to_rot(q_w2c), r_c2w.T, atol=1e-12)
                assert abs(np.linalg.norm(q_w2c) - 1) < 1e-12


def test_worlds_follow_each_datasets_up_axis(synth_7scenes_plan, synth_cambridge_plan):
    # 7Scenes: y points down, so the camera's y axis (down in the image) is close to world +y.
    # Cambridge: z is up, so the camera's y axis is close to world -z.
    for plan, down in ((synth_7scenes_plan, [0, 1, 0]), (synth_cambridge_plan, [0, 0, -1])):
        for sc in plan.scenes:
            for seq in sc.sequences:
                cam_y = seq.c2w()[:, :3, 1]
                assert (cam_y @ np.array(down) > np.cos(np.deg2rad(25))).all()


def test_trajectories_cover_the_space_at_standing_height():
    plan = plan_dataset(layout="7scenes", scenes=2, train_seqs=3, test_seqs=1, frames=200, seed=3)
    for sc in plan.scenes:
        walk = sc.scene.walkable
        up = sc.scene.up
        train = np.concatenate([s.position for s in sc.sequences if s.split == "train"])
        # Together the training paths visit most of the floor (cells of a 6x6 grid).
        lo, hi = np.array(walk.lo), np.array(walk.hi)
        cell = np.floor((train[:, list(walk.horizontal)] - lo) / (hi - lo) * 6).clip(0, 5)
        assert len(np.unique(cell[:, 0] * 6 + cell[:, 1])) >= 0.75 * 36
        for seq in sc.sequences:
            r = seq.c2w()[:, :3, :3]
            pitch = np.degrees(np.arcsin(r[:, :, 2] @ up))  # forward axis above the horizon
            tilt = np.degrees(np.arcsin(r[:, :, 0] @ up))  # right axis off the horizon: roll
            assert np.abs(pitch).max() <= 20 and np.abs(tilt).max() <= 5
            assert np.abs(pitch).max() > 10  # it does look up and down
            fwd = r[:, :, 2]
            heading = np.arctan2(fwd[:, walk.horizontal[1]], fwd[:, walk.horizontal[0]])
            assert len(np.unique(np.floor((heading + np.pi) / (np.pi / 4)))) == 8  # all round
            eye = seq.position @ up  # height above the floor (the plane through 0)
            assert ((eye >= 1.4) & (eye <= 1.8)).all()
            floor = seq.position[:, list(walk.horizontal)]
            lo, hi = np.array(walk.lo), np.array(walk.hi)
            assert ((floor >= lo - 1e-9) & (floor <= hi + 1e-9)).all()
            assert (np.ptp(floor, axis=0) > 0.7 * (hi - lo)).all()  # from side to side
            # Smooth: consecutive frames of a 200-frame path are close.
            assert np.linalg.norm(np.diff(seq.position, axis=0), axis=1).max() < 0.25
            if seq.split == "test":  # test positions have training positions nearby
                d = np.linalg.norm(seq.position[:, None, [0, 2]] - train[None, :, [0, 2]], axis=-1)
                assert np.median(d.min(axis=1)) < 0.3


# ----------------------------------------------------------------------------- rendering


def brute_force_trace(scene, origin, dirs):
    """Nearest quad hit per ray, one quad at a time: (t, quad index or -1)."""
    best_t = np.full(len(dirs), np.inf)
    best_q = np.full(len(dirs), -1)
    for k, q in enumerate(scene.quads):
        if q.facing * (origin[q.axis] - q.coord) <= 0:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (q.coord - origin[q.axis]) / dirs[:, q.axis]
        p = origin + t[:, None] * dirs
        inside = t > 0
        for a in range(3):
            if a != q.axis:
                inside &= (p[:, a] >= q.lo[a]) & (p[:, a] <= q.hi[a])
        better = inside & (t < best_t)
        best_t[better], best_q[better] = t[better], k
    return best_t, best_q


@pytest.mark.parametrize("kind", ["indoor", "outdoor"])
def test_every_pixel_shows_the_surface_its_ray_hits_first(kind):
    scene = build_scene(kind, 5, 1)
    plan = plan_dataset(
        layout="7scenes" if kind == "indoor" else "cambridge",
        scenes=2,
        train_seqs=1,
        test_seqs=0,
        frames=4,
        seed=5,
    )
    camera = Camera.for_size(48, 36)
    renderer = Renderer(scene, camera)
    for c2w in plan.scenes[1].sequences[0].c2w():
        img = renderer.render(c2w).reshape(-1, 3).astype(int)
        cols, rows = np.meshgrid(np.arange(48), np.arange(36))
        pix = np.stack([cols.ravel(), rows.ravel(), np.ones(cols.size)], -1)
        dirs = pix @ np.linalg.inv(camera.matrix).T @ c2w[:3, :3].T
        t, q = brute_force_trace(scene, c2w[:3, 3], dirs)
        hit = q >= 0
        expected = np.zeros((len(q), 3))
        expected[hit] = renderer.surface_colour(q[hit], c2w[:3, 3] + t[hit, None] * dirs[hit])
        expected[~hit] = renderer.sky_colour(dirs[~hit])
        expected = np.clip(np.round(expected * 255), 0, 255)
        close = np.abs(img - expected).max(axis=1) <= 2
        assert close.mean() > 0.99, close.mean()  # a few edge pixels may round either way


def look_at(centre, target, down):
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(z, x), z], -1)
    m[:3, 3] = centre
    return m


def test_pixel_at_a_points_projection_shows_that_points_texture():
    scene = build_scene("indoor", 0, 0)
    camera = Camera.for_size(41, 31)  # odd: the principal point is a pixel centre
    renderer = Renderer(scene, camera)
    walls = [i for i, q in enumerate(scene.quads) if q.material.kind == "wall"]
    centre = np.array([0.0, -1.6, 0.0])
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(200):
        k = walls[rng.integers(len(walls))]
        q = scene.quads[k]
        point = rng.uniform(q.lo, q.hi)
        point[1] = rng.uniform(-2.2, -0.3)
        point[q.axis] = q.coord
        # Skip points hidden behind furniture (the test's own segment check).
        d = point - centre
        _, hit = brute_force_trace(scene, centre, d[None])
        if hit[0] != k:
            continue
        c2w = look_at(centre, point, np.array([0.0, 1.0, 0.0]))
        # Project with the public intrinsics, independently of the renderer.
        x_cam = c2w[:3, :3].T @ (point - centre)
        u, v, _ = camera.matrix @ (x_cam / x_cam[2])
        col, row = round(u), round(v)
        assert abs(u - col) < 1e-6 and abs(v - row) < 1e-6 and (col, row) == (20, 15)
        img = renderer.render(c2w)
        colour = np.round(renderer.surface_colour(np.array([k]), point[None])[0] * 255)
        assert np.abs(img[row, col].astype(int) - colour).max() <= 1
        checked += 1
        if checked == 5:
            break
    assert checked == 5


# ----------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("layout", ["7scenes", "cambridge"])
def test_same_seed_same_bytes_other_seed_other_images(tmp_path, layout):
    args = dict(layout=layout, scenes=1, train_seqs=1, test_seqs=1, frames=3, size=(32, 24))
    a = files(write_dataset(tmp_path / "a", seed=4, **args))
    b = files(write_dataset(tmp_path / "b", seed=4, **args))
    c = files(write_dataset(tmp_path / "c", seed=5, **args))
    assert a == b
    assert a.keys() == c.keys()
    assert all(a[k] != c[k] for k in a if k.endswith(".png") or "pose" in k or "dataset_" in k)


@pytest.mark.parametrize("layout", ["7scenes", "cambridge"])
def test_scenes_of_a_dataset_look_different_from_the_same_pose(layout):
    plan = plan_dataset(layout=layout, scenes=3, train_seqs=1, test_seqs=0, frames=6, seed=0)
    camera = Camera.for_size(32, 24)
    renderers = [Renderer(sc.scene, camera) for sc in plan.scenes]
    poses = plan.scenes[0].sequences[0].c2w()
    for m in poses:
        imgs = [r.render(m).astype(float) for r in renderers]
        for i in range(3):
            for j in range(i):
                assert np.abs(imgs[i] - imgs[j]).mean() > 15
    # ... and their worlds differ in shape too.
    sizes = {tuple(np.round(sc.scene.quads[0].hi - sc.scene.quads[0].lo, 6)) for sc in plan.scenes}
    assert len(sizes) == 3


@pytest.fixture(scope="module")
def indoor_views():
    """One room: 4 training sequences and 1 test sequence of 80 frames, rendered at 32x24."""
    plan = plan_dataset(layout="7scenes", scenes=1, train_seqs=4, test_seqs=1, frames=80, seed=1)
    sc = plan.scenes[0]
    renderer = Renderer(sc.scene, Camera.for_size(32, 24))
    out = {}
    for split in ("train", "test"):
        seqs = [s for s in sc.sequences if s.split == split]
        pos = np.concatenate([s.position for s in seqs])
        q = np.concatenate([s.orientation for s in seqs])
        img = np.stack([renderer.render(m).ravel() for s in seqs for m in s.c2w()]).astype(
            np.float32
        )
        out[split] = pos, q, img
    return renderer, out


def angle_deg(q, q_gt):
    return np.degrees(2 * np.arccos(np.clip(np.abs((q * q_gt).sum(-1)), 0, 1)))


def nearest(queries, images):
    d = (queries**2).sum(1)[:, None] - 2 * queries @ images.T + (images**2).sum(1)[None]
    return d.argmin(axis=1)


def test_images_determine_the_pose_test_frames_match_nearby_training_frames(indoor_views):
    # Learnability, cheaply: the training image closest in raw pixels to a test image was
    # taken from far nearer (and facing far closer) than a random training image.
    _, views = indoor_views
    (tp, tq, ti), (sp, sq, si) = views["train"], views["test"]
    nn = nearest(si, ti)
    pos_nn = np.median(np.linalg.norm(sp - tp[nn], axis=1))
    pos_random = np.median(np.linalg.norm(sp[:, None] - tp[None], axis=-1))
    ori_nn = np.median(angle_deg(sq, tq[nn]))
    ori_random = np.median(angle_deg(sq[:, None], tq[None]))
    assert pos_nn < 0.75 * pos_random and ori_nn < 0.3 * ori_random


def test_no_two_places_look_alike_a_nudged_view_matches_its_own_pose(indoor_views):
    # Tiled textures would make views from different places alike: a view nudged by 10 cm
    # and 3 deg must find the training view it came from, not some other place.
    renderer, views = indoor_views
    tp, tq, ti = views["train"]
    rng = np.random.default_rng(0)
    idx = rng.choice(len(tp), 60, replace=False)
    c2w = np.stack([np.eye(4)] * len(idx))
    c2w[:, :3, :3] = [quat_to_rot(q) for q in tq[idx]]
    axis = rng.normal(size=(len(idx), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    for m, a in zip(c2w, axis, strict=True):  # rotate 3 deg about a random axis (Rodrigues)
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        s, c = np.sin(np.radians(3)), np.cos(np.radians(3))
        m[:3, :3] = m[:3, :3] @ (np.eye(3) + s * k + (1 - c) * k @ k)
    offset = rng.normal(size=(len(idx), 3))
    c2w[:, :3, 3] = tp[idx] + 0.1 * offset / np.linalg.norm(offset, axis=1, keepdims=True)
    queries = np.stack([renderer.render(m).ravel() for m in c2w]).astype(np.float32)
    nn = nearest(queries, ti)
    dist = np.linalg.norm(tp[nn] - c2w[:, :3, 3], axis=1)
    assert np.mean(dist < 0.3) > 0.65  # most find their own pose (32x24 raw pixels)
    assert np.mean(dist > 2.0) < 0.08  # almost none is taken for the other side of the room


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"size": (0, 5)}, r"--size 0x5"),
        ({"size": (160,)}, r"--size"),
        ({"scenes": 0}, r"--scenes 0"),
        ({"train_seqs": 0}, r"--train-seqs 0"),
        ({"test_seqs": -1}, r"--test-seqs -1"),
        ({"frames": 0}, r"--frames 0"),
        ({"seed": -2}, r"--seed -2"),
        ({"layout": "tum"}, r"--layout tum"),
        ({"train_seqs": 60, "test_seqs": 40}, r"at most 99"),
    ],
)
def test_bad_options_are_named(tmp_path, kwargs, message):
    args = {"layout": "7scenes", "scenes": 1, "frames": 2, "size": (16, 16), **kwargs}
    with pytest.raises(MsaprError, match=message):
        write_dataset(tmp_path / "out", **args)
    assert not (tmp_path / "out").exists()


def test_refuses_a_non_empty_output_and_fills_an_empty_one(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    with pytest.raises(MsaprError, match="not an empty folder"):
        write_dataset(tmp_path / "full", layout="7scenes", scenes=1, frames=1, size=(16, 16))
    (tmp_path / "empty").mkdir()
    write_dataset(tmp_path / "empty", layout="7scenes", scenes=1, frames=1, size=(16, 16))
    assert (tmp_path / "empty" / "room00" / "TrainSplit.txt").exists()


def test_a_failed_run_leaves_nothing_behind(tmp_path, monkeypatch):
    from msapr.synth import write as write_mod

    calls = []

    def failing(img):
        calls.append(1)
        if len(calls) == 3:
            raise OSError("disk full")
        return b"png"

    monkeypatch.setattr(write_mod, "png_bytes", failing)
    with pytest.raises(OSError, match="disk full"):
        write_dataset(tmp_path / "out", layout="cambridge", scenes=1, frames=4, size=(16, 16))
    assert list(tmp_path.iterdir()) == []


def test_cli_parses_size_and_names_bad_values(tmp_path):
    from msapr.cli.app import app
    from msapr.cli.synth import parse_size
    from typer.testing import CliRunner

    assert parse_size("160x120") == (160, 120)
    for bad in ("160", "x120", "160x", "a x b", "-1x5"):
        with pytest.raises(MsaprError, match="--size"):
            parse_size(bad)
    result = CliRunner().invoke(app, ["synth", str(tmp_path / "o"), "--size", "0x5"])
    assert isinstance(result.exception, MsaprError) and "--size 0x5" in str(result.exception)
    out = tmp_path / "ok"
    result = CliRunner().invoke(
        app,
        [
            "synth",
            str(out),
            "--layout",
            "cambridge",
            "--scenes",
            "1",
            "--train-seqs",
            "1",
            "--test-seqs",
            "1",
            "--frames",
            "2",
            "--size",
            "24x16",
            "--seed",
            "3",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "wrote 4 images" in result.output
    assert (out / "Plaza00" / "dataset_test.txt").read_text().count("seq2/frame0000") == 2
