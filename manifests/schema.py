"""The Parquet schemas of a pack: per-split manifests and the scene registry.

A pack directory holds::

    DIR/shards/<dataset>/<scene>/<split>-NNNNNN.tar   webdataset shards, one set per scene
    DIR/manifests/<dataset>-<split>.parquet           one row per sample (MANIFEST_SCHEMA)
    DIR/scenes.parquet                                 the scene registry (SCENES_SCHEMA)
    DIR/rejects/<dataset>.parquet                      samples skipped with --on-error skip
                                                      (REJECTS_SCHEMA)

Every file's schema metadata carries the pose convention and the msapr version.
"""

from __future__ import annotations

from collections import Counter

import pyarrow as pa
from msapr.config.version import MSAPR_VERSION
from msapr.geometry.pose import POSE_CONVENTION

# 2: manifests record where each image's bytes lie in its shard (offset, size).
SCHEMA_VERSION = "2"
SPLITS = ("train", "test")
# Columns added to a schema after its version was written: nullable, and a file without one
# (written by an earlier msapr of the same version) reads as if it were all null.
OPTIONAL_COLUMNS = frozenset({"hfov_deg"})


def is_field_of_view(deg):
    """Whether ``deg`` (a number, or elementwise an array) is a usable ``hfov_deg``: a
    horizontal field of view in (0, 180) degrees (NaN is not)."""
    return (deg > 0) & (deg < 180)


def metadata() -> dict[bytes, bytes]:
    return {
        b"msapr.pose_convention": POSE_CONVENTION.encode(),
        b"msapr.version": MSAPR_VERSION.encode(),
        b"msapr.schema_version": SCHEMA_VERSION.encode(),
    }


MANIFEST_SCHEMA = pa.schema(
    [
        pa.field("key", pa.string(), nullable=False),  # webdataset key, no dot, unique in pack
        pa.field("shard", pa.string(), nullable=False),  # path relative to the pack root
        # The image member's bytes are shard[offset : offset + size]; its tar header is the
        # 512 bytes before, and the label member follows it.
        pa.field("offset", pa.int64(), nullable=False),
        pa.field("size", pa.int64(), nullable=False),
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("scene", pa.string(), nullable=False),
        pa.field("scene_id", pa.int32(), nullable=False),  # stable number within this pack
        pa.field("split", pa.string(), nullable=False),  # train | test
        pa.field("seq", pa.string(), nullable=False),
        pa.field("position", pa.list_(pa.float64(), 3), nullable=False),  # camera centre, world
        pa.field("orientation", pa.list_(pa.float64(), 4), nullable=False),  # w,x,y,z c2w
        pa.field("width", pa.int32(), nullable=False),  # stored image size
        pa.field("height", pa.int32(), nullable=False),
        # The image's horizontal field of view (degrees; pinhole, principal point at the
        # centre) where its dataset's files say it or `pack --hfov` did; null: unknown.
        pa.field("hfov_deg", pa.float64(), nullable=True),
        pa.field("sha256", pa.string(), nullable=False),  # of the stored image bytes
        pa.field("source", pa.string(), nullable=False),  # original path, relative to its root
    ],
    metadata=metadata(),
)

SCENES_SCHEMA = pa.schema(
    [
        pa.field("scene_id", pa.int32(), nullable=False),
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("scene", pa.string(), nullable=False),
        pa.field("n_train", pa.int64(), nullable=False),
        pa.field("n_test", pa.int64(), nullable=False),
        pa.field("position_min", pa.list_(pa.float64(), 3), nullable=False),
        pa.field("position_max", pa.list_(pa.float64(), 3), nullable=False),
        pa.field("position_mean", pa.list_(pa.float64(), 3), nullable=False),
    ],
    metadata=metadata(),
)

REJECTS_SCHEMA = pa.schema(
    [
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("source", pa.string(), nullable=False),  # as in a manifest's `source`
        pa.field("reason", pa.string(), nullable=False),  # names the file/line and the fault
    ],
    metadata=metadata(),
)


def registry_problems(rows: list[dict]) -> list[str]:
    """What makes a scene registry's rows (SCENES_SCHEMA) unusable, empty when nothing: a
    ``scene_id`` used by more than one scene, a ``(dataset, scene)`` registered twice."""
    out = [f"scene_id {i} is used by {n} scenes"
           for i, n in Counter(r["scene_id"] for r in rows).items() if n > 1]
    if len({(r["dataset"], r["scene"]) for r in rows}) != len(rows):
        out.append("a (dataset, scene) is registered twice")
    return out
