"""Microsoft 7Scenes, unpacked or as the official zips.

Layout (docs/reference.md "Dataset formats")::

    <scene>/TrainSplit.txt, TestSplit.txt      lines "sequence1", "sequence2", ...
    <scene>/seq-01/frame-000000.color.png      640x480 RGB
    <scene>/seq-01/frame-000000.pose.txt       4x4 camera-to-world matrix, 4 rows of 4 numbers

A sequence may be a folder ``seq-01/`` or still its zip ``seq-01.zip``; a scene may be a
folder or its zip ``chess.zip``. Each pose's rotation block is projected to the nearest
rotation (SVD) before it becomes a quaternion, since the stored ones are not exactly
orthonormal.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
from msapr.geometry.checks import check_c2w_matrices
from msapr.geometry.pose import pose_from_c2w_matrix
from msapr.pipeline.sources.base import Layout, Record, SourceResult
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.faults import Faults, at
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.records import Row, keep_good, to_records
from msapr.pipeline.sources.scenefolders import detect_scene, load_scenes, resolve_scene_format
from msapr.pipeline.sources.tree import Tree, outside_reason

FORMAT = "7scenes"
# The dataset's documented calibration: focal length 585 px, principal point (320, 240), for
# its 640x480 images: a horizontal field of view of 2 atan(320 / 585) = 57.36 degrees.
HFOV_DEG = math.degrees(2 * math.atan(320 / 585))
OPTIONS = ("scenes", "poses_only")  # SourceOptions fields this reader uses (besides name, on_error)
DESCRIPTION = "a 7Scenes scene folder or zip (TrainSplit.txt, TestSplit.txt), or a root of them"
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
MARKERS = tuple(SPLIT_FILES.values())
_SPLIT_LINE = re.compile(r"^(?:sequence|seq-?)(\d+)$", re.IGNORECASE)
_FRAME_FILE = re.compile(r"^(frame-\d+)\.(color\.png|pose\.txt)$")


def detect(path: Path) -> Layout | None:
    """``path`` as one 7Scenes scene (folder or zip), else ``None``."""
    return detect_scene(FORMAT, MARKERS, path)


def resolve(path: Path) -> Layout:
    """``7scenes:PATH``: one scene, or a root of them."""
    return resolve_scene_format(FORMAT, MARKERS, path)


def load(layout: Layout, options: SourceOptions) -> SourceResult:
    return load_scenes(layout, options, FORMAT, MARKERS, read_scene)


def _split_sequences(tree: Tree, faults: Faults) -> list[tuple[str, str]]:
    """``(split, seq)`` pairs from the scene's split files, each sequence at most once."""
    scene = tree.name
    seen: dict[str, str] = {}
    out: list[tuple[str, str]] = []
    for split, fname in SPLIT_FILES.items():
        if not tree.is_file(fname):
            raise SourceError(
                f"{tree.where(fname)}: missing; a 7Scenes scene lists its sequences in "
                f"{' and '.join(SPLIT_FILES.values())}"
            )
        lines = tree.read(fname).decode("utf-8", "replace").splitlines()
        for n, line in enumerate(lines, 1):
            text = line.strip()
            if not text:
                continue
            where, source = at(tree.where(fname), n), f"{scene}/{fname}:{n}"
            m = _SPLIT_LINE.match(text)
            if m is None:
                reason = f"{text!r} is not a sequence name like 'sequence1'"
                faults.sample(where, reason, source, scene)
                continue
            seq = f"seq-{int(m.group(1)):02d}"
            if seq in seen:
                faults.sample(
                    where,
                    f"{text} is listed again (first at {seen[seq]}): its frames would be "
                    "duplicated",
                    source,
                    scene,
                )
                continue
            entries = tree.entries()
            if entries.get(seq) is not True and entries.get(f"{seq}.zip") is not False:
                faults.sample(
                    where,
                    f"names {text}, but the scene has no {seq}/ folder or {seq}.zip",
                    source,
                    scene,
                )
                continue
            if not _frame_ids(_sequence_tree(tree, seq)):
                faults.sample(where, f"names {text}, but {seq} holds no frames", source, scene)
                continue
            seen[seq] = f"{fname}:{n}"
            out.append((split, seq))
    return out


