"""What a synthetic dataset holds: scene names, sequences, splits, file names and exact poses.

:func:`plan_dataset` decides everything :func:`msapr.synth.write_dataset` renders,
without rendering, so tests can compare what a reader returns with the poses the images were
rendered from. The same arguments always give the same plan.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from msapr.config.choices import Layout, Split
from msapr.config.errors import MsaprError
from msapr.geometry.pose import c2w_matrix
from msapr.synth.camera_paths import sequence_poses
from msapr.synth.scenes import Scene, WorldKind, build_scene

WORLD: dict[str, WorldKind] = {"7scenes": "indoor", "cambridge": "outdoor", "capture": "indoor"}
MAX_SCENES = 100
MAX_SEQUENCES = 99  # 7Scenes numbers sequences with two digits (seq-01 .. seq-99)
MAX_FRAMES = 99_999  # Cambridge numbers frames with five digits from frame00001


class SynthError(MsaprError):
    """A synthetic dataset that cannot be made as asked; names the option."""


@dataclass(frozen=True, eq=False)
class SequencePlan:
    """One sequence: its 1-based ``number``, split, folder and frame file stems, and poses.

    ``position`` (F, 3): camera centres in world coordinates (m); ``orientation`` (F, 4): unit
    quaternions (w, x, y, z), w >= 0, of the camera-to-world rotations.
    """

    number: int
    split: Split
    folder: str
    frames: tuple[str, ...]
    position: np.ndarray
    orientation: np.ndarray

    def c2w(self) -> np.ndarray:
        """(F, 4, 4) camera-to-world matrices: exactly what the renderer and 7Scenes files use."""
        return c2w_matrix(self.position, self.orientation)


@dataclass(frozen=True, eq=False)
class ScenePlan:
    """One scene's world and sequences. ``to_render`` (4, 4), when set, is the rigid transform
    from the poses' world frame to the world's own axes (a scene built around a given
    trajectory): images are rendered from ``to_render @ c2w``, the files keep ``c2w``."""

    name: str
    scene: Scene
    sequences: tuple[SequencePlan, ...]
    to_render: np.ndarray | None = None


@dataclass(frozen=True)
class PlannedFrame:
    """One image as a reader should report it; ``source`` is its path relative to the root."""

    scene: str
    split: Split
    seq: str
    frame: str
    source: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]


@dataclass(frozen=True, eq=False)
class DatasetPlan:
    layout: Layout
    seed: int
    scenes: tuple[ScenePlan, ...]
    notes: tuple[str, ...] = ()  # what reading the poses changed, for the user to see

    @property
    def num_frames(self) -> int:
        return sum(len(s.frames) for sc in self.scenes for s in sc.sequences)

    def image_name(self, stem: str) -> str:
        return f"{stem}.color.png" if self.layout == "7scenes" else f"{stem}.png"  # capture too

    def frames(self) -> Iterator[PlannedFrame]:
        """Every image in scene, sequence, frame order."""
        for sc in self.scenes:
            for seq in sc.sequences:
                for i, stem in enumerate(seq.frames):
                    yield PlannedFrame(
                        sc.name,
                        seq.split,
                        seq.folder,
                        stem,
                        f"{sc.name}/{seq.folder}/{self.image_name(stem)}",
                        tuple(float(v) for v in seq.position[i]),
                        tuple(float(v) for v in seq.orientation[i]),
                    )


def scene_names(layout: Layout, count: int) -> list[str]:
    """``room00, room01, ...`` (7Scenes style, lower case) or ``Plaza00, ...`` (Cambridge)."""
    stem = "Plaza" if layout == "cambridge" else "room"
    return [f"{stem}{i:02d}" for i in range(count)]


def sequence_folder(layout: Layout, number: int) -> str:
    if layout == "capture":
        return f"walk-{number:02d}"
    return f"seq-{number:02d}" if layout == "7scenes" else f"seq{number}"


def frame_stem(layout: Layout, index: int) -> str:
    """7Scenes counts frames from frame-000000, Cambridge from frame00001, a capture from
    000000 (a video's frame index)."""
    if layout == "capture":
        return f"{index:06d}"
    return f"frame-{index:06d}" if layout == "7scenes" else f"frame{index + 1:05d}"


def _require(ok: bool, option: str, value, what: str) -> None:
    if not ok:
        raise SynthError(f"{option} {value}: {what}")


def plan_dataset(
    *,
    layout: Layout,
    scenes: int = 3,
    train_seqs: int = 2,
    test_seqs: int = 1,
    frames: int = 50,
    seed: int = 0,
    look_alike: bool = False,
) -> DatasetPlan:
    """The plan of the dataset ``write_dataset`` makes with the same arguments.

    Each scene has ``train_seqs`` training sequences numbered 1.. and then ``test_seqs`` test
    sequences, each of ``frames`` frames. Scene ``i`` and sequence ``k`` depend only on
    ``(seed, layout, i, k)``: adding scenes, sequences or frames leaves the others' worlds and
    paths unchanged (more frames sample the same path more densely). ``look_alike``: all
    scenes take their colours from one hue (:func:`msapr.synth.scenes.build_scene`).
    """
    _require(layout in WORLD, "--layout", layout, "choose 7scenes or cambridge")
    _require(
        isinstance(scenes, int) and 1 <= scenes <= MAX_SCENES,
        "--scenes",
        scenes,
        f"give between 1 and {MAX_SCENES} scenes",
    )
    _require(
        isinstance(train_seqs, int) and train_seqs >= 1,
        "--train-seqs",
        train_seqs,
        "give at least one training sequence",
    )
    _require(
        isinstance(test_seqs, int) and test_seqs >= 0,
        "--test-seqs",
        test_seqs,
        "give zero or more test sequences",
    )
    _require(
        train_seqs + test_seqs <= MAX_SEQUENCES,
        "--train-seqs + --test-seqs",
        train_seqs + test_seqs,
        f"at most {MAX_SEQUENCES} sequences per scene",
    )
    _require(
        isinstance(frames, int) and 1 <= frames <= MAX_FRAMES,
        "--frames",
        frames,
        f"give between 1 and {MAX_FRAMES} frames per sequence",
    )
    _require(isinstance(seed, int) and seed >= 0, "--seed", seed, "use a non-negative integer")
    kind = WORLD[layout]
    plans = []
    for i, name in enumerate(scene_names(layout, scenes)):
        scene = build_scene(kind, seed, i, look_alike=look_alike)
        seqs = []
        for k in range(1, train_seqs + test_seqs + 1):
            position, orientation = sequence_poses(scene, seed, k, frames)
            seqs.append(
                SequencePlan(
                    k,
                    "train" if k <= train_seqs else "test",
                    sequence_folder(layout, k),
                    tuple(frame_stem(layout, f) for f in range(frames)),
                    position,
                    orientation,
                )
            )
        plans.append(ScenePlan(name, scene, tuple(seqs)))
    return DatasetPlan(layout, seed, tuple(plans))
