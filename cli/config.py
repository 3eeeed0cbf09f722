"""`msapr config`: print a preset's resolved settings, as a file `--config` accepts."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from msapr.cli.choices import Logger, Mixing, Preset, SettingsFormat, plain
from msapr.cli.shaping import option, shaping_overrides, with_length
from msapr.config.errors import MsaprError
from msapr.config.extras import install_hint
from msapr.config.redact import redact
from msapr.config.run import resolve
from msapr.config.structured import load_file, to_dict


def command(
    preset: Preset = typer.Option(Preset("tiny"), help="Preset to start from."),
    config: list[Path] = typer.Option([], "--config", help="JSON, TOML or YAML settings "
                                      "file(s)."),
    set_: list[str] = typer.Option([], "--set", help="Override one setting: KEY=VALUE."),
    steps: int = option("steps"),
    epochs: float = option("epochs"),
    batch_size: int = option("batch_size"),
    seed: int = option("seed"),
    checkpoint_every: int = option("checkpoint_every"),
    device: str = option("device"),
    dataset: list[str] = option("dataset"),
    scene: list[str] = option("scene"),
    mixing: Mixing = option("mixing"),
    threads: int = option("threads"),
    logger: list[Logger] = option("logger"),
    fmt: SettingsFormat = typer.Option(SettingsFormat("json"), "--format", help="json, or yaml "
                                       "(needs PyYAML: the yaml extra)."),
) -> None:
    """Print the resolved settings of a preset (+ files, + --set, + the options that shape a
    run, as `msapr train` takes them) as JSON or YAML, credentials redacted."""
    overrides, length = shaping_overrides(
        set_, steps=steps, epochs=epochs, batch_size=batch_size, seed=seed,
        checkpoint_every=checkpoint_every, device=device, threads=threads, logger=logger,
        dataset=dataset, scene=scene, mixing=mixing)
    cfg = with_length(resolve(plain(preset), [load_file(p) for p in config], overrides,
                              sources=[str(p) for p in config]), length)
    if fmt == "json":
        typer.echo(json.dumps(redact(to_dict(cfg)), indent=2))
        return
    try:
        import yaml
    except ImportError:
        raise MsaprError(f"--format yaml needs PyYAML: {install_hint('yaml')}") from None
    typer.echo(yaml.safe_dump(redact(to_dict(cfg)), sort_keys=False,
                              default_flow_style=False), nl=False)
