"""The commands' enumerated options, one ``StrEnum`` per choice of :mod:`msapr.config.choices`
(built from its values, so an option, a config file and ``--set`` accept the same strings);
typer lists them in ``--help`` and shell completion offers them. Commands pass
``option.value`` on to the library. Options whose values are open (``--device cuda:N``, a
source ``--format``) keep plain strings and offer their usual values to completion."""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from msapr.config import choices
from msapr.config.run import PRESETS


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
Logger = _options("Logger", choices.Logger)
Preset = StrEnum("Preset", [(name, name) for name in PRESETS])

DEVICES = ("auto", "cpu", "cuda", "cuda:0", "cuda:1")
DEVICE_HELP = "auto (CUDA when present), cpu, cuda, cuda:N."


def completer(values):
    """A typer ``autocompletion`` offering ``values`` that start with what was typed."""
    return lambda incomplete: [v for v in values if v.startswith(incomplete)]


complete_device = completer(DEVICES)


def plain(value: Any) -> Any:
    """An option's value as the library takes it: a choice's string, lists element-wise."""
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value.value if isinstance(value, StrEnum) else value
