"""The bytes `pack` writes for a fixed input, pinned.

Any change to what a pack holds (keys, order, shard cuts, labels, pose conversions in the
readers or in `msapr synth`, manifests, registry) changes these digests: a refactor must
leave them as they are, and a deliberate format change updates them here, with the reason in
its commit.

Two digests. ``content``: every tar member's name and every label JSON, plus every
manifest, registry and rejects row (image hashes left out), each number to 9 significant
digits: the 7Scenes reader's rotation projection runs in LAPACK, whose kernels differ per
CPU (OpenBLAS picks them at run time) by an ulp or two in the quaternions, so it depends on
msapr and numpy, not on the machine. ``files``: the sha256 of every shard file's bytes, which
also depends on the image encoder (Pillow's libjpeg) and on those last bits, so it is
compared only where Pillow's version and LAPACK's answer to a fixed problem
(:func:`_lapack_fingerprint`) are those it was recorded with. (Manifest files' bytes name
the absolute source folder, a temporary one here, so their rows are pinned, not their
bytes.)

How the digests came to be what they are: bench/RESULTS.md, "Pack golden digests".
"""

from __future__ import annotations

import hashlib
import json
import tarfile
from pathlib import Path

import numpy as np
import PIL
import pyarrow.parquet as pq
import pytest
from msapr.pipeline.pack import PackOptions, pack
from msapr.pipeline.sources import SourceOptions
from msapr.synth import write_dataset

GOLDEN_CONTENT = "1973c9a37948f47bbda1b300ac667c8060c3d5e403af0eb301a498e2ff2314b0"
GOLDEN_FILES = "531ce68d9e87af83a081da981c7fcf2337a48dfedd46e4c2d860412fcb51f9a6"
RECORDED_WITH = {"pillow": "13.0.0", "lapack": "2a753e9a1837ff35"}

SMALL = {"scenes": 2, "train_seqs": 1, "test_seqs": 1, "frames": 5, "size": (40, 30)}


def _write_tables(root: Path, cambridge: Path) -> tuple[Path, Path]:
    """A generic table (w2c translation, x,y,z,w quaternion order) and a reference CSV
    (w2c) naming the Cambridge renders: both go through the readers' w2c conversions."""
    lines = (cambridge / "Plaza00" / "dataset_train.txt").read_text().splitlines()[3:]
    lines += (cambridge / "Plaza00" / "dataset_test.txt").read_text().splitlines()[3:]
    table = ["image,split,tx,ty,tz,qx,qy,qz,qw"]
    ref = ["scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4"]
    for i, line in enumerate(lines):
        image, *v = line.split()
        split = "test" if i >= len(lines) // 2 else "train"
        # Not a real w2c translation of these cameras: any numbers exercise the conversion.
        table.append(f"Plaza00/{image},{split},{v[0]},{v[1]},{v[2]},{v[4]},{v[5]},{v[6]},{v[3]}")
        ref.append(f"Plaza00,{split},{image.split('/')[0]},Plaza00/{image},{','.join(v)}")
    (root / "tab").mkdir()
    (root / "ref").mkdir()
    (root / "tab" / "poses.csv").write_text("\n".join(table) + "\n")
    (root / "ref" / "labels.csv").write_text("\n".join(ref) + "\n")
    return root / "tab" / "poses.csv", root / "ref" / "labels.csv"


def _lapack_fingerprint() -> str:
    """The bits of LAPACK's rotation projection (the 7Scenes reader's) of fixed matrices."""
    from msapr.geometry.pose import pose_from_c2w_matrix

    rng = np.random.default_rng(0)
    m = np.tile(np.eye(4), (64, 1, 1))
    m[:, :3, :3] += rng.normal(0, 0.01, (64, 3, 3))
    _, q = pose_from_c2w_matrix(m)
    return hashlib.sha256(np.ascontiguousarray(q).tobytes()).hexdigest()[:16]


def _rounded(value):
    """``value`` (JSON-like) with every float to 9 significant digits."""
    if isinstance(value, float):
        return float(f"{value:.9g}")
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


def _digests(out: Path) -> tuple[str, str]:
    content, files = hashlib.sha256(), hashlib.sha256()
    for p in sorted(q for q in out.rglob("*") if q.is_file()):
        rel = p.relative_to(out).as_posix()
        content.update(f"{rel}\n".encode())
        if p.suffix == ".tar":
            files.update(f"{rel} {hashlib.sha256(p.read_bytes()).hexdigest()}\n".encode())
            with tarfile.open(p) as tar:
                for m in tar.getmembers():
                    content.update(f"{m.name}\n".encode())
                    if m.name.endswith(".json"):
                        label = json.loads(tar.extractfile(m).read())
                        content.update(json.dumps(_rounded(label)).encode())
        elif p.suffix == ".parquet":
            rows = pq.read_table(p).to_pylist()
            for row in rows:
                row.pop("sha256", None)
            content.update(json.dumps(_rounded(rows), sort_keys=True).encode())
    return content.hexdigest(), files.hexdigest()


@pytest.fixture(scope="module")
def golden_pack(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("golden")
    seven = write_dataset(root / "indoor", layout="7scenes", seed=3, **SMALL)
    cam = write_dataset(root / "outdoor", layout="cambridge", seed=4, **SMALL)
    table, ref = _write_tables(root, cam)
    out = root / "pack"
    opts = PackOptions(resize_short=24, shard_samples=3, workers=0)
    pack(out, [str(seven), str(cam)], opts)
    pack(out, [str(table)], opts, SourceOptions(name="table", root=cam, convention="w2c",
                                                position="translation", quat_order="xyzw"))
    pack(out, [str(ref)], opts, SourceOptions(name="ref", root=cam, convention="w2c"))
    return out


def test_pack_content_is_pinned(golden_pack):
    content, _ = _digests(golden_pack)
    assert content == GOLDEN_CONTENT, f"pack content changed: {content}"


def test_pack_bytes_are_pinned(golden_pack):
    versions = {"pillow": PIL.__version__, "lapack": _lapack_fingerprint()}
    _, files = _digests(golden_pack)
    if versions != RECORDED_WITH:
        pytest.skip(f"file bytes were recorded with {RECORDED_WITH}, this is {versions}")
    assert files == GOLDEN_FILES, f"pack bytes changed: {files}"
