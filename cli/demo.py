"""`msapr demo`: the main job on built-in data, as the real commands a user would type.

Renders an indoor (7Scenes layout) and an outdoor (Cambridge layout) dataset, packs both into
one pack, trains one `tiny` model on both (multi-dataset learning), evaluates it, and prints
each scene's median errors next to the trivial baseline.

Rerun into the same folder, it keeps what its plan made there before with the same settings
(``demo-plan.json``: the rendered datasets, the pack, a finished run), continues an
interrupted run (``train --resume auto``) and redoes the rest. ``--quick`` and ``--seed N``
each have a folder of their own inside it (``quick/``, ``seed-N/``, ``quick-seed-N/``).
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import typer
from msapr.cli.demo_record import PLAN_FILE, DemoRecord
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


def _shown(args: list[str]) -> str:
    return "msapr " + " ".join(shlex.quote(a) for a in args)


def _run(args: list[str]) -> None:
    shown = _shown(args)
    typer.secho(f"\n$ {shown}", fg=typer.colors.CYAN, bold=True)
    t0 = time.perf_counter()
    # Each step's output goes where the demo's does: on a terminal rich bars and tables, in a
    # file or a CI log plain progress lines and markdown tables (msapr.console).
    proc = subprocess.Popen([sys.executable, "-m", "msapr", *args])
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.wait()  # Ctrl-C reached the step too: let it stop cleanly (train checkpoints)
        raise
    if rc != 0:
        raise MsaprError(f"demo step failed (exit {rc}): {shown}")
    typer.secho(f"  ({time.perf_counter() - t0:.0f} s)", dim=True)


def variant(quick: bool, seed: int) -> str:
    """The demo's folder inside OUT: the full demo with seed 0 OUT itself, the others their
    own (``quick``, ``seed-1``, ``quick-seed-1``), so that none overwrites another."""
    parts = (["quick"] if quick else []) + ([f"seed-{seed}"] if seed != 0 else [])
    return "-".join(parts)


def _steps(plan: dict[str, list[str]], seed: int) -> dict[str, list[str]]:
    """Each step's settings, as demo-plan.json records them (the folders aside)."""
    return {"indoor": [*plan["indoor"], "--seed", str(seed)],
            "outdoor": [*plan["outdoor"], "--seed", str(seed + 1)],
            "pack": list(plan["pack"]),
            "train": ["--preset", "tiny", "--seed", str(seed), *plan["train"]],
            "eval": []}


def _step(record: DemoRecord, step: str, made: Path, args: list[str]) -> None:
    """Run ``step`` (making ``made``) unless the record keeps it; an interrupted run or pack
    of the same plan continues, any other earlier output of the demo is replaced."""
    if record.reusable(step):
        typer.secho(f"\n$ {_shown(args)}", fg=typer.colors.CYAN, bold=True)
        typer.secho(f"  (kept: {made} was made with these settings, {PLAN_FILE})", dim=True)
        record.finish(step, redone=False)
        return
    if record.owned and made.exists():
        if step == "train" and record.matches(step) and (made / "last.pt").is_file():
            args = [*args, "--resume", "auto"]
        elif not (step == "pack" and record.matches(step)):  # pack continues by itself
            shutil.rmtree(made)
    _run(args)
    record.finish(step, redone=True)


def _check_unrecorded(out: Path, made: list[Path]) -> None:
    """Refuse a folder holding what the demo would make but no record of a demo: those are
    not the demo's to replace (an earlier msapr's demo wrote no record)."""
    if (out / PLAN_FILE).is_file():
        return
    there = [p for p in made if p.exists() and (not p.is_dir() or any(p.iterdir()))]
    if there:
        raise MsaprError(f"{out} holds {', '.join(p.name for p in there)} but no {PLAN_FILE} "
                         "of a demo that made them; remove them, or give the demo another "
                         "folder")


def run_demo(out: Path, quick: bool = False, seed: int = 0) -> Path:
    """Run the demo into ``out`` (its folder for ``quick``/``seed``: :func:`variant`);
    returns the report directory."""
    plan = QUICK if quick else FULL
    out = out / variant(quick, seed)
    data, pack, run, report = out / "data", out / "pack", out / "run", out / "report"
    _check_unrecorded(out, [data / "indoor", data / "outdoor", pack, run, report])
    record = DemoRecord(out, steps := _steps(plan, seed))
    _step(record, "indoor", data / "indoor", ["synth", str(data / "indoor"), *steps["indoor"]])
    _step(record, "outdoor", data / "outdoor",
          ["synth", str(data / "outdoor"), *steps["outdoor"]])
    _step(record, "pack", pack, ["pack", str(data / "indoor"), str(data / "outdoor"), "--out",
                                 str(pack), *steps["pack"]])
    _run(["inspect", str(pack)])
    _step(record, "train", run, ["train", "--data", str(pack), "--out", str(run),
                                 *steps["train"]])
    # Always run: its tables are what the demo shows.
    if record.owned and report.exists():
        shutil.rmtree(report)
    _run(["eval", str(run / "last.pt"), "--data", str(pack), "--out", str(report)])
    record.finish("eval", redone=True)
    return report


def command(
    out: Path = typer.Argument(Path("msapr-demo"), help="Folder for data, pack, run and report "
                           "(--quick, --seed: a folder inside it); a rerun keeps what matches."),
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
