"""The bytes `pack` writes for a fixed input, pinned.

Any change to what a pack holds (keys, order, shard cuts, labels, pose conversions in the
readers or in `msapr synth`, manifests, registry) changes these digests: a refactor must
leave them as they are, and a deliberate format change updates them here, with the reason in
its commit.

Two digests. ``content``: every tar member's name and every label JSON byte for byte, plus
every manifest, registry and rejects row (image hashes left out): it depends only on msapr
and numpy. ``files``: the sha256 of every shard file's bytes, which also depends on the
image encoder (Pillow's libjpeg), so it is compared only with the Pillow version it was
recorded with. (Manifest files' bytes name the absolute source folder, a temporary one
here, so their rows are pinned, not their bytes.)

History: recorded on 2026-12-16 before the layering refactor, then updated once by it: pose
math moved from torch to numpy (readers and `synth` must not import torch), and numpy's
float64 square root is correctly rounded where torch's vectorised one is not. Every key,
order, shard cut, image and column stayed the same; 7 pose fields of 66 rows moved by 1 to
3 ulp (at most 2.2e-16 in a quaternion component, 5.3e-15 m in a position). Then, for
readers that fetch a sample at its place in the shard (schema version 2), manifest rows
gained ``offset`` and ``size`` (where each image's bytes lie): ``content`` changed by those
two columns alone (without them it is the previous digest, 660dbe00...cb30), ``files`` not
at all (the shards are byte for byte the same).
"""

from __future__ import annotations

import hashlib
import json
import tarfile
from pathlib import Path

import PIL
import pyarrow.parquet as pq
import pytest
from msapr.pipeline.pack import PackOptions, pack
from msapr.pipeline.sources import SourceOptions
from msapr.synth import write_dataset

GOLDEN_CONTENT = "60bd4ae9ef2fbebe54948f3c900ba608b46af0ed86c21dda55accf05afee31ee"
GOLDEN_FILES = "925756ff4d4721e31acf4529705b78d7940df43cc06587555ef270506bbc1a37"
RECORDED_WITH = {"pillow": "13.0.0"}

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
                        content.update(tar.extractfile(m).read())
        elif p.suffix == ".parquet":
            rows = pq.read_table(p).to_pylist()
            for row in rows:
                row.pop("sha256", None)
            content.update(json.dumps(rows, sort_keys=True).encode())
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
    versions = {"pillow": PIL.__version__}
    _, files = _digests(golden_pack)
    if versions != RECORDED_WITH:
        pytest.skip(f"file bytes were recorded with {RECORDED_WITH}, this is {versions}")
    assert files == GOLDEN_FILES, f"pack bytes changed: {files}"
