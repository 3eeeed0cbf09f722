"""A capture mapped by `msapr map`: ``msapr-map.json`` beside one COLMAP model per scene.

``DIR/msapr-map.json`` names the scenes, each registered frame's split (chosen at map time)
and how the world got its scale; ``DIR/<scene>/sparse/`` is the scene's undistorted model
and ``DIR/<scene>/images/<walk>/<frame>`` its images (COLMAP's layout, read by
:mod:`msapr.pipeline.sources.colmap`). Sequence = walk. The dataset is named after ``DIR``
unless ``--name``; its units (``m``, or ``sfm`` for a map without scale) and each scene's
scale source go into the manifests, for `inspect` and `eval` to show.
"""

from __future__ import annotations

import json
from pathlib import Path

from msapr.pipeline.sources import colmap
from msapr.pipeline.sources.base import Layout, Record, SourceResult
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.faults import Faults
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.records import finish, select_scenes

FORMAT = "map"
OPTIONS = ("scenes",)
DESCRIPTION = "a capture mapped by msapr map (msapr-map.json beside a COLMAP model per scene)"
MAP_FILE = "msapr-map.json"
MERGED = "merged"  # a scene's further models, placed in its frame by `msapr map --merge`


def scene_models(project: Path) -> list[Path]:
    """A mapped scene's COLMAP models: the main one (``sparse/``), then those ``--merge``
    placed in the same frame by known positions (``merged/<k>/``)."""
    main = colmap.colmap_model(project)
    extra = sorted((project / MERGED).iterdir()) if (project / MERGED).is_dir() else []
    found = [colmap.colmap_model(p) for p in extra if p.is_dir()]
    return ([main] if main is not None else []) + [m for m in found if m is not None]


def detect(path: Path) -> Layout | None:
    """A folder holding ``msapr-map.json`` (its scenes), or one scene folder of one."""
    if path.is_dir() and (path / MAP_FILE).is_file():
        return Layout(FORMAT, path, False)
    if path.is_dir() and (path.parent / MAP_FILE).is_file():
        return Layout(FORMAT, path, True)
    return None


def resolve(path: Path) -> Layout:
    layout = detect(path)
    if layout is None:
        raise SourceError(f"{path}: no {MAP_FILE} here or in the folder above; map the "
                          "capture first: msapr map CAPTURE --out DIR")
    return layout


def read_map_file(root: Path) -> dict:
    file = root / MAP_FILE
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
        scenes = data["scenes"]
        for name, entry in scenes.items():
            if not isinstance(entry.get("splits"), dict):
                raise ValueError(f"scene {name} has no splits")
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise SourceError(f"{file}: not a map file msapr map wrote ({e}); map the capture "
                          "again") from None
    return data


def load(layout: Layout, options: SourceOptions) -> SourceResult:
    root = layout.path.parent if layout.single_scene else layout.path
    data = read_map_file(root)
    scenes = data["scenes"]
    if layout.single_scene:
        if layout.path.name not in scenes:
            raise SourceError(f"{layout.path}: not a scene of {root / MAP_FILE} (it has: "
                              f"{', '.join(sorted(scenes))})")
        scenes = {layout.path.name: scenes[layout.path.name]}
    name = options.name or root.name
    faults = Faults(name, options.on_error)
    chosen = select_scenes(sorted(scenes), options.scenes, str(root))
    records: list[Record] = []
    where = {}
    for scene in chosen:
        project = root / scene
        models = scene_models(project)
        if not models:
            raise SourceError(f"{project}: no COLMAP model (sparse/images.bin); map the "
                              "scene again")
        entries = []
        for model in models:  # camera ids are per model: each entry takes its own fov
            fovs = colmap.read_fovs(model)
            entries += [(n, v, fovs.get(c), w)
                        for n, v, c, w in colmap.read_model(model, faults, scene)]
        images = project / "images"
        if not images.is_dir():
            raise SourceError(f"{project}: no images folder; map the scene again")
        records += colmap.scene_records(name, scene, root, images, entries, options, {}, "",
                                         faults, splits=scenes[scene]["splits"])
        where[scene] = str(project)
    result = finish(name, FORMAT, root, records, faults, where)
    units = {scenes[s].get("units", "m") for s in chosen}
    if len(units) > 1:
        raise SourceError(f"{root / MAP_FILE}: scenes in metres beside scenes in SfM units "
                          "cannot be one dataset; pack them with --scenes into two datasets")
    result.capture = {"units": units.pop(), "scenes": {
        s: {"scale_source": scenes[s].get("scale_source"),
            "registered": scenes[s].get("registered"), "frames": scenes[s].get("frames")}
        for s in chosen}}
    return result
