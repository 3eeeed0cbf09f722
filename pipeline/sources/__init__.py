"""Dataset readers: native files -> :class:`Record` lists in the project's pose convention.

``load_source(spec, options)`` is the one entry point. ``spec`` is a dataset root, a single
scene (folder or zip; ``options.name`` then names the dataset), or ``FORMAT:PATH`` to force
a format (``7scenes``, ``cambridge``, ``csv``, ``colmap``, ``table``). The format is
detected from the files (:mod:`.detect`) and reported in :attr:`SourceResult.format`.

Records come sorted by ``(scene, seq, frame)``; ``source`` is the image's path relative
to the dataset root (``SourceResult.root``), the same whether the dataset is unpacked or
still in its official zips. Images are not decoded here (the packer does that); their
presence is checked. Bad samples follow ``options.on_error``: ``fail`` raises
:class:`SourceError` at the first, ``skip`` lists them in ``SourceResult.rejects``.
"""

from __future__ import annotations

import dataclasses

from msapr.pipeline.sources.base import Layout, Record, Reject, SourceResult
from msapr.pipeline.sources.detect import detect, parse_spec, resolve
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.registry import FORMATS, READERS, reader

__all__ = [
    "FORMATS",
    "READERS",
    "Layout",
    "Record",
    "Reject",
    "SourceError",
    "SourceOptions",
    "SourceResult",
    "detect",
    "load_source",
]


def load_source(spec: str, options: SourceOptions | None = None) -> SourceResult:
    """Read one dataset: every usable image with its pose, plus the rejects (``skip``).

    ``options.format`` forces a format like the ``FORMAT:`` prefix does (they must agree
    when both are given).
    """
    options = options or SourceOptions()
    fmt, path = parse_spec(str(spec))
    if options.format is not None:
        if options.format not in FORMATS:
            raise SourceError(f"--format: {options.format!r} is not one of {', '.join(FORMATS)}")
        if fmt is not None and fmt != options.format:
            raise SourceError(f"{spec}: says format {fmt!r} but --format is {options.format!r}")
        fmt = options.format
    layout = resolve(fmt, path)
    result = reader(layout.format).load(layout, options)
    if options.hfov_deg is not None:  # --hfov: the user's field of view for every image
        result.records = [dataclasses.replace(r, hfov_deg=float(options.hfov_deg))
                          for r in result.records]
    return result
