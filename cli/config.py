"""`msapr config`: print a preset's resolved settings, as a file `--config` accepts."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from msapr.config.run import PRESETS, resolve
from msapr.config.structured import load_file, parse_overrides, to_dict


def command(
    preset: str = typer.Option("tiny", help=f"Preset to start from: {', '.join(PRESETS)}."),
    config: list[Path] = typer.Option([], "--config", help="JSON or TOML settings file(s)."),
    set_: list[str] = typer.Option([], "--set", help="Override one setting: KEY=VALUE."),
) -> None:
    """Print the resolved settings of a preset (+ files, + --set) as JSON."""
    cfg = resolve(preset, [load_file(p) for p in config], parse_overrides(set_))
    typer.echo(json.dumps(to_dict(cfg), indent=2))
