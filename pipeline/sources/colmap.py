"""A COLMAP (or hloc) model: ``images.bin`` or ``images.txt`` plus an image folder.

Each image has a world-to-camera rotation ``qvec`` (w, x, y, z) and translation ``tvec``
(``X_cam = R X_world + t``); the camera centre is ``C = -R^T t``. Each image's horizontal
field of view comes from its camera (``cameras.bin`` or ``cameras.txt`` beside the images
file: ``2 atan(width / 2 f)``, ``f`` the model's first parameter; unknown for fisheye models
or without the file). 3D points are not read. A model has no train/test split of its own, so
one is required: every ``--test-every K``-th image by sorted name (``i % K == 0``, 0-based)
is test, or list files (``--train-list`` / ``--test-list``, one image name per line, first
field; ``#`` comments). With one list only, the other split is every other image; with both,
images in neither are left out.

``PATH`` is a project folder (``images.bin|txt`` in it, in ``sparse/0/`` or in ``sparse/``;
images in ``images/`` beside the model, or ``--images``): one scene named after the
project, the dataset named the same unless ``--name``. Or a folder of such projects: one
scene each, list entries then written ``<scene>/<image name>``.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path, PurePosixPath

import numpy as np
from msapr.geometry.checks import check_finite, check_quaternions
from msapr.geometry.pose import pose_from_w2c
from msapr.pipeline.sources.base import Layout, Record, SourceResult
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.faults import Faults, at, earlier
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.records import (
    Row,
    finish,
    frame_names,
    keep_good,
    merge_reasons,
    select_scenes,
    to_records,
)
from msapr.pipeline.sources.tree import DirTree

_IMAGE_HEAD = struct.Struct("<i4d3di")  # image_id, qvec, tvec, camera_id
_POINT2D_BYTES = 24  # x, y (double), point3D_id (int64)
_CAMERA_HEAD = struct.Struct("<iiQQ")  # camera_id, model_id, width, height
# COLMAP's camera models: id -> (name, number of parameters, pinhole: whether the first
# parameter is a pinhole focal length, so that the field of view is 2 atan(width / 2 f)).
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3, True), 1: ("PINHOLE", 4, True), 2: ("SIMPLE_RADIAL", 4, True),
    3: ("RADIAL", 5, True), 4: ("OPENCV", 8, True), 5: ("OPENCV_FISHEYE", 8, False),
    6: ("FULL_OPENCV", 12, True), 7: ("FOV", 5, True), 8: ("SIMPLE_RADIAL_FISHEYE", 4, False),
    9: ("RADIAL_FISHEYE", 5, False), 10: ("THIN_PRISM_FISHEYE", 12, False),
}
_MODEL_IDS = {name: k for k, (name, _, _) in CAMERA_MODELS.items()}


FORMAT = "colmap"
# SourceOptions fields this reader uses (besides name, on_error).
OPTIONS = ("test_every", "train_list", "test_list", "images", "scenes")
DESCRIPTION = ("a COLMAP model (images.bin or images.txt; in the folder, sparse/0/ or sparse/), "
               "or a folder of such projects")
COLMAP_FILES = ("images.bin", "images.txt")


def colmap_model(folder: Path) -> Path | None:
    """Where ``folder``'s COLMAP model is: itself, ``sparse/0`` or ``sparse``; else ``None``."""
    for candidate in (folder, folder / "sparse" / "0", folder / "sparse"):
        if any((candidate / name).is_file() for name in COLMAP_FILES):
            return candidate
    return None


def detect(path: Path) -> Layout | None:
    """``images.bin``/``images.txt`` itself, or a folder holding a model: one scene."""
    if path.is_file():
        return Layout(FORMAT, path.parent, True) if path.name in COLMAP_FILES else None
    if path.is_dir() and colmap_model(path) is not None:
        return Layout(FORMAT, path, True)
    return None


def resolve(path: Path) -> Layout:
    """``colmap:PATH``: one model, or a folder of projects."""
    if path.is_file() and path.name in COLMAP_FILES:
        return Layout(FORMAT, path.parent, True)
    if path.is_dir():
        return Layout(FORMAT, path, colmap_model(path) is not None)
    raise SourceError(f"{path}: not a COLMAP model folder (images.bin or images.txt)")

