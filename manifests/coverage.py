"""Coverage of a scene's test walks by its training walks, before any training.

For each test frame, the nearest training pose of its scene
(:meth:`msapr.manifests.baseline.TrainingPoses.nearest`, the oracle `msapr eval` reports):
how far (metres) and how turned (degrees) the closest training view is. Per test sequence
the median, 90th percentile and maximum of both. A test walk whose frames lie far from every
training view asks the model to extrapolate; `msapr map` prints this table before a GPU
hour is spent, and `msapr inspect --coverage` prints it for any pack.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from msapr.manifests.baseline import TrainingPoses
from msapr.manifests.io import column_array, read_pack
from msapr.storage.remote import RemotePath, location


@dataclass(frozen=True)
class WalkCoverage:
    """One test sequence's distances (``*_m``) and angles (``*_deg``) to the nearest
    training pose, over its ``frames`` frames."""

    dataset: str
    scene: str
    seq: str
    frames: int
    median_m: float
    p90_m: float
    max_m: float
    median_deg: float
    p90_deg: float
    max_deg: float

    def as_dict(self) -> dict:
        return asdict(self)


def walk_coverage(train: TrainingPoses, seqs: list[str], position: np.ndarray,
                  orientation: np.ndarray, dataset: str, scene: str) -> list[WalkCoverage]:
    """The coverage of each test sequence (``seqs`` per frame, with its poses)."""
    near = train.nearest(position, orientation)
    seqs_arr = np.asarray(seqs)
    out = []
    for seq in sorted(set(seqs)):
        m = seqs_arr == seq
        p, q = near.position_error[m], near.orientation_error[m]
        out.append(WalkCoverage(
            dataset, scene, seq, int(m.sum()), float(np.median(p)),
            float(np.percentile(p, 90)), float(p.max()), float(np.median(q)),
            float(np.percentile(q, 90)), float(q.max())))
    return out


def pack_coverage(root: Path | RemotePath | str, storage_options: dict | None = None
                  ) -> list[WalkCoverage]:
    """The coverage of every test sequence of the pack at ``root`` (scenes without test or
    training frames have none)."""
    root = location(root, storage_options)
    _, manifest = read_pack(root)
    ident = list(zip(manifest.column("dataset").to_pylist(),
                     manifest.column("scene").to_pylist(), strict=True))
    split = np.asarray(manifest.column("split").to_pylist())
    seq = manifest.column("seq").to_pylist()
    keys = manifest.column("key").to_pylist()
    pos, ori = column_array(manifest, "position"), column_array(manifest, "orientation")
    by_scene: dict[tuple[str, str], list[int]] = {}
    for i, s in enumerate(ident):
        by_scene.setdefault(s, []).append(i)
    out: list[WalkCoverage] = []
    for (dataset, scene), rows in sorted(by_scene.items()):
        rows_arr = np.asarray(rows)
        tr, te = rows_arr[split[rows_arr] == "train"], rows_arr[split[rows_arr] == "test"]
        if not len(tr) or not len(te):
            continue
        train = TrainingPoses([keys[i] for i in tr], pos[tr], ori[tr])
        out += walk_coverage(train, [seq[i] for i in te], pos[te], ori[te], dataset, scene)
    return out
