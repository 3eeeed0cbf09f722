"""What a capture folder holds: scenes, each a set of walks (a folder of photos or a video).

A *scene folder* holds one entry per walk: a sub-folder of images (``walk-01/``) or a video
file (``walk-02.mp4``). A *capture* is a scene folder itself, or a folder of scene folders
(one scene each). The rule that tells them apart: a folder with a walk directly inside it (a
video, or a sub-folder holding images) is a scene folder; otherwise its sub-folders are.
Other files (notes, a ``.DS_Store``, a table of known positions) are passed over and named.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from msapr.config.errors import MsaprError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".m4v", ".webm")


class CaptureError(MsaprError):
    """A capture that cannot be mapped as it is; the message names the file or option."""


@dataclass(frozen=True)
class Walk:
    """One walk: ``kind`` ``images`` (``path`` a folder, ``images`` its files in name order)
    or ``video`` (``path`` the video file). ``name``: the folder's name or the video's stem."""

    name: str
    kind: Literal["images", "video"]
    path: Path
    images: tuple[Path, ...] = ()


@dataclass(frozen=True)
class CaptureScene:
    name: str
    folder: Path
    walks: tuple[Walk, ...]
    ignored: tuple[Path, ...] = ()

    def walk(self, name: str) -> Walk:
        for w in self.walks:
            if w.name == name:
                return w
        raise KeyError(name)


def _visible(path: Path) -> bool:
    return not path.name.startswith(".")


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir()
                  if _visible(p) and p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def _is_scene_folder(folder: Path) -> bool:
    for p in folder.iterdir():
        if not _visible(p):
            continue
        if _is_video(p) or (p.is_dir() and _images_in(p)):
            return True
    return False


def read_scene(folder: Path) -> CaptureScene:
    """The walks of one scene folder, in name order; errors for a walk with no images or
    two walks of one name (``walk-01/`` beside ``walk-01.mp4``)."""
    walks: list[Walk] = []
    ignored: list[Path] = []
    for p in sorted(folder.iterdir()):
        if not _visible(p):
            continue
        if p.is_dir():
            images = _images_in(p)
            if not images:
                inner = [q.name for q in p.iterdir() if _visible(q)][:3]
                what = f" (it holds {', '.join(inner)}{', ...' if len(inner) == 3 else ''})" \
                    if inner else ""
                raise CaptureError(
                    f"{p}: a walk with no images{what}; a walk is a folder of photos "
                    f"({', '.join(IMAGE_SUFFIXES)}) or one video file; remove it or move its "
                    "images in")
            walks.append(Walk(p.name, "images", p, tuple(images)))
        elif _is_video(p):
            walks.append(Walk(p.stem, "video", p))
        else:
            ignored.append(p)
    names = [w.name for w in walks]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise CaptureError(f"{folder}: two walks named {twice[0]!r} (a folder and a video?); "
                           "rename one: frames are named <walk>/<frame>")
    if not walks:
        raise CaptureError(f"{folder}: no walks (sub-folders of photos or video files)")
    return CaptureScene(folder.name, folder, tuple(walks), tuple(ignored))


def find_scenes(capture: Path, only: list[str] | None = None) -> list[CaptureScene]:
    """The scenes of ``capture`` (a scene folder or a folder of them), ``only`` the named
    ones when given (each must exist)."""
    capture = Path(capture)
    if not capture.is_dir():
        raise CaptureError(f"{capture}: no such folder; give a folder of walks (photo folders "
                           "or videos) or a folder of such scene folders")
    if _is_scene_folder(capture):
        scenes = [read_scene(capture)]
    else:
        folders = sorted(p for p in capture.iterdir() if _visible(p) and p.is_dir())
        scenes = [read_scene(f) for f in folders if any(_visible(q) for q in f.iterdir())]
        if not scenes:
            raise CaptureError(
                f"{capture}: no walks found; a scene folder holds one sub-folder of photos or "
                "one video file per walk (walk-01/, walk-02.mp4, ...)")
    return pick_scenes(scenes, only, capture)


def pick_scenes(scenes: list[CaptureScene], only: list[str] | None, capture: Path
                ) -> list[CaptureScene]:
    """``only`` the named scenes of ``scenes`` (all without names; each must exist)."""
    if not only:
        return scenes
    known = {s.name for s in scenes}
    missing = [n for n in only if n not in known]
    if missing:
        raise CaptureError(f"--scene {missing[0]}: not a scene of {capture} (it has: "
                           f"{', '.join(sorted(known))})")
    return [s for s in scenes if s.name in only]
