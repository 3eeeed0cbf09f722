"""`inspect`: what a pack holds, per dataset, scene and split, from its tables alone.

Counts, shards (number, bytes on disk, samples per shard), stored image sizes and position
extents; nothing is decoded, so it is instant on any pack. ``verify`` checks the bytes.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
from msapr.manifests.confine import pack_member
from msapr.manifests.io import (
    manifest_rel,
    position_units,
    read_optional,
    read_pack,
    read_rejects,
    read_renormalised,
    read_source,
    shard_index,
)
from msapr.manifests.schema import MANIFEST_SCHEMA, SPLITS
from msapr.storage.remote import RemotePath, location


def inspect_pack(root: Path | RemotePath | str, storage_options: dict | None = None) -> dict:
    """A JSON-ready summary of the pack at ``root``::

        {"root", "totals": {datasets, scenes, samples, shards, bytes},
         "datasets": [{"dataset", "rejects", "format", "units", "scale_sources",
             "scenes": [{"scene", "scene_id",
             "splits": {"train"|"test": {"samples", "shards", "bytes",
                 "shard_samples": [min, max], "shard_bytes": [min, max],
                 "image_sizes": {"341x256": n}, "fields_of_view": {"57.36": n,
                 "unknown": n}, "position_min": [3], "position_max": [3],
                 "renormalised": n}}}]}]}

    ``renormalised``: samples whose label quaternion's norm was off 1 by more than print
    rounding (the reader normalised it). ``fields_of_view``: the images' horizontal fields of
    view in degrees (the manifests' ``hfov_deg``, to 2 decimals; ``unknown`` where none).

    ``units``: ``m``, or ``sfm`` for a dataset `msapr map` mapped without a scale;
    ``scale_sources``: for a mapped dataset, how each scene got its scale (else empty).

    ``bytes`` are the shard files' sizes on disk (None for a missing file); for a pack at a
    URL (read with ``storage_options``), the sizes its manifests' shard index records (no
    request per shard).
    """
    root = location(root, storage_options)
    scenes, manifest = read_pack(root)
    recorded = {}
    if isinstance(root, RemotePath):
        for dataset in sorted(set(scenes.column("dataset").to_pylist())):
            for split in SPLITS:
                path = root / manifest_rel(dataset, split)
                table = read_optional(path, MANIFEST_SCHEMA)
                if table is not None:
                    recorded.update({k: v.get("bytes") for k, v in
                                     shard_index(table, path).items()})
    groups: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for row in manifest.select(["dataset", "scene", "split", "shard", "key", "position", "width",
                                "height", "hfov_deg"]).to_pylist():
        groups[(row["dataset"], row["scene"], row["split"])].append(row)

    datasets: dict[str, dict] = {}
    totals = {"datasets": 0, "scenes": 0, "samples": 0, "shards": 0, "bytes": 0}
    for reg in sorted(scenes.to_pylist(), key=lambda r: (r["dataset"], r["scene"])):
        d = datasets.setdefault(reg["dataset"], {"dataset": reg["dataset"], "scenes": []})
        splits = {}
        for split in SPLITS:
            rows = groups.get((reg["dataset"], reg["scene"], split), [])
            if rows:
                splits[split] = _split_summary(root, rows, recorded)
                totals["samples"] += len(rows)
                totals["shards"] += splits[split]["shards"]
                totals["bytes"] += sum(b for b in [splits[split]["bytes"]] if b is not None)
        d["scenes"].append({"scene": reg["scene"], "scene_id": reg["scene_id"], "splits": splits})
        totals["scenes"] += 1
    for name, d in datasets.items():
        rejects = read_rejects(root, name)
        d["rejects"] = 0 if rejects is None else rejects.num_rows
        renorm = read_renormalised(root, name)
        source = read_source(root, name) or {}
        d["format"] = source.get("format")
        d["units"] = position_units(root, name)
        d["scale_sources"] = {sc: v.get("scale_source") for sc, v in sorted(
            ((source.get("capture") or {}).get("scenes") or {}).items())}
        for sc in d["scenes"]:
            for split, summary in sc["splits"].items():
                summary["renormalised"] = renorm.get((sc["scene"], split), 0)
    totals["datasets"] = len(datasets)
    return {"root": str(root), "totals": totals, "datasets": list(datasets.values())}


def _split_summary(root: Path | RemotePath, rows: list[dict], recorded: dict) -> dict:
    per_shard = Counter(r["shard"] for r in rows)
    first = {}  # each shard's first row's key, to name it
    for r in rows:
        first.setdefault(r["shard"], r["key"])
    sizes = {}
    for shard in per_shard:
        if isinstance(root, RemotePath):
            sizes[shard] = recorded.get(shard)
            continue
        p = pack_member(root, shard, manifest=root / manifest_rel(rows[0]["dataset"],
                                                                  rows[0]["split"]),
                        key=first[shard])
        sizes[shard] = p.stat().st_size if p.is_file() else None
    known = [s for s in sizes.values() if s is not None]
    pos = np.asarray([r["position"] for r in rows], dtype=np.float64)
    image_sizes = Counter(f"{r['width']}x{r['height']}" for r in rows)
    return {
        "samples": len(rows),
        "shards": len(per_shard),
        "bytes": sum(known) if len(known) == len(sizes) else None,
        "shard_samples": [min(per_shard.values()), max(per_shard.values())],
        "shard_bytes": [min(known), max(known)] if known else None,
        "image_sizes": dict(sorted(image_sizes.items())),
        "fields_of_view": dict(sorted(Counter(
            "unknown" if r["hfov_deg"] is None else f"{r['hfov_deg']:.2f}" for r in rows).items())),
        "position_min": pos.min(axis=0).tolist(),
        "position_max": pos.max(axis=0).tolist(),
    }
