"""The world frame of a mapped scene: metres and gravity's up, from what the user knows.

Structure from motion knows its world up to a similarity. One of three choices fixes it:

* ``scale-from``: a CSV ``image_a,image_b,distance_m`` of known distances between camera
  centres (a tape measure between two spots): the scale is their median ratio; the axes are
  gravity-aligned (below).
* ``align-to``: known camera positions of some frames in metres (a total station, ARKit or
  ARCore, GPS in a local metric frame), a table with columns ``image,x,y,z`` (pack's table
  names; ``scene`` too for a capture of several scenes): a robust similarity fit, so a few
  wrong positions are named and left out. The known frame's axes are kept.
* ``sfm``: no scale; reports say "SfM units". Axes gravity-aligned.

Gravity: a hand-held or head-height camera is held upright, so the mean of the cameras' up
axes (``-y`` in the camera, x right, y down, z forward) is the world's up; it becomes +z,
the longest horizontal spread of the camera centres +x, their mean the origin. Frames are
named as in the capture, relative to the scene folder (``walk-01/000012.png``); the file
extension may be left out (a video's frames become ``.jpg``).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
from msapr.geometry.pose import quat_to_matrix
from msapr.geometry.similarity import (
    NoConsensusError,
    Similarity,
    fit_similarity_robust,
    rotation_to_z_up,
)
from msapr.mapping.capture import CaptureError
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.table import ALIASES, read_table

SCALE_AGREEMENT = 0.1  # known distances whose scales differ more than this contradict


def frame_key(name: str) -> str:
    """``walk/frame`` without the extension: how known frames are matched to mapped ones."""
    p = PurePosixPath(name.strip().replace("\\", "/"))
    return str(p.with_suffix("")) if p.suffix else str(p)


@dataclass(frozen=True)
class Distance:
    scene: str | None
    a: str
    b: str
    metres: float
    where: str


@dataclass(frozen=True)
class KnownPosition:
    scene: str | None
    image: str
    position: tuple[float, float, float]
    where: str


@dataclass
class Alignment:
    """The similarity from the model's world to the scene's, and what it rests on."""

    transform: Similarity
    units: str  # "m" or "sfm"
    source: str  # one line for reports: how scale and axes were fixed
    details: dict = field(default_factory=dict)


def read_distances(path: Path) -> list[Distance]:
    """The rows of a ``--scale-from`` CSV (a header line is optional; a ``scene`` column
    names each row's scene when the capture has several)."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise CaptureError(f"--scale-from {path}: cannot read ({e})") from None
    rows = [(n, r) for n, r in enumerate(csv.reader(text.splitlines()), 1)
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    header = None
    if rows and rows[0][1][-1].strip().lower() in ("distance_m", "distance", "metres", "m"):
        header = [c.strip().lower() for c in rows[0][1]]
        rows = rows[1:]
    out = []
    for n, r in rows:
        where = f"{path}:{n}"
        cells = [c.strip() for c in r]
        scene = None
        if header is not None and "scene" in header:
            scene = cells[header.index("scene")] if len(cells) == len(header) else None
            cells = [c for c, h in zip(cells, header, strict=False) if h != "scene"]
        if len(cells) != 3:
            raise CaptureError(f"{where}: expected image_a,image_b,distance_m, found "
                               f"{len(cells)} fields")
        try:
            metres = float(cells[2])
        except ValueError:
            raise CaptureError(f"{where}: {cells[2]!r} is not a distance in metres") from None
        if not (math.isfinite(metres) and metres > 0):
            raise CaptureError(f"{where}: the distance must be a positive number of metres")
        if frame_key(cells[0]) == frame_key(cells[1]):
            raise CaptureError(f"{where}: a distance between a frame and itself")
        out.append(Distance(scene, cells[0], cells[1], metres, where))
    if not out:
        raise CaptureError(f"--scale-from {path}: no distances (one line per pair: "
                           "image_a,image_b,distance_m)")
    return out


def read_known_positions(path: Path) -> list[KnownPosition]:
    """The rows of an ``--align-to`` table (CSV or Parquet; columns image, x, y, z and
    optionally scene, named as pack's tables name them)."""

    wanted = ("image", "x", "y", "z", "scene")

    def mapping_for(header: list[str], file: Path) -> dict[str, str]:
        by_lower = {h.strip().lower(): h for h in header}
        out = {}
        for logical in wanted:
            found = next((by_lower[a] for a in ALIASES[logical] if a in by_lower), None)
            if found is None and logical != "scene":
                raise CaptureError(f"--align-to {file}: no column for {logical!r} (looked for "
                                   f"{', '.join(ALIASES[logical])}; it has: {', '.join(header)})")
            if found is not None:
                out[logical] = found
        return out

    if not Path(path).is_file():
        raise CaptureError(f"--align-to {path}: no such file")
    try:
        table = read_table(Path(path), mapping_for)
    except SourceError as e:
        raise CaptureError(f"--align-to: {e}") from None
    out = []
    for i, where in enumerate(table.locations):
        image = table.cells["image"][i]
        xyz = []
        for axis in "xyz":
            try:
                xyz.append(float(table.cells[axis][i]))
            except (TypeError, ValueError):
                raise CaptureError(f"{where}: {axis} = {table.cells[axis][i]!r} is not a "
                                   "number (metres)") from None
        if not image or not all(math.isfinite(v) for v in xyz):
            raise CaptureError(f"{where}: needs an image name and finite x, y, z")
        scene = table.cells["scene"][i] if "scene" in table.cells else None
        out.append(KnownPosition(scene or None, str(image), tuple(xyz), where))
    if not out:
        raise CaptureError(f"--align-to {path}: no rows")
    return out


def for_scene(rows: list, scene: str, several: bool, option: str) -> list:
    """The rows that belong to ``scene``: all of them for a one-scene capture, else those
    whose ``scene`` column names it."""
    if not several:
        return [r for r in rows if r.scene in (None, scene)]
    if any(r.scene is None for r in rows):
        raise CaptureError(f"{option}: the capture has several scenes; give each row's scene "
                           f"in a 'scene' column ({rows[0].where})")
    return [r for r in rows if r.scene == scene]


def gravity_frame(centres: np.ndarray, orientations: np.ndarray) -> Similarity:
    """Up = the cameras' mean up axis -> +z; the centres' main horizontal spread -> +x; the
    centres' mean -> the origin (no scaling)."""
    up = -(quat_to_matrix(orientations)[:, :, 1]).mean(0)  # camera y points down
    if np.linalg.norm(up) < 1e-6:
        up = np.array([0.0, 0.0, 1.0])
    rot = rotation_to_z_up(up)
    flat = (centres - centres.mean(0)) @ rot.T
    forward = None
    if len(flat) >= 2:
        _, _, vt = np.linalg.svd(flat[:, :2], full_matrices=False)
        forward = rot.T @ np.array([vt[0, 0], vt[0, 1], 0.0])
    rot = rotation_to_z_up(up, forward)
    return Similarity(1.0, rot, -rot @ centres.mean(0))


def _lookup(names: list[str], option: str, scene: str, video_walks: frozenset[str]):
    index = {frame_key(n): i for i, n in enumerate(names)}

    def find(image: str, where: str, unregistered: dict[str, str]) -> int:
        key = frame_key(image)
        if key in index:
            return index[key]
        if key in unregistered:
            raise CaptureError(f"{where}: {image} was not registered ({unregistered[key]}); "
                               f"name another frame in {option}")
        if key.split("/", 1)[0] in video_walks:
            raise NotSampled(f"{where}: {image} is not among the frames sampled from the "
                             f"video (they are named by frame index, e.g. {names[0]}; "
                             "--fps/--every choose them); name a sampled frame")
        raise CaptureError(f"{where}: {image} is not a frame of scene {scene} (frames are "
                           f"named <walk>/<frame>, e.g. {names[0]})")

    return find


class NotSampled(CaptureError):
    """A known frame of a video walk that sampling did not keep."""


def scale_from_distances(names: list[str], centres: np.ndarray, orientations: np.ndarray,
                         rows: list[Distance], scene: str, unregistered: dict[str, str],
                         video_walks: frozenset[str] = frozenset()) -> Alignment:
    find = _lookup(names, "--scale-from", scene, video_walks)
    scales = []
    for r in rows:
        i, j = find(r.a, r.where, unregistered), find(r.b, r.where, unregistered)
        d = float(np.linalg.norm(centres[i] - centres[j]))
        if d <= 0:
            raise CaptureError(f"{r.where}: {r.a} and {r.b} have the same camera centre")
        scales.append(r.metres / d)
    scale = float(np.median(scales))
    off = [(r, s) for r, s in zip(rows, scales, strict=True)
           if abs(s / scale - 1) > SCALE_AGREEMENT]
    if off:
        r, s = off[0]
        raise CaptureError(
            f"{r.where}: this distance gives a scale {s / scale:.2f}x the others' (median of "
            f"{len(rows)}); the known distances contradict each other: check the frames and "
            "the measurement")
    g = gravity_frame(centres, orientations)
    transform = g.then(Similarity(scale, np.eye(3), np.zeros(3)))
    spread = float(np.ptp(scales) / scale) if len(scales) > 1 else 0.0
    return Alignment(transform, "m", f"{len(rows)} known distance{'s' * (len(rows) > 1)}",
                     {"distances": len(rows), "scale_spread": spread})


def align_to_known(names: list[str], centres: np.ndarray, known: list[KnownPosition],
                   scene: str, unregistered: dict[str, str], max_error: float,
                   video_walks: frozenset[str] = frozenset()) -> Alignment:
    """A robust similarity onto ``known``; known frames that did not register, or that a
    video walk's sampling did not keep (a position per video frame is common), are left
    out and counted."""
    find = _lookup(names, "--align-to", scene, video_walks)
    src, dst, used = [], [], []
    not_sampled = 0
    for k in known:
        key = frame_key(k.image)
        if key in unregistered:
            continue  # a known frame that did not register is reported, not an error
        try:
            i = find(k.image, k.where, unregistered)
        except NotSampled:
            not_sampled += 1
            continue
        src.append(centres[i])
        dst.append(k.position)
        used.append(k)
    if len(used) < 3:
        raise CaptureError(f"--align-to: scene {scene} has {len(used)} registered frames with "
                           "known positions; give at least 3, not all on one line")
    contradiction = CaptureError(
            f"--align-to: scene {scene}: fewer than half of the {len(used)} known "
            f"positions fit one similarity within {max_error} m; they contradict each other "
            "or the reconstruction (check the table's frames and units, or raise "
            "--align-max-error)")
    try:
        fit, inliers = fit_similarity_robust(np.array(src), np.array(dst), max_error)
    except NoConsensusError:
        raise contradiction from None
    except ValueError as e:
        raise CaptureError(f"--align-to: scene {scene}: the known positions cannot fix the "
                           f"frame ({e}); give at least 3 positions not on one line") from None
    if inliers.sum() < max(3, math.ceil(0.5 * len(used))):
        raise CaptureError(
            f"--align-to: scene {scene}: only {int(inliers.sum())} of {len(used)} known "
            f"positions fit one similarity within {max_error} m; they contradict each other "
            "or the reconstruction (check the table's frames and units, or raise "
            "--align-max-error)")
    residual = np.linalg.norm(fit.points(np.array(src)) - np.array(dst), axis=1)
    rms = float(np.sqrt((residual[inliers] ** 2).mean()))
    outliers = [u.where for u, ok in zip(used, inliers, strict=True) if not ok]
    source = f"{int(inliers.sum())} known positions (rms {rms:.3f} m)"
    return Alignment(fit, "m", source, {"known": len(used), "inliers": int(inliers.sum()),
                                         "rms_m": rms, "outliers": outliers,
                                         "not_sampled": not_sampled})


def no_scale(centres: np.ndarray, orientations: np.ndarray) -> Alignment:
    return Alignment(gravity_frame(centres, orientations), "sfm", "none (SfM units)", {})
