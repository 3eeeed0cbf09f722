"""Rendering along given camera poses: a synthetic twin of a real capture.

:func:`plan_trajectory` reads a trajectory (a 7Scenes or Cambridge scene or root holding its
split and pose files, the reference implementation's label CSVs, or a table of poses: any
file ``msapr pack`` reads, with its own reader and conventions, images not needed) and plans
a dataset that keeps its scenes, splits, sequences, frame order and **poses**: the written
files hold the given poses (positions to the bit, rotations to float64 rounding), so the
rendered world is built around the cameras instead of the cameras being moved into a world.

For each scene, in the poses' own world frame:

* **up** is the direction the cameras' x axes (image rows) are most nearly perpendicular to
  (hand-held and vehicle cameras hardly roll), nudged towards the mean of the cameras' -y
  axes where that alone leaves it open (cameras that all face one way);
* the floor lies ``EYE_HEIGHT`` below the cameras' median height, or lower where a camera
  would be closer than ``MIN_EYE`` to it;
* the floor's axes follow the principal directions of the camera centres.

That frame (a rotation and a shift, never a scale) is the world's own (indoor: y down, floor
``y = 0``; outdoor: z up), and the world is :func:`msapr.synth.scenes.build_scene` with a
:class:`~msapr.synth.scenes.Fit`: a room or plaza at least large enough to hold every camera
with the usual clearances. Sizes stay real: a 7Scenes trajectory a few metres across gets a
room, a Cambridge one 100 m long a plaza that long.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from msapr.geometry.pose import quat_to_matrix
from msapr.pipeline.sources import SourceError, SourceOptions, load_source
from msapr.pipeline.sources.base import Record, SourceResult
from msapr.pipeline.sources.faults import renormalised_note
from msapr.synth.plan import (
    MAX_SEQUENCES,
    WORLD,
    DatasetPlan,
    Layout,
    ScenePlan,
    SequencePlan,
    SynthError,
    sequence_folder,
)
from msapr.synth.scenes import Fit, WorldKind, build_scene

FORMATS = ("7scenes", "cambridge", "csv", "table")  # readers that can skip the images
EYE_HEIGHT: dict[WorldKind, float] = {"indoor": 1.6, "outdoor": 1.65}
MIN_EYE = 0.3  # no camera closer to the floor than this (metres)
MAX_FRAME = {"7scenes": 999_999, "cambridge": 99_999}  # frame-NNNNNN, frameNNNNN
# Rows a trajectory table may hold: each pose is an image to render, and the rows are held
# in memory before the first is written.
MAX_TRAJECTORY_ROWS = 100_000
_TRAILING = re.compile(r"(\d+)$")
_BAD_NAME = re.compile(r"[\\/:*?\"<>|\x00-\x1f]")


def _natural(name: str) -> list:
    """Sort key: digit runs compare as numbers (frame2 before frame10)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _numbers(names: Sequence[str], lo: int, hi: int) -> list[int] | None:
    """The names' trailing numbers when every name has one, all differ and lie in [lo, hi]."""
    found = [_TRAILING.search(n) for n in names]
    if not all(found):
        return None
    values = [int(m.group(1)) for m in found]  # type: ignore[union-attr]
    if len(set(values)) != len(values) or not all(lo <= v <= hi for v in values):
        return None
    return values


def world_frame(position: np.ndarray, orientation: np.ndarray,
                kind: WorldKind) -> tuple[np.ndarray, np.ndarray]:
    """The rigid transform (4, 4) from the poses' frame to the world's own axes, and the
    camera centres (N, 3) in those axes (see the module docstring).

    ``position`` (N, 3): camera centres; ``orientation`` (N, 4): w, x, y, z camera-to-world.
    """
    p = np.asarray(position, np.float64).reshape(-1, 3)
    r = quat_to_matrix(np.asarray(orientation, np.float64).reshape(-1, 4))
    right, down = r[..., 0], r[..., 1]
    prior = -down.mean(axis=0)
    norm = np.linalg.norm(prior)
    prior = prior / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])
    # Smallest eigenvector of the right axes' scatter, with a small pull towards the prior
    # that decides only where the scatter leaves a plane of candidates.
    m = right.T @ right / len(right) + 0.05 * (np.eye(3) - np.outer(prior, prior))
    up = np.linalg.eigh(m)[1][:, 0]
    up = up if up @ prior >= 0 else -up

    flat = (p - p.mean(axis=0)) - np.outer((p - p.mean(axis=0)) @ up, up)
    values, vectors = np.linalg.eigh(flat.T @ flat)
    a1 = vectors[:, 2] if values[2] > 1e-12 else r[0, :, 2] - (r[0, :, 2] @ up) * up
    if np.linalg.norm(a1) < 1e-6:  # a single camera looking straight up or down
        a1 = np.eye(3)[int(np.argmin(np.abs(up)))]
    a1 = a1 - (a1 @ up) * up
    a1 /= np.linalg.norm(a1)
    a1 = a1 if a1[np.argmax(np.abs(a1))] > 0 else -a1
    a2 = np.cross(up, a1)
    rows = [a1, -up, a2] if kind == "indoor" else [a1, a2, up]  # indoor y down; both det +1
    rot = np.stack(rows)

    height = p @ up
    floor = min(float(np.median(height)) - EYE_HEIGHT[kind], float(height.min()) - MIN_EYE)
    s1, s2 = p @ a1, p @ a2
    centre = ((s1.min() + s1.max()) / 2 * a1 + (s2.min() + s2.max()) / 2 * a2 + floor * up)
    to_render = np.eye(4)
    to_render[:3, :3] = rot
    to_render[:3, 3] = -rot @ centre
    return to_render, (p - centre) @ rot.T


