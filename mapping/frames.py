"""A scene's frames, ready for structure from motion: ``images/<walk>/<frame>`` in the work
folder.

Photos are linked as they are, or written again when they must change: turned upright by
their EXIF orientation (COLMAP reads the stored pixels, and a pose refers to the pixels the
pack stores), shrunk to ``max_size`` on the long side, or converted to PNG when COLMAP
cannot read their format. Videos are sampled (:mod:`msapr.mapping.video`). A frame that
cannot be decoded is listed with its reason, never silently dropped. Each walk's folder
gets a marker when complete, so a rerun reuses it.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from msapr.manifests.images import ImageFault, open_image, to_rgb
from msapr.mapping.capture import CaptureError, CaptureScene, Walk
from msapr.mapping.video import sample_video
from msapr.storage.atomic import write_bytes, write_text
from PIL import Image, ImageOps

_KEEP_SUFFIXES = (".jpg", ".jpeg", ".png")  # what COLMAP's image reader takes as it is
_DONE = ".done.json"


@dataclass(frozen=True)
class FrameSampling:
    """How walks become frames: ``max_size`` (long side in pixels; 0 keeps the size) for
    every frame; for videos ``fps`` (frames per second of video) or ``every`` (every K-th
    frame), the sharpest frame of each window of that length kept."""

    max_size: int = 1024
    fps: float = 2.0
    every: int = 0


@dataclass(frozen=True)
class Frame:
    """One prepared frame: ``name`` is ``<walk>/<file>`` (its name in the model and the
    output); ``source`` is what it came from (a photo's path, or ``video.mp4#frame``)."""

    name: str
    walk: str
    source: str


@dataclass
class SceneFrames:
    frames: list[Frame]
    unusable: list[tuple[str, str]]  # (<walk>/<file>, reason)


def _encode(img: Image.Image, suffix: str) -> bytes:
    buf = io.BytesIO()
    if suffix in (".jpg", ".jpeg"):
        img.save(buf, "JPEG", quality=95, subsampling=0)
    else:
        img.save(buf, "PNG", compress_level=1)
    return buf.getvalue()


def _shrink(img: Image.Image, max_size: int) -> Image.Image:
    w, h = img.size
    if max_size <= 0 or max(w, h) <= max_size:
        return img
    k = max_size / max(w, h)
    return img.resize((max(1, round(w * k)), max(1, round(h * k))), Image.Resampling.LANCZOS)


def prepare_photo(src: Path, dst_folder: Path, max_size: int) -> str:
    """Link or write ``src`` into ``dst_folder``; returns the file name used (the original
    name, with ``.png`` for formats COLMAP does not read). Raises ImageFault."""
    suffix = src.suffix.lower()
    name = src.name if suffix in _KEEP_SUFFIXES else src.stem + ".png"
    dst = dst_folder / name
    with open(src, "rb") as f:
        img = open_image(f)
    orientation = img.getexif().get(0x0112, 1)
    needs = (orientation not in (0, 1) or suffix not in _KEEP_SUFFIXES
             or (max_size > 0 and max(img.size) > max_size) or img.mode != "RGB")
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    if not needs:
        os.symlink(src.resolve(), dst)
        return name
    img = to_rgb(ImageOps.exif_transpose(img))
    write_bytes(dst, _encode(_shrink(img, max_size), dst.suffix.lower()))
    return name


def _marker(folder: Path) -> dict | None:
    try:
        return json.loads((folder / _DONE).read_text())
    except (OSError, ValueError):
        return None


def prepare_walk(walk: Walk, images: Path, sampling: FrameSampling, log
                 ) -> tuple[list[Frame], list[tuple[str, str]]]:
    """The frames of one walk in ``images/<walk>/`` (reused when a complete earlier run made
    them with the same settings); frames that cannot be decoded come back with the reason."""

    folder = images / walk.name
    wanted = {"kind": walk.kind, "source": str(walk.path.resolve()),
              "max_size": sampling.max_size}
    if walk.kind == "video":
        wanted |= {"fps": sampling.fps, "every": sampling.every}
    else:
        wanted["photos"] = [p.name for p in walk.images]
    done = _marker(folder)
    if done is not None and done.get("settings") == wanted:
        frames = [Frame(f"{walk.name}/{n}", walk.name, s) for n, s in done["frames"]]
        return frames, [tuple(u) for u in done["unusable"]]
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    frames: list[Frame] = []
    unusable: list[tuple[str, str]] = []
    if walk.kind == "video":
        for index, name in sample_video(walk.path, folder, sampling, log):
            frames.append(Frame(f"{walk.name}/{name}", walk.name, f"{walk.path}#{index}"))
    else:
        for src in walk.images:
            try:
                name = prepare_photo(src, folder, sampling.max_size)
            except (ImageFault, OSError) as e:
                unusable.append((f"{walk.name}/{src.name}", f"cannot decode the image ({e})"))
                continue
            frames.append(Frame(f"{walk.name}/{name}", walk.name, str(src)))
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})[0]
        raise CaptureError(f"{walk.path}: two photos become the frame {twice} (the same name "
                           "with another extension?); rename one")
    record = {"settings": wanted, "frames": [[f.name.split("/", 1)[1], f.source] for f in frames],
              "unusable": unusable}
    write_text(folder / _DONE, json.dumps(record))
    return frames, unusable


def prepare_scene(scene: CaptureScene, images: Path, sampling: FrameSampling, log
                  ) -> SceneFrames:
    """Every walk of ``scene`` prepared under ``images``; walks no longer in the capture are
    removed so that a rerun maps what the capture holds now."""
    images.mkdir(parents=True, exist_ok=True)
    names = {w.name for w in scene.walks}
    for old in images.iterdir():
        if old.is_dir() and old.name not in names:
            shutil.rmtree(old)
    out = SceneFrames([], [])
    for walk in scene.walks:
        frames, unusable = prepare_walk(walk, images, sampling, log)
        if not frames:
            raise CaptureError(f"{walk.path}: no frame of this walk could be read "
                               f"({unusable[0][1] if unusable else 'no frames'})")
        out.frames += frames
        out.unusable += unusable
    return out
