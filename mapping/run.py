"""`msapr map`: a capture of walks -> posed, metric, split scenes that `msapr pack` reads.

Per scene, in order (each step's output kept in ``OUT/work/<scene>/``, so a killed run
restarts where it stopped):

1. frames: photos linked or turned upright, videos sampled (:mod:`~msapr.mapping.frames`);
2. features and matches in COLMAP's database (:mod:`~msapr.mapping.sfm`);
3. mapping: the largest model kept, every other frame listed with its reason;
4. the world frame: metres and gravity's up (:mod:`~msapr.mapping.align`);
5. undistortion to pinhole images, written as ``OUT/<scene>/`` (a COLMAP model:
   ``sparse/{cameras,images,points3D}.bin`` and ``images/<walk>/<frame>``) by a staged
   folder that replaces the old one only when complete;
6. coverage of the test walks by the training walks (:mod:`msapr.manifests.coverage`).

``OUT/msapr-map.json`` (written last, atomically) names the scenes, each registered frame's
split and the scale's source: it is what makes ``OUT`` a dataset that ``msapr pack OUT``
detects (format ``map``, :mod:`msapr.pipeline.sources.mapped`).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from msapr.config.version import MSAPR_VERSION
from msapr.geometry.pose import pose_from_c2w_matrix
from msapr.manifests.baseline import TrainingPoses
from msapr.manifests.coverage import WalkCoverage, walk_coverage
from msapr.mapping import align as alignment
from msapr.mapping import sfm
from msapr.mapping.capture import CaptureError, CaptureScene, find_scenes, pick_scenes
from msapr.mapping.frames import FrameSampling, prepare_scene
from msapr.mapping.split import SplitRule
from msapr.pipeline.sources.mapped import MERGED
from msapr.storage.atomic import staged_dir, write_json

MAP_FILE = "msapr-map.json"
WORK = "work"
MAP_FORMAT_VERSION = 1


@dataclass(frozen=True)
class ScaleChoice:
    """One of: ``scale_from`` (a CSV of known distances), ``align_to`` (a table of known
    positions; ``max_error`` metres for its robust fit) or ``units="sfm"`` (no scale)."""

    scale_from: Path | None = None
    align_to: Path | None = None
    units: str | None = None
    max_error: float = 0.5

    def __post_init__(self) -> None:
        given = [self.scale_from is not None, self.align_to is not None, self.units is not None]
        if sum(given) != 1:
            raise CaptureError(
                "choose how the map gets its scale: --scale-from FILE (known distances "
                "between frames, metres), --align-to FILE (known positions of some frames) "
                "or --units sfm (no scale: reports say 'SfM units')")
        if self.units not in (None, "sfm"):
            raise CaptureError(f"--units {self.units}: the only choice is sfm (metres come "
                               "from --scale-from or --align-to)")
        if not self.max_error > 0:
            raise CaptureError(f"--align-max-error {self.max_error}: give metres > 0")


@dataclass(frozen=True)
class MapOptions:
    """``merge``: models that matching could not join are placed in the scene's frame by
    their known positions (``--align-to``) and kept beside the largest."""

    split: SplitRule
    scale: ScaleChoice
    sampling: FrameSampling = field(default_factory=FrameSampling)
    sfm: sfm.SfmSettings = field(default_factory=sfm.SfmSettings)
    scenes: tuple[str, ...] = ()
    merge: bool = False

    def __post_init__(self) -> None:
        if self.merge and self.scale.align_to is None:
            raise CaptureError("--merge places the models that matching could not join by "
                               "their known positions: give --align-to FILE too")


@dataclass
class SceneMap:
    """What mapping one scene gave: its summary (``msapr-map.json``'s entry) and coverage."""

    name: str
    summary: dict
    coverage: list[WalkCoverage]
    seconds: dict[str, float] = field(default_factory=dict)
    centres: dict[str, np.ndarray] = field(default_factory=dict)  # split -> (N, 3), for plots


@dataclass
class MapResult:
    out: Path
    scenes: list[SceneMap]


def _poses(model) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Registered frames' names, centres (N, 3) and c2w quaternions (N, 4), in name order."""
    registered = set(model.reg_image_ids())
    images = sorted((im for i, im in model.images.items() if i in registered),
                    key=lambda im: im.name)
    c2w = np.zeros((len(images), 4, 4))
    for i, im in enumerate(images):
        t = im.cam_from_world().inverse()
        c2w[i, :3, :3] = np.asarray(t.rotation.matrix())
        c2w[i, :3, 3] = np.asarray(t.translation)
        c2w[i, 3, 3] = 1.0
    position, orientation = pose_from_c2w_matrix(c2w)
    return [im.name for im in images], position, orientation


def _align(options: MapOptions, scene: str, several: bool, names, centres, orientations,
           unregistered: dict[str, str], walks) -> alignment.Alignment:
    keys = {alignment.frame_key(n): r for n, r in unregistered.items()}
    videos = frozenset(w.name for w in walks if w.kind == "video")
    s = options.scale
    if s.scale_from is not None:
        rows = alignment.for_scene(alignment.read_distances(s.scale_from), scene, several,
                                   "--scale-from")
        if not rows:
            raise CaptureError(f"--scale-from {s.scale_from}: no distance for scene {scene}")
        return alignment.scale_from_distances(names, centres, orientations, rows, scene, keys,
                                              videos)
    if s.align_to is not None:
        rows = alignment.for_scene(alignment.read_known_positions(s.align_to), scene, several,
                                   "--align-to")
        return alignment.align_to_known(names, centres, rows, scene, keys, s.max_error,
                                        videos)
    return alignment.no_scale(centres, orientations)


def _undistort(model, transform, aligned: Path, images: Path, target: Path, threads: int
               ) -> None:
    """Apply ``transform`` to ``model`` (written to ``aligned``) and write the undistorted
    scene into ``target`` (``images/``, ``sparse/``)."""
    pc = sfm.pycolmap()
    shutil.rmtree(aligned, ignore_errors=True)
    aligned.mkdir(parents=True)
    model.transform(pc.Sim3d(transform.scale, pc.Rotation3d(transform.rotation),
                             transform.translation))
    model.write(aligned)
    pc.undistort_images(target, aligned, images, output_type="COLMAP",
                        num_threads=threads)
    for extra in ("stereo", "run-colmap-geometric.sh", "run-colmap-photometric.sh"):
        p = target / extra
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


MERGE_MIN_FRAMES = 5  # a smaller model's poses are too weakly constrained to keep
MERGE_MIN_KNOWN = 4  # known positions of a placed model: one more than a similarity needs


def _place_others(options: MapOptions, scene: CaptureScene, several: bool, others: list,
                  frames: list[str], taken: list[str]) -> tuple[list, list]:
    """With ``--merge``: each further model (largest first) placed by its known positions,
    as ``(model, alignment, names, centres, orientations)``; and the models left out (fewer
    than ``MERGE_MIN_FRAMES`` frames of their own, fewer than ``MERGE_MIN_KNOWN`` known
    positions that fit, or ones that contradict it). A frame already in a kept model (the
    mapper may register one frame in two models) stays there only."""
    if not options.merge:
        return [], list(others)
    placed, unplaced = [], []
    kept = set(taken)
    for m in others:
        for im in list(m.images.values()):
            if im.name in kept and im.has_frame_id():
                m.deregister_frame(im.frame_id)
        names, centres, orientations = _poses(m)
        if len(names) < MERGE_MIN_FRAMES:
            if names:  # nothing left: every frame is in a kept model already
                unplaced.append(m)
            continue
        mine = set(names)
        elsewhere = {n: "in another model" for n in frames if n not in mine}
        try:
            m_al = _align(options, scene.name, several, names, centres, orientations,
                          elsewhere, scene.walks)
        except CaptureError:
            unplaced.append(m)
            continue
        if m_al.details["inliers"] < MERGE_MIN_KNOWN:
            unplaced.append(m)
            continue
        placed.append((m, m_al, names, centres, orientations))
        kept |= mine
    return placed, unplaced


def _undistort_beside(model, transform, work: Path, images: Path, target: Path, k: int,
                      threads: int) -> None:
    """A placed model's undistorted frames into ``target/images`` and its model into
    ``target/merged/<k>`` (what :func:`msapr.pipeline.sources.mapped.scene_models` reads)."""
    part = work / f"undistorted-{k}"
    shutil.rmtree(part, ignore_errors=True)
    _undistort(model, transform, work / f"aligned-{k}", images, part, threads)
    for src in sorted((part / "images").rglob("*")):
        if src.is_file():
            dst = target / "images" / src.relative_to(part / "images")
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(src, dst)
    (target / MERGED).mkdir(exist_ok=True)
    shutil.move(part / "sparse", target / MERGED / str(k))
    shutil.rmtree(part, ignore_errors=True)


def _split_of(options: MapOptions, scene: CaptureScene, names: list[str]) -> dict[str, str]:
    walk_split = options.split.walk_splits(scene)
    order: dict[str, int] = {}
    out = {}
    for name in names:  # name order is frame order within a walk
        walk = name.split("/", 1)[0]
        i = order[walk] = order.get(walk, -1) + 1
        out[name] = options.split.frame_split(walk_split[walk], i)
    return out


def map_scene(scene: CaptureScene, out: Path, options: MapOptions, several: bool,
              log: Callable[[str], None]) -> SceneMap:
    """Map one scene into ``out/<scene.name>``; see the module's steps."""
    work = out / WORK / scene.name
    images = work / "images"
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    prepared = prepare_scene(scene, images, options.sampling, log)
    names = [f.name for f in prepared.frames]
    if len(names) < sfm.MIN_FRAMES:
        raise CaptureError(f"{scene.folder}: {len(names)} usable frames; mapping needs at "
                           f"least {sfm.MIN_FRAMES} (more, overlapping, in practice)")
    seconds["frames"] = time.perf_counter() - t
    log(f"{scene.name}: {len(names)} frames in {len(scene.walks)} walks; extracting features")
    t = time.perf_counter()
    db = work / "database.db"
    sfm.extract(db, images, names, options.sfm)
    seconds["features"] = time.perf_counter() - t
    t = time.perf_counter()
    walks: dict[str, list[str]] = {}
    for f in prepared.frames:
        walks.setdefault(f.walk, []).append(f.name)
    matched = sfm.match(db, work, walks, options.sfm)
    seconds["matching"] = time.perf_counter() - t
    log(f"{scene.name}: matched {matched['pairs']} frame pairs; mapping")
    t = time.perf_counter()
    models_dir = work / "models"
    shutil.rmtree(models_dir, ignore_errors=True)
    models = sfm.reconstruct(db, images, models_dir, options.sfm)
    seconds["mapping"] = time.perf_counter() - t
    if not models or models[0].num_reg_images() < sfm.MIN_FRAMES:
        raise CaptureError(
            f"{scene.folder}: no model could be made from {len(names)} frames (too little "
            "overlap or texture); walk slower, overlap the views, light the scene")
    reasons = sfm.frame_reasons(db, names, models)
    reasons |= {src: reason for src, reason in prepared.unusable}
    model = models[0]
    reg_names, centres, orientations = _poses(model)
    al = _align(options, scene.name, several, reg_names, centres, orientations, reasons,
                scene.walks)
    t = time.perf_counter()
    stats = {"reprojection_error_px": float(model.compute_mean_reprojection_error()),
             "track_length": float(model.compute_mean_track_length()),
             "points": int(model.num_points3D())}
    placed, unplaced = _place_others(options, scene, several, models[1:], names, reg_names)
    for _m, _al, m_names, _c, _o in placed:
        for n in m_names:
            reasons.pop(n, None)
    threads = options.sfm.num_threads()
    with staged_dir(out / scene.name, replace=True) as target:
        _undistort(model, al.transform, work / "aligned", images, target, threads)
        for k, (m, m_al, *_rest) in enumerate(placed, 1):
            _undistort_beside(m, m_al.transform, work, images, target, k, threads)
    seconds["undistortion"] = time.perf_counter() - t
    pos, ori = al.transform.poses(centres, orientations)
    for _m, m_al, m_names, m_c, m_o in placed:
        m_pos, m_ori = m_al.transform.poses(m_c, m_o)
        reg_names = [*reg_names, *m_names]
        pos, ori = np.concatenate([pos, m_pos]), np.concatenate([ori, m_ori])
    order = np.argsort(reg_names, kind="stable")
    reg_names = [reg_names[i] for i in order]
    pos, ori = pos[order], ori[order]
    splits = _split_of(options, scene, reg_names)
    cov = _coverage(scene.name, reg_names, splits, pos, ori)
    summary = {
        "frames": len(names) + len(prepared.unusable), "registered": len(reg_names),
        "walks": {w.name: w.kind for w in scene.walks}, "units": al.units,
        "scale_source": al.source, "alignment": al.details, **stats,
        "other_models": [m.num_reg_images() for m in unplaced],
        "merged_models": [{"frames": len(n), "scale_source": a.source, "alignment": a.details}
                          for _m, a, n, _c, _o in placed],
        "matching": matched, "unregistered": dict(sorted(reasons.items())),
        "splits": splits, "coverage": [c.as_dict() for c in cov],
    }
    centres_by = {s: pos[[splits[n] == s for n in reg_names]] for s in ("train", "test")}
    return SceneMap(scene.name, summary, cov, seconds, centres_by)


def _coverage(scene: str, names: list[str], splits: dict[str, str], pos, ori
              ) -> list[WalkCoverage]:
    train = [i for i, n in enumerate(names) if splits[n] == "train"]
    test = [i for i, n in enumerate(names) if splits[n] == "test"]
    if not train or not test:
        return []
    poses = TrainingPoses([names[i] for i in train], pos[train], ori[train])
    seqs = [names[i].split("/", 1)[0] for i in test]
    return walk_coverage(poses, seqs, pos[test], ori[test], "", scene)


def map_capture(capture: Path, out: Path, options: MapOptions,
                log: Callable[[str], None] = print) -> MapResult:
    """Map every scene of ``capture`` into ``out`` (see the module's docstring)."""
    capture, out = Path(capture), Path(out)
    every = find_scenes(capture)
    scenes = pick_scenes(every, list(options.scenes), capture)
    if out.resolve() == capture.resolve() or capture.resolve() in out.resolve().parents:
        raise CaptureError(f"--out {out}: inside the capture {capture}; map into another "
                           "folder (the capture is only read)")
    quiet = sfm.pycolmap()
    quiet.logging.minloglevel = 2  # COLMAP's per-image info lines; errors still show
    out.mkdir(parents=True, exist_ok=True)
    several = len(every) > 1
    results = [map_scene(s, out, options, several, log) for s in scenes]
    write_map_file(out, capture, results, options)
    return MapResult(out, results)


def write_map_file(out: Path, capture: Path, results: list[SceneMap], options: MapOptions
                   ) -> None:
    """``OUT/msapr-map.json``: earlier scenes of the same output kept when only some were
    mapped again (``--scene``)."""
    old: dict = {}
    try:
        old = json.loads((out / MAP_FILE).read_text()).get("scenes", {})
    except (OSError, ValueError):
        pass
    scenes = {k: v for k, v in old.items() if (out / k).is_dir()}
    scenes |= {r.name: r.summary for r in results}
    write_json(out / MAP_FILE, {
        "msapr_map": MAP_FORMAT_VERSION, "msapr_version": MSAPR_VERSION,
        "capture": str(capture.resolve()),
        "settings": {"camera_model": options.sfm.camera_model, "mapper": options.sfm.mapper,
                     "single_camera": options.sfm.single_camera},
        "scenes": dict(sorted(scenes.items())),
    }, indent=1)
