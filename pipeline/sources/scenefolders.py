"""Datasets made of scene folders or scene zips side by side (7Scenes, Cambridge Landmarks):
what a scene looks like, how a root of them is read, and their detection."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from msapr.pipeline.sources.archives import CACHE_SUFFIX
from msapr.pipeline.sources.base import Layout, Record, SourceResult
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.faults import Faults
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.records import dataset_name, finish, select_scenes
from msapr.pipeline.sources.tree import DirTree, Tree, ZipTree

# (scene tree, dataset name, faults, poses_only) -> records
SceneReader = Callable[[Tree, str, Faults, bool], list[Record]]


def has_markers(tree: Tree, markers: Sequence[str]) -> bool:
    """Whether one of the files ``markers`` (split lists) is at the top of ``tree``."""
    names = tree.entries()
    return any(names.get(m) is False for m in markers)


def open_scene(path: Path, markers: Sequence[str]) -> Tree | None:
    """A scene whose folder holds one of ``markers``, unpacked or as its zip (the scene at
    the zip's top or in its one top folder), as a tree; else ``None``."""
    if path.is_dir():
        tree = DirTree(path)
        return tree if has_markers(tree, markers) else None
    if path.suffix.lower() == ".zip" and path.is_file():
        tree = ZipTree(path)
        if has_markers(tree, markers):
            return tree
        tops = [name for name, is_dir in tree.entries().items()
                if is_dir and not name.startswith(("__MACOSX", "."))]
        scenes = [t for t in (tree.sub(name) for name in tops) if has_markers(t, markers)]
        if len(scenes) == 1:
            return scenes[0]
    return None


def children(path: Path) -> list[Path]:
    """Sub-folders and zips of a dataset root that may be scenes (not hidden ones, nor the
    zip caches msapr writes)."""
    return sorted(p for p in path.iterdir()
                  if not p.name.startswith((".", "__MACOSX")) and not p.name.endswith(CACHE_SUFFIX)
                  and (p.is_dir() or p.suffix.lower() == ".zip"))


def root_scenes(path: Path, markers: Sequence[str]) -> dict[str, Tree]:
    """The scenes (sub-folders or zips holding ``markers``) of the dataset root ``path``.

    A scene present both as a folder and as a zip (an unpacked download left beside its
    archive) is read from the folder.
    """
    found: dict[str, Tree] = {}
    for child in children(path):
        tree = open_scene(child, markers)
        if tree is None or (tree.name in found and child.is_file()):
            continue
        found[tree.name] = tree
    return found


def detect_scene(fmt: str, markers: Sequence[str], path: Path) -> Layout | None:
    """``path`` as one scene of format ``fmt`` (folder or zip), or ``None``."""
    return Layout(fmt, path, True) if open_scene(path, markers) is not None else None


def resolve_scene_format(fmt: str, markers: Sequence[str], path: Path) -> Layout:
    """A forced ``fmt:PATH``: one scene, or else a root of them."""
    if open_scene(path, markers) is not None:
        return Layout(fmt, path, True)
    if path.is_dir():
        return Layout(fmt, path, False)
    raise SourceError(f"{path}: not a {fmt} scene folder, scene zip or dataset root")


def load_scenes(layout: Layout, options: SourceOptions, fmt: str, markers: Sequence[str],
                read_scene: SceneReader) -> SourceResult:
    """Read each chosen scene of a dataset root, or the one scene ``layout`` points at.

    A lone scene's dataset root is its parent folder (``source`` paths start with the
    scene's name either way) and its dataset name must come from ``options.name``.
    """
    path = layout.path
    if layout.single_scene:
        tree = open_scene(path, markers)
        assert tree is not None, "detection said this is a scene"
        root, scenes = path.parent, {tree.name: tree}
    else:
        root, scenes = path, root_scenes(path, markers)
    name = dataset_name(options.name, root, layout.single_scene, fmt, path, ",".join(scenes))
    faults = Faults(name, options.on_error)
    chosen = select_scenes(list(scenes), options.scenes, str(path))
    records: list[Record] = []
    for scene in chosen:
        scenes[scene].allow_outside = options.allow_outside
        records += read_scene(scenes[scene], name, faults, options.poses_only)
    return finish(name, fmt, root, records, faults, {s: scenes[s].where() for s in chosen})
