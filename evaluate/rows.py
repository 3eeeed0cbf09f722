"""The manifest rows of the evaluated scenes, read (and schema-checked) through
:mod:`msapr.manifests.io`."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from msapr.evaluate.predictions import column_array
from msapr.manifests.io import read_manifests, read_scenes


def scene_rows(packs: Sequence[Path], scenes: Iterable[tuple[str, str]], split: str
               ) -> pa.Table:
    """Every manifest row (MANIFEST_SCHEMA) of ``split`` whose ``(dataset, scene)`` is in
    ``scenes``, from every pack that has it, in pack then manifest order."""
    wanted = set(scenes)
    tables = []
    for pack in packs:
        in_pack = set(read_scenes(pack).column("dataset").to_pylist())
        datasets = sorted({d for d, _ in wanted} & in_pack)
        if not datasets:
            continue
        t = read_manifests(pack, datasets=datasets, splits=[split])
        names = {f"{d}\x00{s}" for d, s in wanted}
        ident = pc.binary_join_element_wise(t["dataset"], t["scene"], "\x00")
        tables.append(t.filter(pc.is_in(ident, pa.array(sorted(names)))))
    if not tables:
        from msapr.manifests.schema import MANIFEST_SCHEMA

        return MANIFEST_SCHEMA.empty_table()
    return pa.concat_tables(tables)


def positions_by_scene(rows: pa.Table) -> dict[tuple[str, str], np.ndarray]:
    """``(dataset, scene) -> (N, 3)`` camera centres of ``rows``."""
    pos = column_array(rows, "position")
    ident = list(zip(rows.column("dataset").to_pylist(), rows.column("scene").to_pylist(),
                     strict=True))
    out: dict[tuple[str, str], list[int]] = {}
    for i, s in enumerate(ident):
        out.setdefault(s, []).append(i)
    return {s: pos[idx] for s, idx in out.items()}