def _sequence_tree(tree: Tree, seq: str) -> Tree:
    if tree.entries().get(seq) is True:
        return tree.sub(seq)
    inner = tree.zip(f"{seq}.zip")
    # The sequence zip holds seq-XX/frame-*, or the frames at its top.
    return inner.sub(seq) if inner.entries().get(seq) is True else inner


def _frame_ids(seq_tree: Tree) -> dict[str, set[str]]:
    """``frame-NNNNNN`` -> which of its ``color.png`` / ``pose.txt`` files exist."""
    kinds: dict[str, set[str]] = {}
    for fname, is_dir in seq_tree.entries().items():
        m = None if is_dir else _FRAME_FILE.match(fname)
        if m:
            kinds.setdefault(m.group(1), set()).add(m.group(2))
    return kinds


def _parse_pose(text: str) -> list[float] | None:
    tokens = text.split()
    if len(tokens) != 16:
        return None
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        return None
    return values if all(map(math.isfinite, values)) else None


def _diagnose_pose(text: str) -> tuple[int | None, str]:
    """Where and why a pose file is not 4 rows of 4 finite numbers."""
    rows = [(n, line.split()) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if not rows:
        return None, "pose file is empty"
    for n, tokens in rows:
        if len(tokens) != 4:
            return n, f"expected 4 numbers (a row of the 4x4 matrix), found {len(tokens)}"
        for t in tokens:
            try:
                v = float(t)
            except ValueError:
                return n, f"{t!r} is not a number"
            if not np.isfinite(v):
                return n, f"{t} in the pose: not a finite number"
    n = rows[min(len(rows), 5) - 1][0]
    return n, f"expected 4 rows of 4 numbers, found {len(rows)} rows"


def read_scene(tree: Tree, dataset: str, faults: Faults, poses_only: bool = False) -> list[Record]:
    """All usable frames of one scene, poses converted in one batch (``poses_only``: frames
    without their image too)."""
    scene = tree.name
    rows: list[Row] = []
    values: list[list[float]] = []
    for split, seq in _split_sequences(tree, faults):
        seq_tree = _sequence_tree(tree, seq)
        kinds = _frame_ids(seq_tree)
        for frame in sorted(kinds):
            image, pose = f"{frame}.color.png", f"{frame}.pose.txt"
            source = f"{scene}/{seq}/{image}"
            if "pose.txt" not in kinds[frame]:
                faults.sample(seq_tree.where(pose), "pose file is missing", source, scene)
                continue
            if "color.png" not in kinds[frame] and not poses_only:
                faults.sample(seq_tree.where(image), "image is missing", source, scene)
                continue
            real = seq_tree.outside(image) or seq_tree.outside(pose)
            if real is not None:  # a symbolic link leading out of the scene's folder
                faults.sample(seq_tree.where(image), outside_reason(seq_tree, image, real),
                              source, scene)
                continue
            text = seq_tree.read(pose).decode("ascii", "replace")
            parsed = _parse_pose(text)
            if parsed is None:
                line, reason = _diagnose_pose(text)
                faults.sample(at(seq_tree.where(pose), line), reason, source, scene)
                continue
            path, member = seq_tree.locate(image)
            rows.append(Row(scene, split, seq, frame, source, path, member, seq_tree.where(pose)))
            values.append(parsed)
    if not rows:
        return []
    matrices = np.asarray(values, dtype=np.float64).reshape(-1, 4, 4)
    keep = keep_good(rows, check_c2w_matrices(matrices), faults)
    if not keep.any():
        return []
    rows = [r for r, k in zip(rows, keep, strict=True) if k]
    positions, quats = pose_from_c2w_matrix(matrices[keep])
    return to_records(dataset, rows, positions, quats, hfov_deg=HFOV_DEG)
