"""Which format a path holds, decided from the files (or forced with ``FORMAT:PATH``).

Rules, in order (docs/sources.md repeats them for users):

* a file: ``images.txt`` / ``images.bin`` -> ``colmap``; ``*.csv`` whose header holds the
  reference implementation's columns -> ``csv``, any other ``*.csv``, ``*.parquet``,
  ``*.pq`` -> ``table``; ``*.zip`` -> the scene format of its contents (below);
* a folder holding ``TrainSplit.txt`` / ``TestSplit.txt`` -> one ``7scenes`` scene; holding
  ``dataset_train.txt`` / ``dataset_test.txt`` -> one ``cambridge`` scene; holding a COLMAP
  model (``images.bin|txt`` in it, in ``sparse/0/`` or in ``sparse/``) -> one ``colmap``
  scene; a zip is a scene when these files are at its top or in its one top folder;
* a folder whose sub-folders or zips are scenes of one format -> a dataset root of that
  format (scenes of two formats side by side are an error);
* a folder holding reference-implementation CSVs -> ``csv``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from msapr.pipeline.sources.archives import CACHE_SUFFIX
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.options import FORMATS
from msapr.pipeline.sources.tree import DirTree, Tree, ZipTree

SEVENSCENES_MARKERS = ("TrainSplit.txt", "TestSplit.txt")
CAMBRIDGE_MARKERS = ("dataset_train.txt", "dataset_test.txt")
COLMAP_FILES = ("images.bin", "images.txt")
REFERENCE_COLUMNS = ("scene", "split", "seq", "img_path", "t1", "t2", "t3", "q1", "q2", "q3", "q4")
TABLE_SUFFIXES = (".csv", ".parquet", ".pq")


@dataclass(frozen=True)
class Layout:
    """What :func:`detect` found: a format, the path to read, and whether it is one scene."""

    format: str
    path: Path
    single_scene: bool


def parse_spec(spec: str) -> tuple[str | None, Path]:
    """``"colmap:/data/x"`` -> ``("colmap", Path("/data/x"))``; a plain path -> ``(None, path)``."""
    head, sep, tail = spec.partition(":")
    if sep and head.lower() in FORMATS:
        return head.lower(), Path(tail).expanduser()
    return None, Path(spec).expanduser()


def scene_format(tree: Tree) -> str | None:
    """``"7scenes"`` or ``"cambridge"`` if ``tree`` is such a scene folder, else ``None``."""
    names = tree.entries()
    if any(names.get(m) is False for m in SEVENSCENES_MARKERS):
        return "7scenes"
    if any(names.get(m) is False for m in CAMBRIDGE_MARKERS):
        return "cambridge"
    return None


def open_scene(path: Path) -> Tree | None:
    """A 7Scenes or Cambridge scene, unpacked or as its zip, as a tree; else ``None``."""
    if path.is_dir():
        tree = DirTree(path)
        return tree if scene_format(tree) else None
    if path.suffix.lower() == ".zip" and path.is_file():
        tree = ZipTree(path)
        if scene_format(tree):
            return tree
        tops = [
            name
            for name, is_dir in tree.entries().items()
            if is_dir and not name.startswith(("__MACOSX", "."))
        ]
        scenes = [t for t in (tree.sub(name) for name in tops) if scene_format(t)]
        if len(scenes) == 1:
            return scenes[0]
    return None


def colmap_model(folder: Path) -> Path | None:
    """Where ``folder``'s COLMAP model is: itself, ``sparse/0`` or ``sparse``; else ``None``."""
    for candidate in (folder, folder / "sparse" / "0", folder / "sparse"):
        if any((candidate / name).is_file() for name in COLMAP_FILES):
            return candidate
    return None


def is_reference_csv(path: Path) -> bool:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            header = next(csv.reader(f), [])
    except (OSError, UnicodeDecodeError):
        return False
    return set(REFERENCE_COLUMNS) <= {h.strip() for h in header}


def _children(path: Path) -> list[Path]:
    """Sub-folders and zips that may be scenes (not hidden ones, nor our zip caches)."""
    return sorted(
        p
        for p in path.iterdir()
        if not p.name.startswith((".", "__MACOSX"))
        and not p.name.endswith(CACHE_SUFFIX)
        and (p.is_dir() or p.suffix.lower() == ".zip")
    )


