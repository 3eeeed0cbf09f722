"""Dataset readers: hand-computed poses per format, detection, zips, every fault, both policies.

Fixtures write each format's native files by hand (tiny PNGs, pose files, split lists), so
the expected values are known exactly.
"""

from __future__ import annotations

import io
import re
import shutil
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from msapr.manifests.inspect import inspect_pack
from msapr.manifests.io import read_renormalised
from msapr.pipeline.pack import PackOptions, pack
from msapr.pipeline.sources import SourceError, SourceOptions, load_source
from msapr.pipeline.sources.archives import CACHE_SUFFIX
from PIL import Image

S = np.sqrt(0.5)
# The camera turned 90 degrees about its world z axis, centre (1, 2, 3):
R_C2W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
CENTRE = np.array([1.0, 2.0, 3.0])
Q_C2W = (S, 0.0, 0.0, S)  # w, x, y, z of R_C2W
Q_W2C = (S, 0.0, 0.0, -S)  # its inverse
T_W2C = -(R_C2W.T @ CENTRE)  # X_cam = R_w2c X_world + t  ->  (-2, 1, -3)


def _shift(dx: float) -> np.ndarray:
    return CENTRE + np.array([dx, 0.0, 0.0])


def _png(value: int = 0) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (4, 3), (value, 0, 0)).save(buf, "PNG")
    return buf.getvalue()


PNG = _png()


def _matrix_text(r=R_C2W, c=CENTRE) -> str:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, c
    return "\n".join(" ".join(f"{v:.9e}" for v in row) for row in m) + "\n"


def _assert_pose(rec, centre=CENTRE, q=Q_C2W):
    np.testing.assert_allclose(rec.position, centre, atol=1e-9)
    np.testing.assert_allclose(rec.orientation, q, atol=1e-9)
    assert rec.orientation[0] >= 0


# ----------------------------------------------------------------------------- writers


def write_7scenes(root: Path, scenes=("chess", "fire"), frames=3) -> Path:
    """Scenes with seq-01 (train), seq-02 (test); frame i's pose is R_C2W, centre + (i, 0, 0)."""
    for scene in scenes:
        d = root / scene
        d.mkdir(parents=True)
        (d / "TrainSplit.txt").write_text("sequence1\n")
        (d / "TestSplit.txt").write_text("sequence2\n")
        for seq in ("seq-01", "seq-02"):
            (d / seq).mkdir()
            for i in range(frames):
                (d / seq / f"frame-{i:06d}.color.png").write_bytes(PNG)
                (d / seq / f"frame-{i:06d}.depth.png").write_bytes(PNG)
                text = _matrix_text(c=_shift(i))
                (d / seq / f"frame-{i:06d}.pose.txt").write_text(text)
    return root


def write_cambridge(root: Path, scenes=("KingsCollege", "ShopFacade"), frames=3) -> Path:
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    for scene in scenes:
        d = root / scene
        for split, seq in (("train", "seq1"), ("test", "seq2")):
            (d / seq).mkdir(parents=True)
            lines = []
            for i in range(1, frames + 1):
                (d / seq / f"frame{i:05d}.png").write_bytes(PNG)
                x, y, z = _shift(i)
                lines.append(f"{seq}/frame{i:05d}.png {x} {y} {z} {' '.join(map(str, Q_W2C))}")
            (d / f"dataset_{split}.txt").write_text(header + "\n".join(lines) + "\n")
    return root


def write_csv(root: Path, q=Q_C2W, rows=3) -> Path:
    """A reference-implementation CSV over a 7Scenes-like image tree at ``root``."""
    lines = ["scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4"]
    for i in range(rows):
        split, seq = ("train", "seq-01") if i % 2 == 0 else ("test", "seq-02")
        img = f"chess/{seq}/frame-{i:06d}.color.png"
        (root / img).parent.mkdir(parents=True, exist_ok=True)
        (root / img).write_bytes(PNG)
        lines.append(f"chess,{split},{seq},{img},1,2,3,{','.join(map(str, q))}")
    f = root / "labels.csv"
    f.write_text("\n".join(lines) + "\n")
    return f


def _colmap_images(n):
    return [(i + 1, Q_W2C, T_W2C, f"db/img{i:03d}.jpg") for i in range(n)]


# COLMAP cameras: (camera_id, model name, model id, width, height, params).
CAMERAS = [(1, "PINHOLE", 1, 640, 480, (320.0, 330.0, 320.0, 240.0)),  # 90 degrees
           (2, "SIMPLE_RADIAL", 2, 400, 300, (600.0, 200.0, 150.0, 0.01)),  # 2 atan(1/3)
           (3, "OPENCV_FISHEYE", 5, 400, 300, (150.0, 150.0, 200.0, 150.0, 0, 0, 0, 0))]


