"""Datasets made of scene folders or scene zips side by side (7Scenes, Cambridge Landmarks)."""

from __future__ import annotations

from collections.abc import Callable

from msapr.pipeline.sources.base import Record, SourceResult
from msapr.pipeline.sources.detect import Layout, open_scene, root_scenes
from msapr.pipeline.sources.faults import Faults
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.records import dataset_name, finish, select_scenes
from msapr.pipeline.sources.tree import Tree

SceneReader = Callable[[Tree, str, Faults], list[Record]]


def load_scenes(
    layout: Layout, options: SourceOptions, fmt: str, read_scene: SceneReader
) -> SourceResult:
    """Read each chosen scene of a dataset root, or the one scene ``layout`` points at.

    A lone scene's dataset root is its parent folder (``source`` paths start with the
    scene's name either way) and its dataset name must come from ``options.name``.
    """
    path = layout.path
    if layout.single_scene:
        tree = open_scene(path)
        assert tree is not None, "detect() said this is a scene"
        root, scenes = path.parent, {tree.name: tree}
    else:
        root, scenes = path, root_scenes(fmt, path)
    name = dataset_name(options.name, root, layout.single_scene, fmt, path, ",".join(scenes))
    faults = Faults(name, options.on_error)
    chosen = select_scenes(list(scenes), options.scenes, str(path))
    records: list[Record] = []
    for scene in chosen:
        records += read_scene(scenes[scene], name, faults)
    return finish(name, fmt, root, records, faults, {s: scenes[s].where() for s in chosen})
