"""`msapr train`: train one MS-Transformer on every selected scene of one or more packs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from msapr.cli.storage import check_data, parse_storage_options, storage_option
from msapr.config.errors import MsaprError
from msapr.config.run import resolve, run_config_from_dict
from msapr.config.structured import load_file, merge, parse_overrides


def _overrides(set_: list[str], **options: Any) -> dict[str, Any]:
    """``--set`` items, then the dedicated options (they win), as one nested dict."""
    out = parse_overrides(set_)
    for dotted, value in options.items():
        if value is None or value == []:
            continue
        section, key = dotted.split(".")
        out.setdefault(section, {})[key] = value
    return out


def command(
    data: list[str] = typer.Option(..., "--data", help="Pack (msapr pack): a folder or a URL "
                                   "(s3://bucket/pack, gs://, az://, https://, pipe:); repeat "
                                   "for several packs. Scenes from all packs train together."),
    out: Path = typer.Option(..., "--out", help="Run directory: last.pt, best.pt, step-*.pt, "
                             "config.json, metrics.jsonl."),
    preset: str = typer.Option(None, help="Settings to start from: tiny (default), paper, "
                               "reference-7scenes, reference-cambridge. Not with --resume."),
    config: list[Path] = typer.Option([], "--config", help="JSON or TOML settings file(s) "
                                      "applied over the preset (as `msapr config` prints)."),
    set_: list[str] = typer.Option([], "--set", help="Override one setting, KEY=VALUE, e.g. "
                                   "--set train.lr=3e-4. Repeatable."),
    steps: int = typer.Option(None, help="Optimiser steps in total (train.steps)."),
    epochs: float = typer.Option(None, help="Passes over the training data instead of "
                                 "--steps, at the global batch size (train.epochs)."),
    batch_size: int = typer.Option(None, help="Images per step PER RANK (train.batch_size); "
                                   "the global batch is this times the number of processes."),
    seed: int = typer.Option(None, help="Seed of weights, data order and augmentation."),
    checkpoint_every: int = typer.Option(None, help="Write RUN/last.pt and a periodic "
                                         "checkpoint every N steps (train.checkpoint_every)."),
    device: str = typer.Option(None, help="auto (CUDA when present), cpu, cuda or cuda:N."),
    dataset: list[str] = typer.Option([], "--dataset", help="Train only on this dataset "
                                      "(repeatable; default: every dataset in the packs)."),
    scene: list[str] = typer.Option([], "--scene", help="Train only on this scene, "
                                    "DATASET/SCENE or SCENE (repeatable; default: all)."),
    mixing: str = typer.Option(None, help="How scenes share the batches: natural "
                               "(by size), uniform, temperature or weights (data.mixing)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its "
                                "last.pt exactly (same losses as if never stopped)."),
    init_from: Path = typer.Option(None, "--init-from", help="Start a NEW run from this "
                                   "checkpoint's weights; scenes it does not know get new "
                                   "queries (incremental scenes)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress."),
    storage_option: list[str] = storage_option(),
) -> None:
    """Train one MS-Transformer for every selected scene of the packs.

    Runs on the GPU when CUDA is present, else on the CPU. For several processes (GPUs or
    machines) start it under torchrun:

        torchrun --nproc-per-node N --no-python msapr train --data DIR --out RUN

    Each rank reads its own part of the stream with --batch-size images per step; only rank 0
    writes. Interrupted runs continue with --resume.
    """
    from msapr.model.checkpoint import read_checkpoint
    from msapr.train.loop import train

    if steps is not None and epochs is not None:
        raise MsaprError("--steps and --epochs both given: pass one")
    check_data(data)
    overrides = _overrides(
        set_, **{
            "train.steps": steps, "train.epochs": epochs if epochs is not None else (
                0.0 if steps is not None else None),
            "train.batch_size": batch_size, "train.seed": seed,
            "train.checkpoint_every": checkpoint_every, "train.device": device,
            "data.datasets": dataset, "data.scenes": scene, "data.mixing": mixing,
            "data.storage_options": parse_storage_options(storage_option) or None,
        })
    if resume:
        if preset is not None or config:
            raise MsaprError("--resume uses the run's saved settings; drop --preset/--config "
                             "(--set, --steps and --epochs may extend it)")
        saved = read_checkpoint(out / "last.pt")
        cfg = merge(run_config_from_dict(saved["config"]), overrides)
    else:
        cfg = resolve(preset or "tiny", [load_file(p) for p in config], overrides)
    last = train(cfg, data, out, resume=resume, init_from=init_from, progress=progress)
    typer.echo(f"wrote {last}")