def read_images_txt(file: Path, faults: Faults, scene: str) -> list[tuple]:
    """``(name, numbers[7], camera_id, location)`` per image of an ``images.txt``.

    Two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` and its 2D points
    (possibly empty), as COLMAP writes them.
    """
    try:
        lines = file.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise SourceError(f"{file}: cannot read ({e})") from e
    out = []
    n = 0
    while n < len(lines):
        line = lines[n].strip()
        n += 1
        if not line or line.startswith("#"):
            continue
        n += 1  # the POINTS2D line that follows every image line
        where = at(str(file), n - 1)
        tokens = line.split()
        if len(tokens) < 10:
            reason = (
                f"expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found {len(tokens)} fields"
            )
            faults.sample(where, reason, f"{scene}: {where}", scene)
            continue
        try:
            numbers = [float(t) for t in tokens[1:8]]
        except ValueError:
            bad = next(t for t in tokens[1:8] if not _is_number(t))
            faults.sample(where, f"{bad!r} is not a number", f"{scene}: {where}", scene)
            continue
        camera = int(tokens[8]) if tokens[8].isdigit() else None
        out.append((" ".join(tokens[9:]), numbers, camera, where))
    return out


def _is_number(t: str) -> bool:
    try:
        float(t)
    except ValueError:
        return False
    return True


def read_images_bin(file: Path) -> list[tuple]:
    """``(name, numbers[7], camera_id, location)`` per image of an ``images.bin``."""
    data = file.read_bytes()
    out = []
    try:
        (count,) = struct.unpack_from("<Q", data, 0)
        offset = 8
        for k in range(count):
            image_id, *numbers, camera = _IMAGE_HEAD.unpack_from(data, offset)
            offset += _IMAGE_HEAD.size
            end = data.index(b"\0", offset)
            name = data[offset:end].decode("utf-8")
            offset = end + 1
            (points,) = struct.unpack_from("<Q", data, offset)
            offset += 8 + points * _POINT2D_BYTES
            if offset > len(data):
                raise struct.error("2D points run past the end")
            out.append((name, numbers, camera, f"{file} (image #{k + 1}, id {image_id})"))
    except (struct.error, ValueError, UnicodeDecodeError) as e:
        raise SourceError(
            f"{file}: truncated or damaged at byte {offset} ({e}); write the model again "
            "(colmap model_converter) or use its images.txt"
        ) from e
    return out


def _hfov(model_id: int, width: float, params: list[float]) -> float | None:
    """The horizontal field of view of a camera, or None (fisheye, or no sane focal)."""
    _, _, pinhole = CAMERA_MODELS[model_id]
    if not pinhole or not params or not math.isfinite(params[0]) or params[0] <= 0 or width <= 0:
        return None
    return math.degrees(2 * math.atan(width / (2 * params[0])))