def _load_trajectory(spec: str | Path, options: SourceOptions | None) -> SourceResult:
    """``spec`` read by its format's reader without looking for images, a table of at most
    :data:`MAX_TRAJECTORY_ROWS` rows."""
    options = dataclasses.replace(options or SourceOptions(), poses_only=True,
                                  max_rows=MAX_TRAJECTORY_ROWS)
    try:
        result = load_source(str(spec), options)
    except SourceError as e:
        raise SynthError(f"--trajectory {spec}: {e}") from e
    if result.format not in FORMATS:
        raise SynthError(
            f"--trajectory {spec}: a {result.format} source; trajectories are read from "
            f"{', '.join(FORMATS)} files (export the poses as a table, table:FILE)")
    return result


def read_trajectory(spec: str | Path, options: SourceOptions | None = None) -> list[Record]:
    """The poses of ``spec`` (``FORMAT:PATH`` or a path, as ``msapr pack`` takes it), read by
    its format's reader without looking for images."""
    return _load_trajectory(spec, options).records


def plan_trajectory(
    spec: str | Path,
    *,
    layout: Layout,
    every: int | Mapping[str, int] = 1,
    seed: int = 0,
    look_alike: bool = False,
    options: SourceOptions | None = None,
) -> DatasetPlan:
    """The plan of a dataset rendered along the poses of ``spec`` (module docstring).

    Per scene (in name order) and sequence, frames in their natural order (by the numbers in
    their names: capture order for 7Scenes, Cambridge and the reference CSVs) and every
    ``every``-th of them from the first. A sequence keeps its number (``seq-02``, ``seq4``)
    and a frame its number (``frame-000120``) where the names carry distinct numbers the
    layout can hold; otherwise they are numbered in order. A sequence with frames in both
    splits becomes two. ``every`` may also map each scene to its own step. ``options`` are
    the reader's (``convention``, ``quat_order``, ``position``, ``scenes``, ...).
    """
    if layout not in WORLD:
        raise SynthError(f"--layout {layout}: choose 7scenes or cambridge")
    steps = dict(every) if isinstance(every, Mapping) else {}
    for value in steps.values() if steps else [every]:
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            raise SynthError(f"--every {value}: give a whole number >= 1 (1: every pose)")
    if not (isinstance(seed, int) and seed >= 0):
        raise SynthError(f"--seed {seed}: use a non-negative integer")
    kind = WORLD[layout]
    by_scene: dict[str, dict[tuple[str, str], list[Record]]] = {}
    result = _load_trajectory(spec, options)
    for rec in result.records:
        by_scene.setdefault(rec.scene, {}).setdefault((rec.split, rec.seq), []).append(rec)
    if isinstance(every, Mapping) and set(steps) != set(by_scene):
        raise SynthError(f"every: give a step for each scene read ({', '.join(sorted(by_scene))})"
                         f", not for {', '.join(sorted(steps))}")
    scenes = []
    for index, name in enumerate(sorted(by_scene)):
        step = steps[name] if steps else every
        if not name or name in (".", "..") or name.startswith(".") or _BAD_NAME.search(name):
            raise SynthError(f"--trajectory {spec}: scene {name!r} cannot name a folder; "
                             "rename it in the file")
        groups = sorted(by_scene[name].items(),
                        key=lambda kv: (kv[0][0] != "train", _natural(kv[0][1]), kv[0][1]))
        if len(groups) > MAX_SEQUENCES:
            raise SynthError(f"--trajectory {spec}: scene {name} has {len(groups)} sequences; "
                             f"a dataset layout numbers at most {MAX_SEQUENCES}")
        every_record = [r for _, recs in groups for r in recs]
        to_render, cameras = world_frame(np.array([r.position for r in every_record]),
                                         np.array([r.orientation for r in every_record]), kind)
        world = build_scene(kind, seed, index, fit=Fit(cameras), look_alike=look_alike)
        seq_names = [seq for (_, seq) in (g for g, _ in groups)]
        numbers = _numbers(seq_names, 1, MAX_SEQUENCES) or list(range(1, len(groups) + 1))
        sequences = []
        for number, ((split, _), recs) in zip(numbers, groups, strict=True):
            recs = sorted(recs, key=lambda r: (_natural(r.frame), r.frame))
            first = 0 if layout == "7scenes" else 1
            ids = (_numbers([r.frame for r in recs], first, MAX_FRAME[layout])
                   or list(range(first, first + len(recs))))
            if ids[-1] > MAX_FRAME[layout]:
                raise SynthError(f"--trajectory {spec}: {name}/{recs[0].seq} has {len(recs)} "
                                 f"frames; the {layout} layout numbers at most "
                                 f"{MAX_FRAME[layout]}")
            kept = list(range(0, len(recs), step))
            stems = tuple(f"frame-{ids[i]:06d}" if layout == "7scenes" else f"frame{ids[i]:05d}"
                          for i in kept)
            sequences.append(SequencePlan(
                number, split, sequence_folder(layout, number), stems,  # type: ignore[arg-type]
                np.array([recs[i].position for i in kept], np.float64),
                np.array([recs[i].orientation for i in kept], np.float64)))
        scenes.append(ScenePlan(name, world, tuple(sequences), to_render))
    note = renormalised_note(result.dataset, result.renormalised)
    return DatasetPlan(layout, seed, tuple(scenes), () if note is None else (note,))