def root_scenes(fmt: str, path: Path) -> dict[str, Tree]:
    """The scenes (sub-folders or zips) of format ``fmt`` in the dataset root ``path``.

    A scene present both as a folder and as a zip (an unpacked download left beside its
    archive) is read from the folder.
    """
    found: dict[str, Tree] = {}
    for child in _children(path):
        tree = open_scene(child)
        if tree is None or scene_format(tree) != fmt:
            continue
        if tree.name in found and child.is_file():
            continue
        found[tree.name] = tree
    return found


def _classify_root(path: Path) -> str | None:
    kinds: dict[str, list[str]] = {}
    for child in _children(path):
        tree = open_scene(child)
        fmt = scene_format(tree) if tree is not None else None
        if fmt is None and child.is_dir() and colmap_model(child) is not None:
            fmt = "colmap"
        if fmt is not None:
            kinds.setdefault(fmt, []).append(child.name)
    if len(kinds) > 1:
        listing = "; ".join(f"{k}: {', '.join(v)}" for k, v in sorted(kinds.items()))
        raise SourceError(
            f"{path}: holds scenes of several formats ({listing}); give each format its own "
            "root, or force one with FORMAT:PATH"
        )
    return next(iter(kinds), None)


def detect(path: Path) -> Layout:
    """The format of ``path`` by the rules of this module's docstring."""
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_file():
        name, suffix = path.name, path.suffix.lower()
        if name in COLMAP_FILES:
            return Layout("colmap", path.parent, True)
        if suffix == ".csv":
            return Layout("csv" if is_reference_csv(path) else "table", path, False)
        if suffix in TABLE_SUFFIXES:
            return Layout("table", path, False)
        if suffix == ".zip":
            tree = open_scene(path)
            if tree is not None:
                return Layout(scene_format(tree) or "", path, True)
        raise SourceError(_unknown(path))
    tree = open_scene(path)
    if tree is not None:
        return Layout(scene_format(tree) or "", path, True)
    if colmap_model(path) is not None:
        return Layout("colmap", path, True)
    fmt = _classify_root(path)
    if fmt is not None:
        return Layout(fmt, path, False)
    if any(is_reference_csv(p) for p in sorted(path.glob("*.csv"))):
        return Layout("csv", path, False)
    raise SourceError(_unknown(path))


def resolve(fmt: str | None, path: Path) -> Layout:
    """:func:`detect`, or for a forced format only whether ``path`` is one scene or a root."""
    if fmt is None:
        return detect(path)
    if fmt not in FORMATS:
        raise SourceError(f"format {fmt!r} is not one of {', '.join(FORMATS)}")
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if fmt in ("7scenes", "cambridge"):
        tree = open_scene(path)
        if tree is not None and scene_format(tree) == fmt:
            return Layout(fmt, path, True)
        if path.is_dir():
            return Layout(fmt, path, False)
        raise SourceError(f"{path}: not a {fmt} scene folder, scene zip or dataset root")
    if fmt == "colmap":
        if path.is_file() and path.name in COLMAP_FILES:
            return Layout(fmt, path.parent, True)
        if path.is_dir():
            return Layout(fmt, path, colmap_model(path) is not None)
        raise SourceError(f"{path}: not a COLMAP model folder (images.bin or images.txt)")
    if fmt == "table" and not (path.is_file() and path.suffix.lower() in TABLE_SUFFIXES):
        raise SourceError(f"{path}: a table is one .csv, .parquet or .pq file")
    return Layout(fmt, path, False)


def _unknown(path: Path) -> str:
    return (
        f"{path}: cannot tell its format. Expected a 7Scenes or Cambridge scene folder/zip or a "
        "root of them (TrainSplit.txt / dataset_train.txt), a COLMAP model (images.bin|txt), "
        "a reference CSV (scene,split,seq,img_path,t1..t3,q1..q4) or a table (.csv, "
        ".parquet); force one with FORMAT:PATH, FORMAT one of " + ", ".join(FORMATS)
    )
