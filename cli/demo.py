"""`msapr demo`: the main job on built-in data, as the real commands a user would type.

Renders an indoor (7Scenes layout) and an outdoor (Cambridge layout) dataset, packs both into
one pack, trains one `tiny` model on both (multi-dataset learning), evaluates it, and prints
each scene's median errors next to the trivial baseline.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import time
from pathlib import Path

import typer
from msapr.config.errors import MsaprError

# Sized so the whole demo runs on 2 CPU cores within half an hour, most of it training `tiny`
# for its 3000 steps (its timings: bench/RESULTS.md, "`tiny` accuracy on rendered scenes").
FULL = {
    "indoor": ["--layout", "7scenes", "--scenes", "3", "--train-seqs", "4", "--test-seqs", "1",
               "--frames", "120", "--size", "160x120"],
    "outdoor": ["--layout", "cambridge", "--scenes", "2", "--train-seqs", "4", "--test-seqs",
                "1", "--frames", "120", "--size", "160x120"],
    "pack": ["--resize-short", "128"],
    "train": [],
}
# A smaller version for the end-to-end test in CI.
QUICK = {
    "indoor": ["--layout", "7scenes", "--scenes", "2", "--train-seqs", "2", "--test-seqs", "1",
               "--frames", "24", "--size", "160x120"],
    "outdoor": ["--layout", "cambridge", "--scenes", "1", "--train-seqs", "2", "--test-seqs",
                "1", "--frames", "24", "--size", "160x120"],
    "pack": ["--resize-short", "128"],
    "train": ["--steps", "60", "--set", "train.val_every=30", "--set", "train.checkpoint_every=30"],
}


def _run(args: list[str]) -> None:
    shown = "msapr " + " ".join(shlex.quote(a) for a in args)
    typer.secho(f"\n$ {shown}", fg=typer.colors.CYAN, bold=True)
    t0 = time.perf_counter()
    # Each step's output goes where the demo's does: on a terminal rich bars and tables, in a
    # file or a CI log plain progress lines and markdown tables (msapr.console).
    rc = subprocess.call([sys.executable, "-m", "msapr", *args])
    if rc != 0:
        raise MsaprError(f"demo step failed (exit {rc}): {shown}")
    typer.secho(f"  ({time.perf_counter() - t0:.0f} s)", dim=True)


def run_demo(out: Path, quick: bool = False, seed: int = 0) -> Path:
    """Run the demo into ``out``; returns the report directory."""
    plan = QUICK if quick else FULL
    data, pack, run, report = out / "data", out / "pack", out / "run", out / "report"
    _run(["synth", str(data / "indoor"), *plan["indoor"], "--seed", str(seed)])
    _run(["synth", str(data / "outdoor"), *plan["outdoor"], "--seed", str(seed + 1)])
    _run(["pack", str(data / "indoor"), str(data / "outdoor"), "--out", str(pack),
          *plan["pack"]])
    _run(["inspect", str(pack)])
    _run(["train", "--data", str(pack), "--out", str(run), "--preset", "tiny",
          "--seed", str(seed), *plan["train"]])
    _run(["eval", str(run / "last.pt"), "--data", str(pack), "--out", str(report)])
    return report


def command(
    out: Path = typer.Argument(Path("msapr-demo"), help="Folder for data, pack, run and report."),
    quick: bool = typer.Option(False, help="A smaller, faster version (as the CI test runs)."),
    seed: int = typer.Option(0, help="Seed for rendering and training."),
) -> None:
    """Render two datasets, pack them, train one tiny model on both, evaluate it."""
    t0 = time.perf_counter()
    report = run_demo(out, quick=quick, seed=seed)
    typer.secho(
        f"\nDemo finished in {(time.perf_counter() - t0) / 60:.1f} min. "
        f"Report: {report / 'report.md'} (also report.json, predictions.parquet, plots/)",
        fg=typer.colors.GREEN, bold=True,
    )
