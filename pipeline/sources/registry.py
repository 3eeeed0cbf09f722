"""The dataset formats msapr reads: one module per format, in detection order.

Every reader module declares:

* ``FORMAT``: its name (``msapr pack --format``, the ``FORMAT:PATH`` prefix, reports);
* ``OPTIONS``: the :class:`~msapr.pipeline.sources.options.SourceOptions` fields it reads,
  besides ``name`` and ``on_error`` which all share (``msapr pack --help`` lists each
  option's formats from these);
* ``DESCRIPTION``: what it reads, in one line (help texts and "cannot tell its format");
* ``detect(path) -> Layout | None``: ``path`` is this format's file or one of its scenes;
  optionally ``detect_folder(path)``: a folder of this format's files, tried last;
* ``resolve(path) -> Layout``: ``FORMAT:PATH`` forced by the user;
* ``load(layout, options) -> SourceResult``: the records, in the project's pose convention.

Detection (:mod:`msapr.pipeline.sources.detect`) and the command line derive from
:data:`READERS`; docs/sources.md "Adding a format" walks through a new one.
"""

from __future__ import annotations

from types import ModuleType

from msapr.pipeline.sources import cambridge, colmap, csvref, mapped, sevenscenes, table
from msapr.pipeline.sources.errors import SourceError

# Detection order: the first reader that recognises a path reads it (so a mapped capture is
# tried before the COLMAP models it holds, the reference CSV before the generic table, scene
# folders before COLMAP models).
READERS: tuple[ModuleType, ...] = (mapped, sevenscenes, cambridge, colmap, csvref, table)
FORMATS: tuple[str, ...] = tuple(r.FORMAT for r in READERS)
COMMON_OPTIONS = ("format", "name", "on_error", "allow_outside", "hfov_deg")


def reader(fmt: str) -> ModuleType:
    """The reader module of format ``fmt``."""
    for r in READERS:
        if r.FORMAT == fmt:
            return r
    raise SourceError(f"format {fmt!r} is not one of {', '.join(FORMATS)}")


def formats_using(option: str) -> tuple[str, ...]:
    """The formats whose reader reads the SourceOptions field ``option``."""
    return tuple(r.FORMAT for r in READERS if option in r.OPTIONS)
