"""`msapr config`: print a preset's resolved settings, as a file `--config` accepts."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from msapr.cli.choices import SettingsFormat
from msapr.config.errors import MsaprError
from msapr.config.extras import install_hint
from msapr.config.redact import redact
from msapr.config.run import PRESETS, resolve
from msapr.config.structured import load_file, parse_overrides, to_dict


def command(
    preset: str = typer.Option("tiny", help=f"Preset to start from: {', '.join(PRESETS)}."),
    config: list[Path] = typer.Option([], "--config", help="JSON, TOML or YAML settings "
                                      "file(s)."),
    set_: list[str] = typer.Option([], "--set", help="Override one setting: KEY=VALUE."),
    fmt: SettingsFormat = typer.Option(SettingsFormat("json"), "--format", help="json, or yaml "
                                       "(needs PyYAML: the yaml extra)."),
) -> None:
    """Print the resolved settings of a preset (+ files, + --set) as JSON or YAML, credentials
    redacted."""
    cfg = resolve(preset, [load_file(p) for p in config], parse_overrides(set_),
                  sources=[str(p) for p in config])
    if fmt == "json":
        typer.echo(json.dumps(redact(to_dict(cfg)), indent=2))
        return
    try:
        import yaml
    except ImportError:
        raise MsaprError(f"--format yaml needs PyYAML: {install_hint('yaml')}") from None
    typer.echo(yaml.safe_dump(redact(to_dict(cfg)), sort_keys=False,
                              default_flow_style=False), nl=False)
