"""`msapr train`: train one MS-Transformer on every selected scene of one or more packs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from msapr.cli.choices import Logger, Mixing, Preset, plain
from msapr.cli.shaping import option, shaping_overrides, with_length
from msapr.cli.storage import check_data, parse_storage_options, storage_option
from msapr.config.errors import MsaprError
from msapr.config.run import PRESETS, resolve
from msapr.config.structured import load_file, merge

if TYPE_CHECKING:
    from msapr.train.loop import Trained


def command(
    ctx: typer.Context,
    data: list[str] = typer.Option(..., "--data", help="Pack (msapr pack): a folder or a URL "
                                   "(s3://bucket/pack, gs://, az://, https://, pipe:); repeat "
                                   "for several packs. Scenes from all packs train together."),
    out: Path = typer.Option(..., "--out", help="Run directory: last.pt, best.pt, step-*.pt, "
                             "config.json, metrics.jsonl."),
    preset: Preset = typer.Option(None, help="The recipe to start from: " + ", ".join(PRESETS)
                               + " (default: tiny; with --init-from: the source run's). Not "
                               "with --resume."),
    config: list[Path] = typer.Option([], "--config", help="JSON, TOML or YAML settings "
                                      "file(s) applied over the preset (as `msapr config` "
                                      "prints)."),
    set_: list[str] = typer.Option([], "--set", help="Override one setting, KEY=VALUE, e.g. "
                                   "--set train.lr=3e-4. Repeatable."),
    steps: int = option("steps"),
    epochs: float = option("epochs"),
    batch_size: int = option("batch_size"),
    seed: int = option("seed"),
    checkpoint_every: int = option("checkpoint_every"),
    device: str = option("device"),
    dataset: list[str] = option("dataset"),
    scene: list[str] = option("scene"),
    mixing: Mixing = option("mixing"),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its "
                                "last.pt exactly (same losses as if never stopped). "
                                "`--resume auto`: continue when --out holds a last.pt, else "
                                "start the run, so a requeued job reruns the same command "
                                "line; settings that differ from the saved run's are refused "
                                "(docs/train.md \"On a cluster\")."),
    resume_auto: bool = typer.Option(False, "--resume-auto", hidden=True,
                                     help="What `--resume auto` becomes (resume_argv)."),
    init_from: Path = typer.Option(None, "--init-from", help="Start a NEW run from this "
                                   "checkpoint's weights; scenes it does not know get new "
                                   "queries (incremental scenes)."),
    threads: int = option("threads"),
    logger: list[Logger] = option("logger"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress, "
                                  "stage and validation lines (stderr)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Print only the result and "
                               "errors: the same as --no-progress."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Resolve the recipe against the "
                                 "data, print the plan of every stage (steps, epochs, "
                                 "decays, what trains, scene draws) and exit without training."),
    json_out: bool = typer.Option(False, "--json", help="With --dry-run: the plan as JSON "
                                  "(docs/train.md)."),
    storage_option: list[str] = storage_option(),
) -> None:
    """Train one MS-Transformer for every selected scene of the packs.

    Runs on the GPU when CUDA is present, else on the CPU. For several processes (GPUs or
    machines) start it under torchrun:

        torchrun --nproc-per-node N --no-python msapr train --data DIR --out RUN

    (`msapr torchrun --nproc-per-node N train ...`: a stopped job exits 0; on SLURM
    `srun msapr train ...` with one task per GPU needs no launcher.)

    Each rank reads its own part of the stream with --batch-size images per step; only rank 0
    writes. Interrupted runs continue with --resume. SIGTERM or SIGUSR1 (what SLURM and
    Kubernetes send before a kill) finish the step, write last.pt and exit 0; rerun the same
    command with `--resume auto` to continue.
    """
    from msapr.storage import atomic
    from msapr.train import signals
    from msapr.train.loop import run_training
    from msapr.train.resume import resolve_start

    if (ctx.obj or {}).get("process"):  # msapr's own process never dies of a stop signal
        signals.hold()
    if json_out and not dry_run:
        raise MsaprError("--json goes with --dry-run (a training run writes RUN/metrics.jsonl)")
    if resume and resume_auto:
        raise MsaprError("pass --resume or --resume auto, not both")
    check_data(data)
    atomic.check_output_dir(out, "--out")
    overrides, length = shaping_overrides(
        set_, steps=steps, epochs=epochs, batch_size=batch_size, seed=seed,
        checkpoint_every=checkpoint_every, device=device, threads=threads, logger=logger,
        dataset=dataset, scene=scene, mixing=mixing)
    settings = _settings(plain(preset), config, overrides, length,
                         parse_storage_options(storage_option))
    # With --resume (auto) the resolved settings are compared with the saved run's: only
    # RESUMABLE_CHANGES may differ (msapr.train.resume names any other key).
    start = resolve_start(out, settings, resume="auto" if resume_auto else resume,
                          init_from=init_from)
    if dry_run:
        from msapr.train.dryrun import dry_run_plan, render_plan

        plan = dry_run_plan(start.cfg, data, source=start.weights)
        typer.echo(json.dumps(plan, indent=2) if json_out else render_plan(plan))
        return
    with signals.StopSignals() as stop:
        trained = run_training(start, data, out, progress=progress and not quiet, stop=stop)
        _report(dataclasses.replace(trained, stopped=stop.received), out)


def _report(trained: Trained, out: Path) -> None:
    """The run's last lines: a stop (a signal after the last step is one too, and the log
    says so whatever the progress setting), the checkpoint, skipped samples."""
    from msapr.train.distributed import detect

    if not trained.last.is_file():  # a run must never claim a file it did not write
        raise MsaprError(f"the run ended without writing {trained.last}; please report this "
                         f"with {out / 'config.json'}")
    line = trained.stop_line()
    if line is not None and detect().is_main:
        typer.echo(line, err=True)
    typer.echo(f"wrote {trained.last}")
    if trained.skipped:  # seen whatever the progress setting: it trained on less than its data
        typer.echo(f"skipped {sum(trained.skipped.values())} malformed sample(s) in "
                   f"{len(trained.skipped)} shard(s) (data.on_error=skip; per shard in "
                   f"{out / 'metrics.jsonl'}, kind \"skipped\"): " + ", ".join(
                       f"{sh} {n}" for sh, n in sorted(trained.skipped.items())), err=True)


def _settings(preset: str | None, config: list[Path], overrides: dict[str, Any],
              length: dict[str, Any], storage: dict[str, Any]):
    """The run's settings from their base (:data:`msapr.train.resume.Settings`): the base
    (the resumed or source run's) with the options over it, or, with --preset or --config
    or without a base, the preset (default tiny) with the files and options over it."""

    def settings(base):
        if base is not None and preset is None and not config:
            cfg = merge(base, overrides)
        else:
            cfg = resolve(preset or "tiny", [load_file(p) for p in config], overrides,
                          sources=[str(p) for p in config])
        cfg = with_length(cfg, length)
        if storage:  # over the settings' own storage options, key by key
            cfg = merge(cfg, {"data": {"storage_options": {**cfg.data.storage_options,
                                                           **storage}}})
        return cfg

    return settings


def resume_argv(argv: list[str]) -> list[str]:
    """``msapr train ... --resume auto`` (or ``--resume=auto``) as the hidden flag
    ``--resume-auto``: typer has no option that is a flag and also takes an optional value.
    Only the train command's arguments change; a bare ``--resume`` stays."""
    if "train" not in argv:
        return argv
    i = argv.index("train") + 1
    out = argv[:i]
    while i < len(argv):
        if argv[i] == "--resume=auto":
            out.append("--resume-auto")
        elif argv[i] == "--resume" and i + 1 < len(argv) and argv[i + 1] == "auto":
            out.append("--resume-auto")
            i += 1
        else:
            out.append(argv[i])
        i += 1
    return out
