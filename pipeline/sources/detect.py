"""Which format a path holds, decided from the files (or forced with ``FORMAT:PATH``).

The rules, in order (docs/sources.md repeats them for users), each reader's ``detect`` taken
in :data:`~msapr.pipeline.sources.registry.READERS` order:

1. a file, or a folder that is one scene or model, that a reader recognises (a 7Scenes or
   Cambridge scene folder or zip, a COLMAP model or its ``images.bin|txt``, a reference
   CSV, any other table file);
2. a folder whose sub-folders or zips are scenes of one format: a dataset root of that
   format (scenes of two formats side by side are an error);
3. a folder a reader recognises as a whole (a folder of reference CSVs).
"""

from __future__ import annotations

from pathlib import Path

from msapr.pipeline.sources.base import Layout
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.registry import FORMATS, READERS, reader
from msapr.pipeline.sources.scenefolders import children


def parse_spec(spec: str) -> tuple[str | None, Path]:
    """``"colmap:/data/x"`` -> ``("colmap", Path("/data/x"))``; a plain path -> ``(None, path)``."""
    head, sep, tail = spec.partition(":")
    if sep and head.lower() in FORMATS:
        return head.lower(), Path(tail).expanduser()
    return None, Path(spec).expanduser()


def _detect_one(path: Path) -> Layout | None:
    for r in READERS:
        layout = r.detect(path)
        if layout is not None:
            return layout
    return None


def _classify_root(path: Path) -> str | None:
    kinds: dict[str, list[str]] = {}
    for child in children(path):
        layout = _detect_one(child)
        if layout is not None and layout.single_scene:
            kinds.setdefault(layout.format, []).append(child.name)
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
    layout = _detect_one(path)
    if layout is not None:
        return layout
    if path.is_dir():
        fmt = _classify_root(path)
        if fmt is not None:
            return Layout(fmt, path, False)
        for r in READERS:
            folder = getattr(r, "detect_folder", None)
            layout = folder(path) if folder is not None else None
            if layout is not None:
                return layout
    raise SourceError(
        f"{path}: cannot tell its format. Expected "
        + "; ".join(f"{r.DESCRIPTION} ({r.FORMAT})" for r in READERS)
        + ". Force one with FORMAT:PATH, FORMAT one of " + ", ".join(FORMATS))


def resolve(fmt: str | None, path: Path) -> Layout:
    """:func:`detect`, or for a forced format only whether ``path`` is one scene or a root."""
    if fmt is None:
        return detect(path)
    r = reader(fmt)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    return r.resolve(path)
