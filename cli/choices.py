"""The choices of a pose file's conventions, shared by `msapr pack` (table and reference CSV
sources) and `msapr synth --trajectory`: the option values are those of
:class:`msapr.pipeline.sources.options.SourceOptions`."""

from __future__ import annotations

from enum import StrEnum


class Convention(StrEnum):
    c2w = "c2w"
    w2c = "w2c"


class Position(StrEnum):
    centre = "centre"
    translation = "translation"


class QuatOrder(StrEnum):
    wxyz = "wxyz"
    xyzw = "xyzw"
