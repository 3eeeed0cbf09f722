"""The reference implementation's labels CSV (docs/reference.md
"The reference implementation", its labels).

Header ``scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4``; ``img_path`` relative to a
dataset root (``--root``; default: the CSV's folder); ``t1..t3`` the camera centre;
``q1..q4`` a quaternion, scalar first. The files do not say which rotation the quaternion
is (its Cambridge files copy the dataset's world-to-camera ones; its 7Scenes files are
undocumented), so ``--convention c2w|w2c`` is required. ``t`` is read as the camera centre
under either convention: that is what the reference trains on and evaluates against.

``PATH`` is one CSV or a folder whose CSVs with that header are read together (e.g. the
train and test files of one dataset).
"""

from __future__ import annotations

import csv
from pathlib import Path

from msapr.pipeline.sources.base import Layout, SourceResult
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.records import dataset_name
from msapr.pipeline.sources.table import load_tables

FORMAT = "csv"
OPTIONS = ("root", "convention", "scenes", "poses_only", "max_rows")  # SourceOptions fields it uses
DESCRIPTION = ("the reference implementation's labels CSV (scene,split,seq,img_path,t1..t3,"
               "q1..q4), or a folder of them")
REFERENCE_COLUMNS = ("scene", "split", "seq", "img_path", "t1", "t2", "t3", "q1", "q2", "q3", "q4")
MAPPING = {
    "scene": "scene",
    "split": "split",
    "seq": "seq",
    "image": "img_path",
    "x": "t1",
    "y": "t2",
    "z": "t3",
    "q1": "q1",
    "q2": "q2",
    "q3": "q3",
    "q4": "q4",
}


def is_reference_csv(path: Path) -> bool:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            header = next(csv.reader(f), [])
    except (OSError, UnicodeDecodeError):
        return False
    return set(REFERENCE_COLUMNS) <= {h.strip() for h in header}


def detect(path: Path) -> Layout | None:
    """A ``.csv`` file with the reference's header."""
    if path.is_file() and path.suffix.lower() == ".csv" and is_reference_csv(path):
        return Layout(FORMAT, path, False)
    return None


def detect_folder(path: Path) -> Layout | None:
    """A folder holding such CSVs (tried after every other rule, see
    :mod:`msapr.pipeline.sources.detect`)."""
    if any(is_reference_csv(p) for p in sorted(path.glob("*.csv"))):
        return Layout(FORMAT, path, False)
    return None


def resolve(path: Path) -> Layout:
    """``csv:PATH``: one CSV or a folder of them."""
    return Layout(FORMAT, path, False)


def _files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    files = [p for p in sorted(path.glob("*.csv")) if is_reference_csv(p)]
    if not files:
        raise SourceError(f"{path}: no CSV with the header {','.join(REFERENCE_COLUMNS)}")
    return files


def _mapping(header: list[str], file: Path) -> dict[str, str]:
    missing = [c for c in REFERENCE_COLUMNS if c not in header]
    if missing:
        raise SourceError(
            f"{file}:1: header lacks {', '.join(missing)}; the reference CSV's header is "
            f"{','.join(REFERENCE_COLUMNS)} (for other columns use the table format, table:PATH)"
        )
    return MAPPING


def load(layout: Layout, options: SourceOptions) -> SourceResult:
    files = _files(layout.path)
    if options.convention is None:  # SourceOptions checked any value given
        raise SourceError(
            f"{layout.path}: the reference CSV does not say which rotation its quaternions "
            "are; pass --convention c2w|w2c (c2w: camera-to-world; w2c: world-to-camera, as "
            "in the reference's Cambridge files)"
        )
    folder = layout.path if layout.path.is_dir() else layout.path.parent
    root = (options.root or folder).expanduser()
    name = dataset_name(options.name, root, False, "csv", layout.path)
    return load_tables(
        files,
        root=root,
        dataset=name,
        fmt="csv",
        mapping_for=_mapping,
        convention=options.convention,
        position="centre",
        quat_order="wxyz",
        options=options,
    )
