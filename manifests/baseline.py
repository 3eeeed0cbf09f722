"""The do-nothing baseline every report carries: one constant pose per scene.

For each scene the baseline predicts the mean of its training camera centres and the
**chordal L2 mean** of its training rotations (:func:`msapr.geometry.pose.chordal_mean_quat`:
the rotation nearest, in Frobenius norm, to the sum of the rotation matrices). A model
whose median errors are not well below this baseline's has learned nothing about the images.

The training poses come from the pack's manifests (``DIR/manifests/<dataset>-train.parquet``),
all of the train split (the validation frames carved out during training included).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from msapr.config.errors import MsaprError
from msapr.geometry.pose import chordal_mean_quat, orientation_error_deg, position_error
from msapr.manifests.io import column_array, rows_of_scenes


@dataclass(frozen=True)
class SceneBaseline:
    """The constant pose predicted for one scene: camera centre (3,) in metres and the
    camera-to-world orientation (4,) as a canonical w-first quaternion."""

    position: np.ndarray
    orientation: np.ndarray
    n_train: int

    def errors(self, position_gt: np.ndarray, orientation_gt: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Per-image (position m, orientation deg) errors of this constant prediction."""
        n = len(position_gt)
        return (
            position_error(np.tile(self.position, (n, 1)), position_gt),
            orientation_error_deg(np.tile(self.orientation, (n, 1)), orientation_gt),
        )


def fit_baseline(position: np.ndarray, orientation: np.ndarray) -> SceneBaseline:
    """The baseline of one scene from its training poses ``(N, 3)``, ``(N, 4)``."""
    position = np.asarray(position, np.float64)
    return SceneBaseline(position.mean(axis=0), chordal_mean_quat(orientation), len(position))


def baselines_from_packs(
    packs: Sequence[Path], scenes: Iterable[tuple[str, str]]
) -> dict[tuple[str, str], SceneBaseline]:
    """Fit the baseline of each ``(dataset, scene)`` from the packs' training manifests.

    A scene with no training rows in any pack is an error (a report without its baseline
    would mislead).
    """
    wanted = sorted(set(scenes))
    rows = rows_of_scenes(packs, wanted, "train")
    pos, ori = column_array(rows, "position"), column_array(rows, "orientation")
    ident = list(zip(rows.column("dataset").to_pylist(), rows.column("scene").to_pylist(),
                     strict=True))
    index: dict[tuple[str, str], list[int]] = {}
    for i, s in enumerate(ident):
        index.setdefault(s, []).append(i)
    missing = [s for s in wanted if s not in index]
    if missing:
        raise MsaprError(
            "no training poses for the baseline of "
            + ", ".join(f"{d}/{s}" for d, s in missing)
            + f" in the train manifests of {', '.join(str(p) for p in packs)}; pass (also) the "
            "pack that holds these scenes' train split"
        )
    return {s: fit_baseline(pos[index[s]], ori[index[s]]) for s in wanted}
