"""The two references every report carries, both from a scene's training poses alone.

* The **mean-pose baseline** (:class:`SceneBaseline`): one constant pose per scene, the mean
  of its training camera centres and the **chordal L2 mean** of its training rotations
  (:func:`msapr.geometry.pose.chordal_mean_quat`: the rotation nearest, in Frobenius norm, to
  the sum of the rotation matrices). A model whose median errors are not well below this
  baseline's has learned nothing about the images.
* The **nearest training pose** (:meth:`TrainingPoses.nearest`): an oracle that knows each
  test image's true pose and answers with the training pose closest to it (distance in
  position over the scene's spread plus angle over its angular spread). It is what a model
  that only recognised its training views could score at best, so it says how far a test
  walk leaves the training coverage: a scene whose nearest training pose is far off asks the
  model to interpolate or extrapolate, not to recognise.

The training poses come from the pack's manifests (``DIR/manifests/<dataset>-train.parquet``),
all of the train split (the validation frames carved out during training included).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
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


@dataclass(frozen=True)
class NearestPoses:
    """For M query poses, the nearest training pose of their scene: its row ``index (M,)``
    in :class:`TrainingPoses`, its sample ``key [M]`` and its errors against the query,
    ``position_error (M,)`` metres and ``orientation_error (M,)`` degrees."""

    index: np.ndarray
    key: list[str]
    position_error: np.ndarray
    orientation_error: np.ndarray


@dataclass(frozen=True)
class TrainingPoses:
    """One scene's training poses: sample keys ``[N]``, camera centres ``(N, 3)`` metres and
    camera-to-world quaternions ``(N, 4)`` w-first (the project convention)."""

    key: list[str]
    position: np.ndarray
    orientation: np.ndarray

    def baseline(self) -> SceneBaseline:
        """The scene's mean-pose baseline."""
        return fit_baseline(self.position, self.orientation)

    def spread(self) -> tuple[float, float]:
        """The scene's scale: the baseline's median position (m) and orientation (deg)
        errors on the training poses themselves (1 where a spread is 0: one training pose,
        or a camera that never moves or turns)."""
        p, q = self.baseline().errors(self.position, self.orientation)
        sp, sq = float(np.median(p)), float(np.median(q))
        return (sp if sp > 0 else 1.0), (sq if sq > 0 else 1.0)

    def nearest(self, position: np.ndarray, orientation: np.ndarray,
                chunk: int = 256) -> NearestPoses:
        """For each query pose ``(M, 3)``, ``(M, 4)``, the training pose minimising
        ``position distance / spread_p + angle / spread_q`` (:meth:`spread`); ties go to the
        first training row. Memory ``chunk x N`` per step (arrays of up to 60 MB for 7000
        training poses), so large scenes are fine."""
        position = np.asarray(position, np.float64).reshape(-1, 3)
        orientation = np.asarray(orientation, np.float64).reshape(-1, 4)
        if not len(self.key):
            raise ValueError("no training poses to search")
        sp, sq = self.spread()
        index = np.empty(len(position), np.int64)
        for a in range(0, len(position), chunk):
            dp = position_error(position[a:a + chunk, None], self.position[None])
            dq = orientation_error_deg(orientation[a:a + chunk, None], self.orientation[None])
            index[a:a + chunk] = (dp / sp + dq / sq).argmin(axis=1)
        return NearestPoses(
            index, [self.key[i] for i in index],
            position_error(self.position[index], position),
            orientation_error_deg(self.orientation[index], orientation))


def training_poses_from_packs(
    packs: Sequence[Path], scenes: Iterable[tuple[str, str]]
) -> dict[tuple[str, str], TrainingPoses]:
    """The training poses of each ``(dataset, scene)`` from the packs' training manifests.

    A scene with no training rows in any pack is an error (a report without its references
    would mislead).
    """
    wanted = sorted(set(scenes))
    return training_poses_of_rows(rows_of_scenes(packs, wanted, "train"), wanted, packs)


def training_poses_of_rows(
    rows: pa.Table, scenes: Iterable[tuple[str, str]], packs: Sequence[Path]
) -> dict[tuple[str, str], TrainingPoses]:
    """:func:`training_poses_from_packs` from the train manifest rows ``rows`` of ``packs``
    already read (:func:`msapr.manifests.io.rows_of_scenes`)."""
    wanted = sorted(set(scenes))
    pos, ori = column_array(rows, "position"), column_array(rows, "orientation")
    keys = rows.column("key").to_pylist()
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
    return {s: TrainingPoses([keys[i] for i in index[s]], pos[index[s]], ori[index[s]])
            for s in wanted}


def baselines_from_packs(
    packs: Sequence[Path], scenes: Iterable[tuple[str, str]]
) -> dict[tuple[str, str], SceneBaseline]:
    """Fit the baseline of each ``(dataset, scene)`` from the packs' training manifests (an
    error for a scene without training rows, as :func:`training_poses_from_packs`)."""
    return {s: t.baseline() for s, t in training_poses_from_packs(packs, scenes).items()}