def write_colmap(project: Path, n=4, binary=False, images=None, cameras=None,
                 camera_of=lambda k: 1) -> Path:
    """A COLMAP project; image ``k`` (0-based) seen by camera ``camera_of(k)``; ``cameras``
    (rows like :data:`CAMERAS`) written to a cameras file when given."""
    images = _colmap_images(n) if images is None else images
    model = project / "sparse" / "0"
    model.mkdir(parents=True)
    for _, _, _, name in images:
        (project / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        (project / "images" / name).write_bytes(PNG)
    if binary:
        data = struct.pack("<Q", len(images))
        for k, (image_id, q, t, name) in enumerate(images):
            data += struct.pack("<i4d3di", image_id, *q, *t, camera_of(k)) + name.encode() + b"\0"
            data += struct.pack("<Q", 1) + struct.pack("<ddq", 1.0, 2.0, -1)
        (model / "images.bin").write_bytes(data)
    else:
        lines = ["# Image list with two lines of data per image:", "# comment"]
        for k, (image_id, q, t, name) in enumerate(images):
            lines.append(f"{image_id} {' '.join(map(str, q))} {' '.join(map(str, t))} "
                         f"{camera_of(k)} {name}")
            lines.append("")  # no 2D points: an empty line, as COLMAP writes it
        (model / "images.txt").write_text("\n".join(lines) + "\n")
    if cameras is not None and binary:
        data = struct.pack("<Q", len(cameras))
        for cam, _, model_id, w, h, params in cameras:
            data += struct.pack("<iiQQ", cam, model_id, w, h) + struct.pack(
                f"<{len(params)}d", *params)
        (model / "cameras.bin").write_bytes(data)
    elif cameras is not None:
        lines = ["# Camera list with one line of data per camera:"]
        lines += [f"{cam} {name} {w} {h} {' '.join(map(str, params))}"
                  for cam, name, _, w, h, params in cameras]
        (model / "cameras.txt").write_text("\n".join(lines) + "\n")
    return project


def zip_folder(folder: Path, target: Path, arcroot: str, nested_seqs=False, compress=False):
    """Zip ``folder`` as ``arcroot/...``; with ``nested_seqs`` each seq-* becomes its own zip."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(target, "w", method) as z:
        for p in sorted(folder.iterdir()):
            if p.is_dir() and nested_seqs:
                buf = io.BytesIO()
                with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as inner:
                    for f in sorted(p.iterdir()):
                        inner.write(f, f"{p.name}/{f.name}")
                z.writestr(f"{arcroot}/{p.name}.zip", buf.getvalue())
            elif p.is_dir():
                for f in sorted(p.rglob("*")):
                    z.write(f, f"{arcroot}/{f.relative_to(folder).as_posix()}")
            else:
                z.write(p, f"{arcroot}/{p.name}")
    return target


# ----------------------------------------------------------------------------- poses


def test_7scenes_pose_is_orthonormalised_c2w(tmp_path):
    root = write_7scenes(tmp_path / "7Scenes", scenes=("chess",), frames=2)
    # A slightly scaled rotation, as 7Scenes stores them: projected back to R_C2W.
    (root / "chess/seq-01/frame-000000.pose.txt").write_text(_matrix_text(r=R_C2W * 1.003))
    res = load_source(str(root))
    assert (res.format, res.dataset, res.root) == ("7scenes", "7Scenes", root)
    assert len(res.records) == 4 and not res.rejects
    r = res.records[0]
    assert (r.scene, r.split, r.seq, r.frame) == ("chess", "train", "seq-01", "frame-000000")
    assert r.source == "chess/seq-01/frame-000000.color.png"
    assert r.path == root / r.source and r.member is None
    _assert_pose(r)
    _assert_pose(res.records[1], centre=_shift(1))
    assert {r.split for r in res.records if r.seq == "seq-02"} == {"test"}


def test_cambridge_w2c_quaternion_becomes_c2w(tmp_path):
    root = write_cambridge(tmp_path / "Cambridge", scenes=("KingsCollege",), frames=2)
    f = root / "KingsCollege/dataset_train.txt"
    # The same rotation written with its sign flipped (w < 0) must give the same pose.
    f.write_text(f.read_text().replace(f"{S} 0.0 0.0 {-S}", f"{-S} -0.0 -0.0 {S}", 1))
    res = load_source(str(root))
    assert res.format == "cambridge" and len(res.records) == 4
    r = res.records[0]
    assert (r.scene, r.split, r.seq, r.frame) == ("KingsCollege", "train", "seq1", "frame00001")
    assert r.source == "KingsCollege/seq1/frame00001.png"
    _assert_pose(r, centre=_shift(1))
    _assert_pose(res.records[1], centre=_shift(2))


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_centre_is_minus_rt_t(tmp_path, binary):
    project = write_colmap(tmp_path / "office", n=4, binary=binary)
    res = load_source(str(project), SourceOptions(test_every=2))
    assert (res.format, res.dataset, res.root) == ("colmap", "office", tmp_path)
    assert [r.split for r in res.records] == ["test", "train", "test", "train"]
    r = res.records[0]
    assert (r.scene, r.seq, r.frame, r.source) == (
        "office",
        "db",
        "img000",
        "office/images/db/img000.jpg",
    )
    for r in res.records:
        _assert_pose(r)


@pytest.mark.parametrize("convention, q", [("c2w", Q_C2W), ("w2c", Q_W2C)])
def test_reference_csv_conventions(tmp_path, convention, q):
    f = write_csv(tmp_path / "data", q=q)
    res = load_source(str(f), SourceOptions(convention=convention))
    assert (res.format, res.dataset, len(res.records)) == ("csv", "data", 3)
    r = res.records[0]
    assert (r.source, r.seq, r.frame) == (
        "chess/seq-01/frame-000000.color.png",
        "seq-01",
        "frame-000000",
    )
    for r in res.records:
        _assert_pose(r)  # t is the camera centre under both conventions


def test_table_xyzw_translation_w2c(tmp_path):
    (tmp_path / "imgs").mkdir()
    lines = ["file,tx,ty,tz,qx,qy,qz,qw,split,scene"]
    for i in range(2):
        (tmp_path / "imgs" / f"a{i}.png").write_bytes(PNG)
        t, q = T_W2C, (Q_W2C[1], Q_W2C[2], Q_W2C[3], Q_W2C[0])
        lines.append(f"imgs/a{i}.png,{','.join(map(str, t))},{','.join(map(str, q))},train,room")
    (tmp_path / "poses.csv").write_text("\n".join(lines) + "\n")
    opts = SourceOptions(convention="w2c", position="translation", quat_order="xyzw")
    res = load_source(str(tmp_path / "poses.csv"), opts)
    assert res.format == "table" and [r.frame for r in res.records] == ["a0", "a1"]
    assert (res.records[0].scene, res.records[0].seq) == ("room", "imgs")
    for r in res.records:
        _assert_pose(r)


def test_table_parquet_defaults_and_column_override(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    (tmp_path / "p.png").write_bytes(PNG)
    cols = {"IMG": ["p.png"], "split": ["test"], "x": [1.0], "y": [2.0], "z": [3.0]}
    cols |= {f"q{k}": [v] for k, v in zip("wxyz", Q_C2W, strict=True)}
    pq.write_table(pa.table(cols), tmp_path / "t.parquet")
    res = load_source(str(tmp_path / "t.parquet"), SourceOptions(columns={"image": "IMG"}))
    (r,) = res.records
    assert (r.scene, r.seq, r.frame, r.split) == (tmp_path.name, "main", "p", "test")
    _assert_pose(r)
    with pytest.raises(SourceError, match=r"no column for 'image'.*--column image=COLUMN"):
        load_source(str(tmp_path / "t.parquet"))


# ----------------------------------------------------------------------------- detection


def test_detection_of_each_format_and_forced_format(tmp_path):
    seven = write_7scenes(tmp_path / "seven", scenes=("chess",), frames=1)
    camb = write_cambridge(tmp_path / "camb", scenes=("KingsCollege",), frames=1)
    col = write_colmap(tmp_path / "col", n=2)
    ref = write_csv(tmp_path / "ref")
    opts = SourceOptions(convention="c2w", test_every=2)
    assert load_source(str(seven), opts).format == "7scenes"
    assert load_source(str(camb), opts).format == "cambridge"
    assert load_source(str(col), opts).format == "colmap"
    assert load_source(str(col / "sparse/0/images.txt"), opts).dataset == "col"
    assert load_source(str(ref), opts).format == "csv"
    assert load_source(str(tmp_path / "ref"), opts).format == "csv"  # folder of CSVs
    assert load_source(f"table:{ref}", opts).format == "table"
    assert load_source(f"7scenes:{seven}", opts).format == "7scenes"
    with pytest.raises(SourceError, match="not a cambridge scene folder"):
        load_source(f"cambridge:{ref}", opts)
    (tmp_path / "nothing").mkdir()
    with pytest.raises(SourceError, match=r"nothing: cannot tell its format.*FORMAT:PATH"):
        load_source(str(tmp_path / "nothing"))
    with pytest.raises(SourceError, match="no such file or folder"):
        load_source(str(tmp_path / "missing"))


def test_mixed_root_is_refused(tmp_path):
    write_7scenes(tmp_path / "mix", scenes=("chess",), frames=1)
    write_cambridge(tmp_path / "mix", scenes=("KingsCollege",), frames=1)
    with pytest.raises(SourceError, match=r"several formats \(7scenes: chess; cambridge: King"):
        load_source(str(tmp_path / "mix"))


@pytest.mark.parametrize("writer", [write_7scenes, write_cambridge])
def test_single_scene_folder_needs_a_name(tmp_path, writer):
    root = writer(tmp_path / "ds", frames=1)
    scene = sorted(p for p in root.iterdir())[0]
    with pytest.raises(SourceError, match=rf"single .* scene \('{scene.name}'\); pass --name"):
        load_source(str(scene))
    res = load_source(str(scene), SourceOptions(name="mine"))
    assert res.dataset == "mine" and {r.scene for r in res.records} == {scene.name}
    assert res.root == root and res.records[0].source.startswith(f"{scene.name}/")
    whole = load_source(str(root))
    assert [r.source for r in res.records] == [
        r.source for r in whole.records if r.scene == scene.name
    ]


def test_scenes_option_restricts_and_checks(tmp_path):
    root = write_7scenes(tmp_path / "ds", frames=1)
    res = load_source(str(root), SourceOptions(scenes=["fire"]))
    assert {r.scene for r in res.records} == {"fire"}
    with pytest.raises(SourceError, match=r"--scenes: office not found .*chess, fire"):
        load_source(str(root), SourceOptions(scenes=["office"]))


def test_records_sorted_and_deterministic(tmp_path):
    root = write_7scenes(tmp_path / "ds", frames=12)
    a, b = load_source(str(root)), load_source(str(root))
    assert a.records == b.records
    keys = [(r.scene, r.seq, r.frame) for r in a.records]
    assert keys == sorted(keys) and len(set(keys)) == len(keys) == 48


# ----------------------------------------------------------------------------- official zips


@pytest.mark.parametrize("compress", [False, True])
def test_7scenes_official_zips_match_unpacked(tmp_path, compress):
    """Zip per scene holding a zip per sequence; the nested zip stored or deflated."""
    unpacked = write_7scenes(tmp_path / "unpacked", frames=2)
    zipped = tmp_path / "zipped"
    zipped.mkdir()
    for scene in ("chess", "fire"):
        zip_folder(unpacked / scene, zipped / f"{scene}.zip", scene, True, compress)
    a, b = load_source(str(unpacked)), load_source(str(zipped))
    assert b.format == "7scenes" and b.dataset == "zipped"
    strip = [
        (r.scene, r.split, r.seq, r.frame, r.source, r.position, r.orientation) for r in a.records
    ]
    assert strip == [
        (r.scene, r.split, r.seq, r.frame, r.source, r.position, r.orientation) for r in b.records
    ]
    r = b.records[0]
    assert r.path == zipped / "chess.zip"
    assert r.member == "chess/seq-01.zip!/seq-01/frame-000000.color.png"
    assert all(rec.read_bytes() == PNG for rec in b.records)
    # Only a compressed nested zip is extracted (once) next to the outer one.
    assert (zipped / f"chess.zip{CACHE_SUFFIX}").exists() == compress
    assert load_source(str(zipped)).records == b.records  # the cache beside them is no scene
    single = load_source(str(zipped / "fire.zip"), SourceOptions(name="7s"))
    assert {r.scene for r in single.records} == {"fire"} and single.root == zipped
    # The scene zips unpacked, the sequence zips not: read from seq-XX.zip on disk.
    half = tmp_path / "half"
    for scene in ("chess", "fire"):
        with zipfile.ZipFile(zipped / f"{scene}.zip") as z:
            z.extractall(half)
    c = load_source(str(half))
    assert [r.source for r in c.records] == [r.source for r in a.records]
    assert c.records[0].path == half / "chess/seq-01.zip"
    assert c.records[0].member == "seq-01/frame-000000.color.png"
    assert c.records[0].read_bytes() == PNG


def test_cambridge_zip_read_in_place_and_beside_unpacked(tmp_path):
    unpacked = write_cambridge(tmp_path / "c", scenes=("KingsCollege",), frames=2)
    zipped = tmp_path / "z"
    zipped.mkdir()
    zip_folder(
        unpacked / "KingsCollege", zipped / "KingsCollege.zip", "KingsCollege", compress=True
    )
    res = load_source(str(zipped))
    assert res.format == "cambridge" and len(res.records) == 4
    assert res.records[0].member == "KingsCollege/seq1/frame00001.png"
    assert res.records[0].read_bytes() == PNG
    # Unpacked beside its zip: the folder is read, the zip ignored.
    shutil.copytree(unpacked / "KingsCollege", zipped / "KingsCollege")
    again = load_source(str(zipped))
    assert [r.member for r in again.records] == [None] * 4


# ----------------------------------------------------------------------------- faults


def _rewrite(path: Path, old: str, new: str, count: int = 1):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, count))


def _fault_7s_missing_image(root):
    (root / "chess/seq-01/frame-000001.color.png").unlink()
    return r"seq-01/frame-000001.color.png: image is missing", 1


def _fault_7s_missing_pose(root):
    (root / "chess/seq-01/frame-000001.pose.txt").unlink()
    return r"seq-01/frame-000001.pose.txt: pose file is missing", 1


def _fault_7s_short_line(root):
    f = root / "chess/seq-01/frame-000001.pose.txt"
    lines = f.read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:3])
    f.write_text("\n".join(lines))
    return r"frame-000001.pose.txt:2: expected 4 numbers \(a row of the 4x4 matrix\), found 3", 1


def _fault_7s_not_a_number(root):
    f = root / "chess/seq-01/frame-000001.pose.txt"
    lines = f.read_text().splitlines()
    lines[2] = "0 0 1 x3"
    f.write_text("\n".join(lines))
    return r"frame-000001.pose.txt:3: 'x3' is not a number", 1


def _fault_7s_nan(root):
    f = root / "chess/seq-01/frame-000001.pose.txt"
    lines = f.read_text().splitlines()
    lines[0] = "nan 0 0 0"
    f.write_text("\n".join(lines))
    return r"frame-000001.pose.txt:1: nan in the pose: not a finite number", 1


def _fault_7s_not_rotation(root):
    (root / "chess/seq-01/frame-000001.pose.txt").write_text(_matrix_text(r=R_C2W * 2))
    return r"frame-000001.pose.txt: rotation block is not a rotation \(singular values 2 2 2", 1


def _fault_7s_empty_pose(root):
    (root / "chess/seq-01/frame-000001.pose.txt").write_text("")
    return r"frame-000001.pose.txt: pose file is empty", 1


def _fault_7s_split_names_missing_seq(root):
    (root / "chess/TrainSplit.txt").write_text("sequence1\nsequence7\n")
    return r"chess/TrainSplit.txt:2: names sequence7, but the scene has no seq-07/ folder", 0


def _fault_7s_empty_sequence(root):
    for f in (root / "chess/seq-02").iterdir():
        f.unlink()
    return r"chess/TestSplit.txt:1: names sequence2, but seq-02 holds no frames", 3


def _fault_7s_duplicate_seq(root):
    (root / "chess/TestSplit.txt").write_text("sequence2\nsequence1\n")
    return r"TestSplit.txt:2: sequence1 is listed again \(first at TrainSplit.txt:1\)", 0


def _fault_7s_bad_split_line(root):
    (root / "chess/TrainSplit.txt").write_text("sequence1\nseq one\n")
    return r"TrainSplit.txt:2: 'seq one' is not a sequence name", 0


def _fault_camb_fields(root):
    _rewrite(root / "KingsCollege/dataset_train.txt", f" {-S}\n", "\n")
    return r"dataset_train.txt:4: expected an image path and 7 numbers .*found 7 fields", 1


def _fault_camb_not_number(root):
    _rewrite(root / "KingsCollege/dataset_train.txt", "png 2.0", "png two")
    return r"dataset_train.txt:4: 'two' is not a number", 1


def _fault_camb_inf(root):
    _rewrite(root / "KingsCollege/dataset_train.txt", "png 2.0", "png inf")
    return r"dataset_train.txt:4: inf in the pose: not a finite number", 1


def _fault_camb_quat_norm(root):
    _rewrite(root / "KingsCollege/dataset_train.txt", f"{S} 0.0 0.0 {-S}", "0 0 0 0")
    return r"dataset_train.txt:4: quaternion \(0 0 0 0\) is zero: not a rotation", 1


def _fault_camb_duplicate(root):
    f = root / "KingsCollege/dataset_train.txt"
    lines = f.read_text().splitlines()
    f.write_text("\n".join([*lines, lines[3]]) + "\n")
    return r"dataset_train.txt:7: seq1/frame00001.png is listed again \(first at dataset_train", 0


def _fault_camb_missing_image(root):
    (root / "KingsCollege/seq2/frame00002.png").unlink()
    return r"dataset_test.txt:5: image .*KingsCollege/seq2/frame00002.png is missing", 1


def _fault_csv_nan(root):
    _rewrite(root / "labels.csv", "color.png,1,2,3", "color.png,1,nan,3")
    return r"labels.csv:2: position is not finite \(1 nan 3\)", 1


def _fault_csv_fields(root):
    _rewrite(root / "labels.csv", "color.png,1,2,3,", "color.png,1,2,")
    return r"labels.csv:2: expected 11 fields, found 10", 1


def _fault_csv_text(root):
    _rewrite(root / "labels.csv", "color.png,1,2,3", "color.png,1,two,3")
    return r"labels.csv:2: column 'y': 'two' is not a number", 1


def _fault_csv_missing_image(root):
    (root / "chess/seq-02/frame-000001.color.png").unlink()
    return r"labels.csv:3: image .*frame-000001.color.png is missing", 1


def _fault_csv_duplicate(root):
    f = root / "labels.csv"
    lines = f.read_text().splitlines()
    f.write_text("\n".join([*lines, lines[1]]) + "\n")
    return (
        r"labels.csv:6: chess/seq-01/frame-000000.color.png is listed again \(first at line 2\)",
        0,
    )


def _fault_csv_split(root):
    _rewrite(root / "labels.csv", "chess,train", "chess,val")
    return r"labels.csv:2: split 'val' is neither 'train' nor 'test'", 1


def _fault_colmap_quat(root):
    _rewrite(root / "office/sparse/0/images.txt", f"2 {S} 0.0 0.0 {-S}", "2 0 0 0 0")
    return r"images.txt:5: quaternion \(0 0 0 0\) is zero: not a rotation", 1


def _fault_colmap_missing_image(root):
    (root / "office/images/db/img002.jpg").unlink()
    return r"images.txt:7: image .*img002.jpg is missing", 1


def _fault_colmap_duplicate(root):
    _rewrite(root / "office/sparse/0/images.txt", "db/img003.jpg", "db/img002.jpg")
    return r"images.txt:9: db/img002.jpg is registered again \(first at line 7\)", 1


def _fault_colmap_fields(root):
    _rewrite(root / "office/sparse/0/images.txt", " 1 db/img001.jpg", " db/img001.jpg")
    return r"images.txt:5: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found 9", 1


FAULTS = {
    "7scenes": (
        write_7scenes,
        [
            _fault_7s_missing_image,
            _fault_7s_missing_pose,
            _fault_7s_short_line,
            _fault_7s_not_a_number,
            _fault_7s_nan,
            _fault_7s_not_rotation,
            _fault_7s_empty_pose,
            _fault_7s_split_names_missing_seq,
            _fault_7s_empty_sequence,
            _fault_7s_duplicate_seq,
            _fault_7s_bad_split_line,
        ],
    ),
    "cambridge": (
        write_cambridge,
        [
            _fault_camb_fields,
            _fault_camb_not_number,
            _fault_camb_inf,
            _fault_camb_quat_norm,
            _fault_camb_duplicate,
            _fault_camb_missing_image,
        ],
    ),
    "csv": (
        write_csv,
        [
            _fault_csv_nan,
            _fault_csv_fields,
            _fault_csv_text,
            _fault_csv_missing_image,
            _fault_csv_duplicate,
            _fault_csv_split,
        ],
    ),
    "colmap": (
        write_colmap,
        [
            _fault_colmap_quat,
            _fault_colmap_missing_image,
            _fault_colmap_duplicate,
            _fault_colmap_fields,
        ],
    ),
}
CASES = [(fmt, fault) for fmt, (_, faults) in FAULTS.items() for fault in faults]


def _build(fmt: str, base: Path) -> tuple[str, SourceOptions]:
    root = base / "ds"
    root.mkdir()
    if fmt == "colmap":
        write_colmap(root / "office", n=4)
        return str(root / "office"), SourceOptions(test_every=2)
    if fmt == "csv":
        write_csv(root, rows=4)
        return str(root / "labels.csv"), SourceOptions(convention="w2c")
    FAULTS[fmt][0](root, frames=3)
    return str(root), SourceOptions()


@pytest.mark.parametrize("fmt, fault", CASES, ids=[f.__name__[7:] for _, f in CASES])
def test_fault_fails_or_is_skipped_with_file_and_line(tmp_path, fmt, fault):
    spec, opts = _build(fmt, tmp_path)
    clean = load_source(spec, opts)
    pattern, expected_lost = fault(tmp_path / "ds")
    with pytest.raises(SourceError, match=pattern) as err:
        load_source(spec, opts)
    assert "--on-error skip" in str(err.value)
    opts.on_error = "skip"
    res = load_source(spec, opts)
    assert res.rejects, "skip must list the bad sample"
    assert any(re.search(pattern, r.reason) for r in res.rejects)
    # One bad sample costs itself; a line listing something again or naming nothing, none.
    assert len(clean.records) - len(res.records) == expected_lost
    assert res.dataset == clean.dataset
    assert {r.source for r in res.records} <= {r.source for r in clean.records}


@pytest.mark.parametrize("scale", [1.008, 0.98, 2.0])
def test_label_quaternions_of_any_norm_are_normalised_and_counted(tmp_path, scale):
    """Cambridge's own lists hold norms from 0.98 to 2.0: every such test frame counts in
    the paper's medians, so readers normalise them (and count them) instead of refusing."""
    root = write_cambridge(tmp_path / "c", scenes=("KingsCollege", "ShopFacade"), frames=2)
    for scene in ("KingsCollege",):
        _rewrite(root / f"{scene}/dataset_test.txt", f"{S} 0.0 0.0 {-S}",
                 f"{S * scale} 0 0 {-S * scale}")
    res = load_source(str(root))
    test = [r for r in res.records if r.split == "test" and r.scene == "KingsCollege"]
    _assert_pose(test[0], centre=_shift(1))
    assert res.renormalised == {("KingsCollege", "test"): 1}
    out = tmp_path / "pack"
    report = pack(out, [res], PackOptions(resize_short=0, workers=0))
    assert report.datasets[0].renormalised == {("KingsCollege", "test"): 1}
    assert read_renormalised(out, "c") == {("KingsCollege", "test"): 1}
    splits = {sc["scene"]: sc["splits"] for sc in inspect_pack(out)["datasets"][0]["scenes"]}
    assert splits["KingsCollege"]["test"]["renormalised"] == 1
    assert splits["ShopFacade"]["test"]["renormalised"] == 0


def test_empty_scene_fails_even_with_skip(tmp_path):
    root = write_7scenes(tmp_path / "ds", frames=1)
    for f in (root / "chess").rglob("*.pose.txt"):
        f.write_text("garbage\n")
    with pytest.raises(
        SourceError, match=r"scene 'chess' \(.*chess\) has no samples: 2 problems left none usable"
    ):
        load_source(str(root), SourceOptions(on_error="skip"))
    ok = load_source(str(root), SourceOptions(on_error="skip", scenes=["fire"]))
    assert {r.scene for r in ok.records} == {"fire"}


def test_table_scene_with_only_bad_rows_is_an_empty_scene(tmp_path):
    f = write_csv(tmp_path / "d", rows=2)
    _rewrite(f, "chess,test", "fire,test")
    (tmp_path / "d/chess/seq-02/frame-000001.color.png").unlink()
    with pytest.raises(SourceError, match=r"scene 'fire' .* 1 problem left none usable"):
        load_source(str(f), SourceOptions(convention="c2w", on_error="skip"))


def test_missing_split_file_fails_whatever_the_policy(tmp_path):
    root = write_7scenes(tmp_path / "ds", frames=1)
    (root / "chess/TestSplit.txt").unlink()
    with pytest.raises(SourceError, match=r"chess/TestSplit.txt: missing"):
        load_source(str(root), SourceOptions(on_error="skip"))


def _split_labels(root: Path) -> Path:
    """The reference's label folder shape: ``labels.csv``'s rows again in per-split files
    (every row twice across the folder), the all-rows file moved into the folder."""
    write_csv(root, rows=4)
    lines = (root / "labels.csv").read_text().splitlines()
    folder = root / "labels"
    folder.mkdir()
    (root / "labels.csv").rename(folder / "all.csv")
    for split in ("train", "test"):
        rows = [line for line in lines[1:] if f",{split}," in line]
        (folder / f"{split}.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    return folder


def test_csv_folder_counts_rows_repeated_across_files_once(tmp_path, capsys):
    folder = _split_labels(tmp_path)
    opts = SourceOptions(convention="c2w", root=tmp_path)
    res = load_source(f"csv:{folder}", opts)
    assert len(res.records) == 4 and not res.rejects
    assert sorted(r.split for r in res.records) == ["test", "test", "train", "train"]
    assert res.notes == ["4 duplicate rows across files counted once"]
    pack(tmp_path / "pack", [f"csv:{folder}"], PackOptions(workers=0), opts, log=print)
    assert f"{res.dataset}: 4 duplicate rows across files counted once" in capsys.readouterr().out


@pytest.mark.parametrize("edit, differs", [(("train,seq-01", "test,seq-01"), "split"),
                                            ((",1,2,3,", ",1,2,4,"), "pose")])
def test_csv_folder_names_both_rows_that_disagree(tmp_path, edit, differs):
    folder = _split_labels(tmp_path)
    train = folder / "train.csv"
    rows = train.read_text().splitlines()
    rows[2] = rows[2].replace(*edit)  # frame-000002's row, repeated from all.csv:4
    train.write_text("\n".join(rows) + "\n")
    opts = SourceOptions(convention="c2w", root=tmp_path)
    where = re.escape(str(folder / "all.csv")) + ":4"
    with pytest.raises(SourceError, match=(
            rf"train.csv:3: chess/seq-01/frame-000002.color.png is listed again with a "
            rf"different {differs} \(first at {where}\)")):
        load_source(f"csv:{folder}", opts)
    res = load_source(f"csv:{folder}", SourceOptions(convention="c2w", root=tmp_path,
                                                     on_error="skip"))
    assert len(res.records) == 4 and len(res.rejects) == 1
    assert res.notes == ["3 duplicate rows across files counted once"]


def test_csv_requires_a_convention(tmp_path):
    f = write_csv(tmp_path / "d")
    with pytest.raises(SourceError, match=r"labels.csv: .*pass --convention c2w\|w2c"):
        load_source(str(f))


def test_colmap_needs_a_split_rule_and_checks_lists(tmp_path):
    project = write_colmap(tmp_path / "office", n=3)
    with pytest.raises(SourceError, match=r"pass --test-every K .* or --train-list/--test-list"):
        load_source(str(project))
    test_list = tmp_path / "test.txt"
    test_list.write_text("# held out\ndb/img001.jpg\n")
    res = load_source(str(project), SourceOptions(test_list=test_list))
    assert [r.split for r in res.records] == ["train", "test", "train"]
    test_list.write_text("db/img001.jpg\ndb/nope.jpg\n")
    with pytest.raises(SourceError, match=r"test.txt:2: db/nope.jpg is not an image of the COLMAP"):
        load_source(str(project), SourceOptions(test_list=test_list))


# ----------------------------------------------------------------------------- field of view


def test_7scenes_records_the_kinects_field_of_view_and_cambridge_none(tmp_path):
    res = load_source(str(write_7scenes(tmp_path / "7Scenes", scenes=("chess",), frames=2)))
    want = 2 * np.degrees(np.arctan(320 / 585))  # 585 px focal, 640 px wide: 57.36 degrees
    assert [r.hfov_deg for r in res.records] == pytest.approx([want] * 4, rel=1e-12)
    res = load_source(str(write_cambridge(tmp_path / "Cambridge", scenes=("KingsCollege",),
                                          frames=2)))
    assert {r.hfov_deg for r in res.records} == {None}  # its files do not say


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_field_of_view_comes_from_each_images_camera(tmp_path, binary):
    project = write_colmap(tmp_path / "office", n=4, binary=binary, cameras=CAMERAS,
                           camera_of=lambda k: [1, 2, 3, 9][k])
    res = load_source(str(project), SourceOptions(test_every=2))
    # PINHOLE 640 px at fx 320: 90; SIMPLE_RADIAL 400 px at f 600; a fisheye and an
    # unknown camera: no pinhole field of view.
    want = [90.0, 2 * np.degrees(np.arctan(200 / 600)), None, None]
    got = [r.hfov_deg for r in res.records]
    assert got[:2] == pytest.approx(want[:2], rel=1e-12) and got[2:] == want[2:]
    # Without a cameras file the field of view is unknown (the poses read as before).
    none = write_colmap(tmp_path / "plain", n=2, binary=binary)
    assert {r.hfov_deg for r in load_source(str(none), SourceOptions(test_every=2)).records} \
        == {None}


def test_colmap_damaged_cameras_file_is_named(tmp_path):
    project = write_colmap(tmp_path / "office", n=2, cameras=CAMERAS)
    f = project / "sparse/0/cameras.txt"
    f.write_text(f.read_text().replace("PINHOLE 640 480 320.0 330.0", "PINHOLE 640 480 320.0"))
    with pytest.raises(SourceError, match=r"cameras.txt:2: .*PINHOLE takes 4 parameters, "
                       r"found 3.*--hfov"):
        load_source(str(project), SourceOptions(test_every=2))
    project = write_colmap(tmp_path / "bin", n=2, binary=True, cameras=CAMERAS)
    f = project / "sparse/0/cameras.bin"
    f.write_bytes(f.read_bytes()[:-8])
    with pytest.raises(SourceError, match=r"cameras.bin: truncated or damaged at byte"):
        load_source(str(project), SourceOptions(test_every=2))


def test_table_field_of_view_column_per_row(tmp_path):
    (tmp_path / "imgs").mkdir()
    lines = ["image,split,x,y,z,qw,qx,qy,qz,FOV"]
    for i, fov in enumerate(["60", "", "wide", "200", "35.5"]):
        (tmp_path / "imgs" / f"a{i}.png").write_bytes(PNG)
        lines.append(f"imgs/a{i}.png,train,1,2,3,{','.join(map(str, Q_C2W))},{fov}")
    (tmp_path / "poses.csv").write_text("\n".join(lines) + "\n")
    res = load_source(str(tmp_path / "poses.csv"), SourceOptions(on_error="skip"))
    assert [(r.frame, r.hfov_deg) for r in res.records] == [
        ("a0", 60.0), ("a1", None), ("a4", 35.5)]  # an empty cell: unknown
    assert [re.sub(r".*poses.csv:(\d+): column 'hfov': (\S+) is not a field of view .*",
                   r"\1 \2", j.reason) for j in res.rejects] == ["4 'wide'", "5 '200'"]
    with pytest.raises(SourceError, match=r"poses.csv:4: column 'hfov': 'wide' is not a field "
                       r"of view in degrees"):
        load_source(str(tmp_path / "poses.csv"))


def test_hfov_option_sets_every_images_field_of_view_and_is_checked(tmp_path):
    root = write_cambridge(tmp_path / "Cambridge", scenes=("KingsCollege",), frames=2)
    res = load_source(str(root), SourceOptions(hfov_deg=62.5))
    assert {r.hfov_deg for r in res.records} == {62.5}
    seven = write_7scenes(tmp_path / "7Scenes", scenes=("chess",), frames=1)
    assert {r.hfov_deg for r in load_source(str(seven), SourceOptions(hfov_deg=60)).records} \
        == {60.0}  # the user's word over the dataset's documented calibration
    for bad in (0.0, 180.0, -5.0):
        with pytest.raises(SourceError, match=r"--hfov: .* in \(0, 180\)"):
            SourceOptions(hfov_deg=bad)


def test_pack_records_the_field_of_view_and_old_manifests_read_as_unknown(tmp_path):
    import pyarrow.parquet as pq
    from msapr.manifests.io import read_manifests

    seven = write_7scenes(tmp_path / "7Scenes", scenes=("chess",), frames=2)
    cam = write_cambridge(tmp_path / "Cambridge", scenes=("KingsCollege",), frames=2)
    out = tmp_path / "pack"
    pack(out, [str(seven)], PackOptions(workers=0))
    pack(out, [str(cam)], PackOptions(workers=0))
    rows = read_manifests(out).to_pylist()
    fov = {(r["dataset"], r["hfov_deg"] is None) for r in rows}
    assert fov == {("7Scenes", False), ("Cambridge", True)}
    assert {round(r["hfov_deg"], 3) for r in rows if r["dataset"] == "7Scenes"} == {57.358}
    fovs = {d["dataset"]: [s["fields_of_view"] for sc in d["scenes"]
                           for s in sc["splits"].values()] for d in inspect_pack(out)["datasets"]}
    assert fovs == {"7Scenes": [{"57.36": 2}, {"57.36": 2}],
                    "Cambridge": [{"unknown": 2}, {"unknown": 2}]}
    # A manifest written before the column existed (same schema version) reads as unknown.
    for f in (out / "manifests").glob("7Scenes-*.parquet"):
        table = pq.read_table(f)
        pq.write_table(table.drop_columns(["hfov_deg"]), f)
    rows = read_manifests(out).to_pylist()
    assert len(rows) == 8 and {r["hfov_deg"] for r in rows} == {None}
    # Packing again records what the reader says now (the shards are kept: only rows change),
    # and --hfov what it says.
    report = pack(out, [str(seven)], PackOptions(workers=0)).datasets[0]
    assert report.encoded == 0 and report.reused == report.shards
    assert {round(r["hfov_deg"], 3) for r in read_manifests(out, ["7Scenes"]).to_pylist()} \
        == {57.358}
    report = pack(out, [str(cam)], PackOptions(workers=0), SourceOptions(hfov_deg=59.8))
    assert report.datasets[0].encoded == 0
    assert {r["hfov_deg"] for r in read_manifests(out, ["Cambridge"]).to_pylist()} == {59.8}


def test_colmap_truncated_binary(tmp_path):
    project = write_colmap(tmp_path / "office", n=3, binary=True)
    f = project / "sparse/0/images.bin"
    f.write_bytes(f.read_bytes()[:-30])
    with pytest.raises(SourceError, match=r"images.bin: truncated or damaged at byte"):
        load_source(str(project), SourceOptions(test_every=2, on_error="skip"))


def test_fault_inside_nested_zip_names_every_level(tmp_path):
    unpacked = write_7scenes(tmp_path / "u", scenes=("chess",), frames=2)
    (unpacked / "chess/seq-02/frame-000001.pose.txt").write_text("1 2 3\n")
    zipped = tmp_path / "z"
    zipped.mkdir()
    zip_folder(unpacked / "chess", zipped / "chess.zip", "chess", nested_seqs=True)
    where = re.escape(f"{zipped}/chess.zip!/chess/seq-02.zip!/seq-02/frame-000001.pose.txt:1")
    with pytest.raises(SourceError, match=where + ": expected 4 numbers"):
        load_source(str(zipped))
    res = load_source(str(zipped), SourceOptions(on_error="skip"))
    assert [r.source for r in res.rejects] == ["chess/seq-02/frame-000001.color.png"]
    assert len(res.records) == 3


def test_parquet_faults_name_the_row(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    for i in range(3):
        (tmp_path / f"p{i}.png").write_bytes(PNG)
    cols = {
        "image": ["p0.png", "p1.png", "p2.png"],
        "split": ["train", "test", "train"],
        "x": [1.0, float("nan"), 1.0],
        "y": [2.0, 2.0, 2.0],
        "z": [3.0, 3.0, None],
    }
    cols |= {f"q{k}": [v] * 3 for k, v in zip("wxyz", Q_C2W, strict=True)}
    pq.write_table(pa.table(cols), tmp_path / "t.parquet")
    # Cells are checked row by row first, then the poses of all rows at once.
    with pytest.raises(SourceError, match=r"t.parquet, row 3: column 'z' is empty"):
        load_source(str(tmp_path / "t.parquet"))
    res = load_source(str(tmp_path / "t.parquet"), SourceOptions(on_error="skip"))
    assert [r.source for r in res.records] == ["p0.png"]
    reasons = sorted(r.reason for r in res.rejects)
    assert re.search(r"row 2: position is not finite", reasons[0])
    assert re.search(r"row 3: column 'z' is empty", reasons[1])


def test_colmap_root_of_projects_with_prefixed_lists(tmp_path):
    root = tmp_path / "captures"
    write_colmap(root / "lab", n=2, binary=True)
    write_colmap(root / "hall", n=2)
    test_list = tmp_path / "test.txt"
    test_list.write_text("lab/db/img000.jpg\nhall/db/img001.jpg\n")
    res = load_source(str(root), SourceOptions(test_list=test_list))
    assert res.format == "colmap" and res.dataset == "captures"
    got = [(r.scene, r.frame, r.split, r.source) for r in res.records]
    assert got == [
        ("hall", "img000", "train", "hall/images/db/img000.jpg"),
        ("hall", "img001", "test", "hall/images/db/img001.jpg"),
        ("lab", "img000", "test", "lab/images/db/img000.jpg"),
        ("lab", "img001", "train", "lab/images/db/img001.jpg"),
    ]
    only = load_source(str(root), SourceOptions(test_list=test_list, scenes=["lab"]))
    assert {r.scene for r in only.records} == {"lab"}


# ----------------------------------------------------------------------------- msapr synth


@pytest.mark.parametrize("layout", ["7scenes", "cambridge"])
def test_synth_datasets_read_back_as_planned(request, layout):
    """What `msapr synth` writes reads back with exactly the planned names, splits and poses."""
    root = request.getfixturevalue(f"synth_{layout}")
    plan = request.getfixturevalue(f"synth_{layout}_plan")
    res = load_source(str(root))
    assert (res.format, res.dataset, res.rejects) == (layout, root.name, [])
    want = sorted(plan.frames(), key=lambda f: (f.scene, f.seq, f.frame))
    got = [(r.scene, r.split, r.seq, r.frame, r.source) for r in res.records]
    assert got == [(f.scene, f.split, f.seq, f.frame, f.source) for f in want]
    np.testing.assert_allclose(
        [r.position for r in res.records], [f.position for f in want], atol=1e-9
    )
    np.testing.assert_allclose(
        [r.orientation for r in res.records], [f.orientation for f in want], atol=1e-9
    )


def test_reading_archives_does_not_import_torch():
    """The packer's workers read images through .archives; torch would cost each a second."""
    import subprocess
    import sys

    code = (
        "import sys, msapr.pipeline.sources.archives, msapr.pipeline.sources; "
        "sys.exit('torch' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
