"""Cambridge Landmarks, unpacked or as the official zip per scene.

Layout (docs/reference.md "Dataset formats")::

    <Scene>/dataset_train.txt, dataset_test.txt
        Visual Landmark Dataset V1
        ImageFile, Camera Position [X Y Z W P Q R]
        <blank>
        seq1/frame00001.png X Y Z W P Q R
    <Scene>/seq1/frame00001.png

``X Y Z`` is the camera centre in world coordinates; ``W P Q R`` the world-to-camera
rotation as a quaternion, scalar first. The reader keeps the centre and inverts the
rotation (camera-to-world, ``w >= 0``).
"""

from __future__ import annotations

import math
from pathlib import Path, PurePosixPath

import numpy as np
from msapr.geometry.checks import check_quaternions
from msapr.geometry.pose import quat_c2w_from_w2c
from msapr.pipeline.sources.base import Layout, Record, SourceResult
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.faults import Faults, at
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.records import Row, keep_good, to_records
from msapr.pipeline.sources.scenefolders import detect_scene, load_scenes, resolve_scene_format
from msapr.pipeline.sources.tree import Tree

FORMAT = "cambridge"
OPTIONS = ("scenes", "poses_only")  # SourceOptions fields this reader uses (besides name, on_error)
DESCRIPTION = ("a Cambridge Landmarks scene folder or zip (dataset_train.txt, dataset_test.txt), "
               "or a root of them")
SPLIT_FILES = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
MARKERS = tuple(SPLIT_FILES.values())
HEADER_LINES = 3


def detect(path: Path) -> Layout | None:
    """``path`` as one Cambridge Landmarks scene (folder or zip), else ``None``."""
    return detect_scene(FORMAT, MARKERS, path)


def resolve(path: Path) -> Layout:
    """``cambridge:PATH``: one scene, or a root of them."""
    return resolve_scene_format(FORMAT, MARKERS, path)


def load(layout: Layout, options: SourceOptions) -> SourceResult:
    return load_scenes(layout, options, FORMAT, MARKERS, read_scene)


def _parse_line(tokens: list[str]) -> list[float] | None:
    if len(tokens) != 8:
        return None
    try:
        values = [float(t) for t in tokens[1:]]
    except ValueError:
        return None
    return values if all(map(math.isfinite, values)) else None


def _diagnose_line(tokens: list[str]) -> str:
    if len(tokens) != 8:
        return f"expected an image path and 7 numbers (X Y Z W P Q R), found {len(tokens)} fields"
    for t in tokens[1:]:
        try:
            v = float(t)
        except ValueError:
            return f"{t!r} is not a number"
        if not math.isfinite(v):
            return f"{t} in the pose: not a finite number"
    return "malformed line"


def read_scene(tree: Tree, dataset: str, faults: Faults, poses_only: bool = False) -> list[Record]:
    """All usable images of one scene; each split file's poses converted in one batch
    (``poses_only``: listed images that are absent too)."""
    scene = tree.name
    seen: dict[str, str] = {}
    records: list[Record] = []
    for split, fname in SPLIT_FILES.items():
        if not tree.is_file(fname):
            raise SourceError(
                f"{tree.where(fname)}: missing; a Cambridge Landmarks scene lists its images "
                f"and poses in {' and '.join(SPLIT_FILES.values())}"
            )
        rows: list[Row] = []
        values: list[list[float]] = []
        lines = tree.read(fname).decode("utf-8", "replace").splitlines()
        for n, line in enumerate(lines, 1):
            tokens = line.split()
            if not tokens:
                continue
            parsed = _parse_line(tokens)
            if parsed is None and n <= HEADER_LINES:
                continue  # the header ("Visual Landmark Dataset V1", column names)
            where = at(tree.where(fname), n)
            image = tokens[0].removeprefix("./")
            source = f"{scene}/{image}"
            if parsed is None:
                faults.sample(where, _diagnose_line(tokens), source, scene)
                continue
            if image in seen:
                faults.sample(
                    where, f"{image} is listed again (first at {seen[image]})", source, scene
                )
                continue
            seen[image] = f"{fname}:{n}"
            if not poses_only:  # a trajectory needs no images
                reason = tree.image_fault(image)
                if reason is not None:
                    faults.sample(where, reason, source, scene)
                    continue
            p = PurePosixPath(image)
            seq = p.parent.as_posix() if p.parent.name else "main"
            path, member = tree.locate(image)
            rows.append(
                Row(scene, split, seq.replace("/", "-"), p.stem, source, path, member, where)
            )
            values.append(parsed)
        if not rows:
            continue
        arr = np.asarray(values, dtype=np.float64)
        quats, reasons, renormalised = check_quaternions(arr[:, 3:])
        keep = keep_good(rows, reasons, faults)
        faults.note_renormalised(rows, renormalised & keep)
        if not keep.any():
            continue
        rows = [r for r, k in zip(rows, keep, strict=True) if k]
        records += to_records(dataset, rows, arr[keep, :3], quat_c2w_from_w2c(quats[keep]))
    return records
