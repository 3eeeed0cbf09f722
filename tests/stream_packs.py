"""Tiny packs written to the pack contract of DESIGN.md, for the stream's tests.

Written directly (tar members, manifests with MANIFEST_SCHEMA, registry with SCENES_SCHEMA)
so the stream's tests exercise exactly the documented layout, including layouts the packer
would never write (malformed shards, pickles).
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from msapr.manifests.schema import MANIFEST_SCHEMA, SCENES_SCHEMA
from PIL import Image


def pose_of(i: int) -> tuple[list[float], list[float]]:
    """A distinct, valid pose per sample number (position, w-first unit quaternion with
    w >= 0, as the pack contract says)."""
    a = 0.01 * i
    sign = 1.0 if np.cos(a) >= 0 else -1.0
    return [float(i), 0.5 * i, -0.25 * i], [sign * float(np.cos(a)), 0.0, 0.0,
                                            sign * float(np.sin(a))]


def image_of(i: int, w: int, h: int) -> np.ndarray:
    """An image whose pixels encode the sample number and position (for crop checks)."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([(x * 7 + i) % 256, (y * 11 + 3 * i) % 256, (x + y + 5 * i) % 256],
                    -1).astype(np.uint8)


def encode(img: np.ndarray, fmt: str = "jpg") -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format={"jpg": "JPEG", "png": "PNG", "webp": "WEBP"}[fmt],
                              **({"quality": 95} if fmt == "jpg" else {}))
    return buf.getvalue()


def add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = 0
    tar.addfile(info, io.BytesIO(data))


def write_pack(root: Path, scenes: dict[tuple[str, str], list[int]], *, split: str = "train",
               size: Callable[[int], tuple[int, int]] = lambda i: (24, 16), fmt: str = "jpg",
               start: int = 0, tamper: Callable[[str, dict[str, bytes]], dict] | None = None,
               hfov: Callable[[int], float | None] = lambda i: None) -> Path:
    """A pack at ``root``: for each (dataset, scene), shards of the given sample counts.

    Sample numbers run from ``start`` across the whole pack (distinct poses and images);
    ``size(i)`` gives sample ``i``'s stored ``(width, height)``. ``tamper(key, members)``
    may return other members for a sample (to write malformed shards); the manifest still
    lists the sample. ``hfov(i)``: the manifest's field of view of sample ``i`` (None: none).
    """
    root = Path(root)
    rows: dict[str, list[dict]] = {}
    where: dict[str, tuple[int, int]] = {}  # member name -> (offset of its bytes, size)
    registry = []
    i = start
    for scene_id, ((dataset, scene), counts) in enumerate(sorted(scenes.items())):
        positions = []
        for s, count in enumerate(counts):
            rel = f"shards/{dataset}/{scene}/{split}-{s:06d}.tar"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            with tarfile.open(root / rel, "w") as tar:
                for _ in range(count):
                    w, h = size(i)
                    key = f"{dataset}_{scene}_seq-{s:02d}_{i:06d}"
                    pos, ori = pose_of(i)
                    img = encode(image_of(i, w, h), fmt)
                    label = {"dataset": dataset, "scene": scene, "scene_id": scene_id,
                             "split": split, "seq": f"seq-{s:02d}", "position": pos,
                             "orientation": ori, "width": w, "height": h,
                             "source": f"{scene}/seq-{s:02d}/frame-{i:06d}.png"}
                    members = {fmt: img, "json": json.dumps(label).encode()}
                    if tamper is not None:
                        members = tamper(key, members)
                    for ext, data in members.items():
                        add_member(tar, f"{key}.{ext}", data)
                    rows.setdefault(dataset, []).append({
                        "key": key, "shard": rel, "member": f"{key}.{fmt}",
                        "dataset": dataset, "scene": scene,
                        "scene_id": scene_id, "split": split, "seq": f"seq-{s:02d}",
                        "position": pos, "orientation": ori, "width": w, "height": h,
                        "sha256": hashlib.sha256(img).hexdigest(), "source": label["source"],
                        "hfov_deg": hfov(i)})
                    positions.append(pos)
                    i += 1
            with tarfile.open(root / rel) as tar:  # where each member's bytes landed
                where.update({m.name: (m.offset_data, m.size) for m in tar.getmembers()})
        p = np.asarray(positions or [[0.0, 0.0, 0.0]])
        registry.append({"scene_id": scene_id, "dataset": dataset, "scene": scene,
                         "n_train": sum(counts) if split == "train" else 0,
                         "n_test": sum(counts) if split == "test" else 0,
                         "position_min": p.min(0).tolist(), "position_max": p.max(0).tolist(),
                         "position_mean": p.mean(0).tolist()})
    (root / "manifests").mkdir(parents=True, exist_ok=True)
    for r in rows.values():
        for row in r:
            row["offset"], row["size"] = where.get(row.pop("member"), (0, 0))
    for dataset, r in rows.items():
        pq.write_table(pa.Table.from_pylist(r, schema=MANIFEST_SCHEMA),
                       root / "manifests" / f"{dataset}-{split}.parquet")
    pq.write_table(pa.Table.from_pylist(registry, schema=SCENES_SCHEMA), root / "scenes.parquet")
    return root
