"""The scene registry: stable global scene ids and per-scene statistics (SCENES_SCHEMA).

A scene is identified by ``(dataset, scene)``. Its ``scene_id`` is its number within one pack
directory: once assigned it never changes while the scene stays in the pack, so packing
another dataset into the directory (or repacking this one) rewrites no existing shard. New
scenes take the next free numbers, in sorted scene order.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import pyarrow as pa
from msapr.manifests.schema import SCENES_SCHEMA


def assign_scene_ids(
    registry: pa.Table | None, dataset: str, scenes: Iterable[str]
) -> dict[str, int]:
    """Ids for ``dataset``'s scenes: a registered ``(dataset, scene)`` keeps its id, each new
    scene gets ``max(existing ids) + 1``, ``+ 2``, ... in sorted order."""
    known: dict[tuple[str, str], int] = {}
    if registry is not None:
        for d, s, i in zip(
            registry.column("dataset").to_pylist(),
            registry.column("scene").to_pylist(),
            registry.column("scene_id").to_pylist(),
            strict=True,
        ):
            known[(d, s)] = i
    next_id = max(known.values(), default=-1) + 1
    ids = {}
    for scene in sorted(set(scenes)):
        if (dataset, scene) in known:
            ids[scene] = known[(dataset, scene)]
        else:
            ids[scene] = next_id
            next_id += 1
    return ids


def registry_rows(dataset: str, scene_ids: dict[str, int], rows: Sequence[dict]) -> list[dict]:
    """One registry row per scene of ``dataset`` from its manifest rows.

    ``position_min/max/mean`` are over the scene's training samples (over all of its
    samples when it has none), so nothing computed from the registry sees test poses.
    """
    by_scene: dict[str, dict[str, list]] = {s: {"train": [], "test": []} for s in scene_ids}
    for r in rows:
        by_scene[r["scene"]][r["split"]].append(r["position"])
    out = []
    for scene, split_pos in sorted(by_scene.items()):
        pos = split_pos["train"] or split_pos["test"]
        p = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            continue  # a scene whose every sample was rejected does not enter the registry
        out.append(
            {
                "scene_id": scene_ids[scene],
                "dataset": dataset,
                "scene": scene,
                "n_train": len(split_pos["train"]),
                "n_test": len(split_pos["test"]),
                "position_min": p.min(axis=0).tolist(),
                "position_max": p.max(axis=0).tolist(),
                "position_mean": p.mean(axis=0).tolist(),
            }
        )
    return out


def replace_dataset(registry: pa.Table | None, dataset: str, rows: Sequence[dict]) -> pa.Table:
    """The registry with ``dataset``'s rows replaced by ``rows``, sorted by ``scene_id``."""
    kept = [] if registry is None else [r for r in registry.to_pylist() if r["dataset"] != dataset]
    table = pa.Table.from_pylist(kept + list(rows), schema=SCENES_SCHEMA)
    return table.sort_by("scene_id")