def read_cameras_txt(file: Path) -> dict[int, float | None]:
    """``camera_id -> horizontal field of view`` (degrees, None if unknown) of a
    ``cameras.txt``: lines ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``."""
    try:
        lines = file.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise SourceError(f"{file}: cannot read ({e})") from e
    out: dict[int, float | None] = {}
    for n, line in enumerate(lines, 1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        model = _MODEL_IDS.get(tokens[1]) if len(tokens) > 1 else None
        try:
            if model is None:
                raise ValueError(f"unknown camera model {tokens[1:2]}")
            if len(tokens) != 4 + CAMERA_MODELS[model][1]:
                raise ValueError(f"{tokens[1]} takes {CAMERA_MODELS[model][1]} parameters, "
                                 f"found {len(tokens) - 4}")
            out[int(tokens[0])] = _hfov(model, float(tokens[2]), [float(t) for t in tokens[4:]])
        except ValueError as e:
            raise SourceError(
                f"{at(str(file), n)}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS... ({e}); "
                "fix the line, or delete the file and pass --hfov DEG") from None
    return out


def read_cameras_bin(file: Path) -> dict[int, float | None]:
    """``camera_id -> horizontal field of view`` of a ``cameras.bin``."""
    data = file.read_bytes()
    out: dict[int, float | None] = {}
    offset = 0
    try:
        (count,) = struct.unpack_from("<Q", data, 0)
        offset = 8
        for _ in range(count):
            camera, model, width, _height = _CAMERA_HEAD.unpack_from(data, offset)
            offset += _CAMERA_HEAD.size
            if model not in CAMERA_MODELS:
                raise ValueError(f"unknown camera model id {model}")
            n = CAMERA_MODELS[model][1]
            params = list(struct.unpack_from(f"<{n}d", data, offset))
            offset += 8 * n
            out[camera] = _hfov(model, float(width), params)
    except (struct.error, ValueError) as e:
        raise SourceError(
            f"{file}: truncated or damaged at byte {offset} ({e}); write the model again "
            "(colmap model_converter), or delete the file and pass --hfov DEG") from e
    return out


def read_fovs(model: Path) -> dict[int, float | None]:
    """The model's cameras' fields of view (empty without a cameras file)."""
    if (model / "cameras.bin").is_file():
        return read_cameras_bin(model / "cameras.bin")
    if (model / "cameras.txt").is_file():
        return read_cameras_txt(model / "cameras.txt")
    return {}


def read_model(model: Path, faults: Faults, scene: str) -> list[tuple]:
    if (model / "images.bin").is_file():
        return read_images_bin(model / "images.bin")
    return read_images_txt(model / "images.txt", faults, scene)


def read_list(file: Path) -> list[tuple[str, str]]:
    """``(image name, "file:line")`` per entry of a split list."""
    try:
        lines = Path(file).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise SourceError(f"{file}: cannot read the split list ({e})") from e
    out = []
    for n, line in enumerate(lines, 1):
        text = line.strip()
        if text and not text.startswith("#"):
            out.append((text.split()[0], at(str(file), n)))
    return out


def _project_of(model: Path) -> Path:
    if model.name == "sparse":
        return model.parent
    if model.parent.name == "sparse" and model.name.isdigit():
        return model.parent.parent
    return model


def _image_folder(project: Path, model: Path, given: Path | None) -> Path:
    if given is not None:
        if not given.is_dir():
            raise SourceError(f"--images {given}: no such folder")
        return given
    candidates = [project / "images", model.parent / "images", model.parent.parent / "images"]
    for c in candidates:
        if c.is_dir():
            return c
    looked = ", ".join(map(str, dict.fromkeys(candidates)))
    raise SourceError(f"{model}: no image folder found (looked in {looked}); pass --images DIR")


def _splits(names: list[str], options: SourceOptions, lists: dict[str, list], prefix: str):
    """Split per image name (``None``: in neither list), from ``--test-every`` or the lists."""
    if options.test_every > 0:
        order = {n: i for i, n in enumerate(sorted(names))}
        return {n: "test" if order[n] % options.test_every == 0 else "train" for n in names}
    listed: dict[str, str] = {}
    for split in ("train", "test"):
        for entry, _where in lists.get(split, []):
            if entry.startswith(prefix):
                listed.setdefault(entry[len(prefix) :], split)
    if "train" in lists and "test" in lists:
        return {n: listed.get(n) for n in names}
    other = "test" if "train" in lists else "train"
    return {n: listed.get(n, other) for n in names}


def _check_lists(lists, known: set[str], ignored: tuple[str, ...], faults: Faults) -> None:
    """Each list entry must name an image of the model, and only once across both lists.

    Entries starting with one of ``ignored`` (scenes left out with ``--scenes``) pass.
    """
    first: dict[str, str] = {}
    for split in ("train", "test"):
        for entry, where in lists.get(split, []):
            if ignored and entry.startswith(ignored):
                continue
            if entry in first:
                reason = f"{entry} is listed again (first at {earlier(first[entry], where)})"
                faults.sample(where, reason, entry)
            elif entry not in known:
                faults.sample(where, f"{entry} is not an image of the COLMAP model", entry)
            else:
                first[entry] = where


def load(layout: Layout, options: SourceOptions) -> SourceResult:
    path = layout.path
    has_lists = options.train_list is not None or options.test_list is not None
    if options.test_every and has_lists:
        raise SourceError("colmap: give either --test-every or --train-list/--test-list, not both")
    if not options.test_every and not has_lists:
        raise SourceError(
            f"{path}: a COLMAP model has no train/test split; pass --test-every K (every K-th "
            "image by name is test) or --train-list/--test-list FILE"
        )
    if layout.single_scene:
        model = colmap_model(path)
        assert model is not None
        project = _project_of(model) if path == model else path
        projects = {project.name: (project, model)}
        root, name = project.parent, options.name or project.name
        prefix_of = {project.name: ""}
    else:
        if options.images is not None:
            raise SourceError("--images applies to a single COLMAP model, not a folder of them")
        projects = {}
        for child in sorted(p for p in path.iterdir() if p.is_dir()):
            model = colmap_model(child)
            if model is not None:
                projects[child.name] = (child, model)
        root, name = path, options.name or path.name
        prefix_of = {scene: f"{scene}/" for scene in projects}
    faults = Faults(name, options.on_error)
    lists = {}
    if options.train_list is not None:
        lists["train"] = read_list(options.train_list)
    if options.test_list is not None:
        lists["test"] = read_list(options.test_list)
    chosen = select_scenes(list(projects), options.scenes, str(path))
    records: list[Record] = []
    known: set[str] = set()
    for scene in chosen:
        project, model = projects[scene]
        images = _image_folder(project, model, options.images)
        entries = read_model(model, faults, scene)
        fovs = read_fovs(model)
        entries = [(n, v, fovs.get(c), w) for n, v, c, w in entries]  # camera -> its fov
        known.update(prefix_of[scene] + e[0] for e in entries)
        records += scene_records(
            name, scene, root, images, entries, options, lists, prefix_of[scene], faults
        )
    if lists:
        ignored = tuple(prefix_of[s] for s in projects if s not in chosen)
        _check_lists(lists, known, ignored, faults)
    where = {s: str(projects[s][1]) for s in chosen}
    return finish(name, "colmap", root, records, faults, where)


def scene_records(dataset, scene, root, images: Path, entries, options, lists, prefix, faults,
                   splits: dict[str, str | None] | None = None):
    """The records of one model's images; ``splits`` (image name -> split, None: left
    out) when the caller knows them, else from ``--test-every`` or the lists."""
    tree = DirTree(images, allow_outside=options.allow_outside)
    try:
        base = images.relative_to(root).as_posix() + "/"
    except ValueError:
        base = images.as_posix() + "/"
    seen: dict[str, str] = {}
    unique = []
    for name, numbers, fov, where in entries:
        source = base + name
        if name in seen:
            reason = f"{name} is registered again (first at {earlier(seen[name], where)})"
            faults.sample(where, reason, source, scene)
            continue
        seen[name] = where
        unique.append((name, numbers, fov, where))
    if splits is None:
        splits = _splits([e[0] for e in unique], options, lists, prefix)
    else:
        splits = {e[0]: splits.get(e[0]) for e in unique}
    rows: list[Row] = []
    numbers: list[list[float]] = []
    fovs: list[float | None] = []
    kept = [e for e in unique if splits[e[0]] is not None]
    seqs = [PurePosixPath(e[0]).parent.as_posix().replace("/", "-") for e in kept]
    seqs = [s if s != "." else "main" for s in seqs]
    frames = frame_names([e[0] for e in kept], [(scene, s) for s in seqs])
    for (name, values, fov, where), seq, frame in zip(kept, seqs, frames, strict=True):
        source = base + name
        reason = tree.image_fault(name)
        if reason is not None:
            faults.sample(where, reason, source, scene)
            continue
        rows.append(Row(scene, splits[name], seq, frame, source, images / name, None, where))
        numbers.append(values)
        fovs.append(fov)
    if not rows:
        return []
    arr = np.asarray(numbers, dtype=np.float64)
    quats, q_reasons, renormalised = check_quaternions(arr[:, :4])
    reasons = merge_reasons(q_reasons, check_finite(arr[:, 4:], "translation"))
    keep = keep_good(rows, reasons, faults)
    faults.note_renormalised(rows, renormalised & keep)
    if not keep.any():
        return []
    positions, orientations = pose_from_w2c(quats[keep], arr[keep, 4:])
    return to_records(
        dataset, [r for r, k in zip(rows, keep, strict=True) if k], positions, orientations,
        hfov_deg=[f for f, k in zip(fovs, keep, strict=True) if k],
    )
