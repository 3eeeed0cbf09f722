"""The commands' enumerated options, one ``StrEnum`` per choice of :mod:`msapr.config.choices`
(built from its values, so an option, a config file and ``--set`` accept the same strings);
typer lists them in ``--help`` and shell completion offers them. Commands pass
``option.value`` on to the library."""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from msapr.config import choices


def _options(name: str, choice: Any) -> type[StrEnum]:
    return StrEnum(name, [(v, v) for v in choices.values(choice)])


Convention = _options("Convention", choices.Convention)
Position = _options("Position", choices.Position)
QuatOrder = _options("QuatOrder", choices.QuatOrder)
OnError = _options("OnError", choices.OnError)
ImageFormat = _options("ImageFormat", choices.ImageFormat)
Layout = _options("Layout", choices.Layout)
Mixing = _options("Mixing", choices.Mixing)
Verify = _options("Verify", choices.Verify)
Split = _options("Split", choices.Split)
Precision = _options("Precision", choices.Precision)
ExportFormat = _options("ExportFormat", choices.ExportFormat)
SettingsFormat = _options("SettingsFormat", choices.SettingsFormat)
