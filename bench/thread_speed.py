"""`tiny` training speed alone and beside one CPU-bound competitor, before and after the
thread sizing, in the same run.

Each measurement is a fresh ``msapr train --preset tiny`` process on the same rendered pack
(3 rooms, 160x120 packed at --resize-short 128, as ``msapr demo``), its images/s taken
from ``metrics.jsonl`` after the first 10 steps (warm-up). The competitor is the issue's
``python -c "while True: pass"``, started by this script before the training and ended
after it. Variants:

* ``before``: the code of ``--before REV`` (default ``ebf325b``, main before issue 16),
  unpacked with ``git archive`` and imported through ``PYTHONPATH`` (its own command line,
  its own thread choice: torch's default, one thread per core, libgomp's spinning waits);
* ``after``: ``msapr train`` of this tree (or of ``--after REV``), as a user runs it
  (threads from the usable CPUs, sleeping waits);
* extra variants for the record: ``before-passive`` (the old code with
  ``OMP_WAIT_POLICY=PASSIVE``), ``after-threads1`` (``--threads 1``).

    python bench/thread_speed.py --work /tmp/threads [--rounds 2] [--variants before,after]

Run it on an otherwise quiet machine (the numbers are wall-clock images/s); the script
prints the load average before each measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMPETITOR = "while True: pass"
VARIANTS = {
    # name: (code, extra environment, extra train options)
    "before": ("before", {}, []),
    "after": ("after", {}, []),
    "before-passive": ("before", {"OMP_WAIT_POLICY": "PASSIVE"}, []),
    "after-threads1": ("after", {}, ["--threads", "1"]),
    "after-threads2": ("after", {}, ["--threads", "2"]),
    "after-spin": ("after", {"OMP_WAIT_POLICY": "ACTIVE"}, []),
}
WARMUP_STEPS = 10


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, required=True, help="folder for data, code, runs")
    p.add_argument("--before", default="ebf325b", help="git revision of the 'before' code")
    p.add_argument("--after", default=None, help="git revision of the 'after' code "
                   "(default: this working tree as installed)")
    p.add_argument("--variants", default="before,after",
                   help=f"comma-separated, of: {', '.join(VARIANTS)}")
    p.add_argument("--steps", type=int, default=30, help="training steps per measurement")
    p.add_argument("--rounds", type=int, default=1, help="interleaved repetitions")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    return p.parse_args(argv)


def make_pack(work: Path) -> Path:
    data, pack = work / "data", work / "pack"
    if (pack / "scenes.parquet").exists():
        return pack
    shutil.rmtree(data, ignore_errors=True)
    shutil.rmtree(pack, ignore_errors=True)
    run([sys.executable, "-m", "msapr", "synth", str(data), "--layout", "7scenes", "--scenes",
         "3", "--train-seqs", "2", "--test-seqs", "1", "--frames", "60", "--size", "160x120",
         "--quiet"])
    run([sys.executable, "-m", "msapr", "pack", str(data), "--out", str(pack),
         "--resize-short", "128", "--quiet"])
    return pack


def run(cmd: list[str], **kw) -> None:
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, **kw)


def code_at(work: Path, rev: str) -> Path:
    """A ``PYTHONPATH`` entry under which ``import msapr`` is the code of git revision
    ``rev`` (unpacked with ``git archive``; nothing in the repository changes)."""
    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    root = work / f"code-{rev}"
    src, path = root / "src", root / "path"
    if not src.exists():
        src.mkdir(parents=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    pkg = path / "msapr"
    if not pkg.exists():
        pkg.mkdir(parents=True)
        for d in sorted(src.iterdir()):
            if d.name == "api":  # the top package itself (after issue 16)
                for f in d.glob("*.py"):
                    shutil.copy(f, pkg / f.name)
            elif (d / "__init__.py").exists() and d.name not in ("tests", "bench"):
                (pkg / d.name).symlink_to(d.resolve(), target_is_directory=True)
    return path


def environment(path: Path | None, extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_WAIT_POLICY", "KMP_BLOCKTIME", "OMP_NUM_THREADS", "PYTHONPATH")}
    if path is not None:
        env["PYTHONPATH"] = str(path)
    env.update(extra)
    return env


def check_code(env: dict[str, str], cwd: Path) -> str:
    out = subprocess.run([sys.executable, "-c", "import msapr.train.loop as m; print(m.__file__)"],
                         env=env, cwd=cwd, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def measure(pack: Path, run_dir: Path, steps: int, env: dict[str, str], options: list[str],
            cwd: Path, competitor: bool) -> dict[str, float]:
    shutil.rmtree(run_dir, ignore_errors=True)
    cmd = [sys.executable, "-m", "msapr.cli", "train", "--data", str(pack), "--out",
           str(run_dir), "--preset", "tiny", "--steps", str(steps), "--seed", "0",
           "--set", "train.log_every=5", "--set", "train.val_every=0",
           "--set", "train.checkpoint_every=0", "--no-progress", *options]
    rival = None
    if competitor:
        rival = subprocess.Popen([sys.executable, "-c", COMPETITOR])
        time.sleep(1.0)
    load = os.getloadavg()[0]
    try:
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, cwd=cwd, check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
    finally:
        if rival is not None:
            rival.kill()
            rival.wait()
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()
               if line.strip()]
    train = [r for r in records if r.get("kind") == "train"]
    first = next(r for r in train if r["step"] >= WARMUP_STEPS)
    last = train[-1]
    batch = json.loads((run_dir / "config.json").read_text())["config"]["train"]["batch_size"]
    rate = (last["step"] - first["step"]) * batch / (last["time"] - first["time"])
    return {"images_per_s": rate, "wall_s": wall, "load_before": load}


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    names = [v.strip() for v in a.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        sys.exit(f"unknown variant(s) {unknown}; choose from {', '.join(VARIANTS)}")
    pack = make_pack(a.work)
    paths = {"before": code_at(a.work, a.before),
             "after": code_at(a.work, a.after) if a.after else None}
    envs = {v: environment(paths[VARIANTS[v][0]], VARIANTS[v][1]) for v in names}
    for v in names:
        print(f"{v}: {check_code(envs[v], a.work)}", flush=True)
    results: dict[str, dict[str, list[dict[str, float]]]] = {
        v: {"alone": [], "competitor": []} for v in names}
    for r in range(a.rounds):
        for v in names:
            for cond in ("alone", "competitor"):
                m = measure(pack, a.work / "runs" / f"{v}-{cond}", a.steps, envs[v],
                            VARIANTS[v][2], a.work, cond == "competitor")
                results[v][cond].append(m)
                print(f"round {r + 1} {v:16s} {cond:10s} {m['images_per_s']:6.2f} images/s "
                      f"(load average before {m['load_before']:.2f}, {m['wall_s']:.0f} s)",
                      flush=True)
    print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
          f"tiny, batch 16, 96 px crops, steps {WARMUP_STEPS}..{a.steps}, medians of "
          f"{a.rounds} round(s)")
    print(f"{'variant':16s} {'alone':>8s} {'competitor':>11s} {'ratio':>6s}")
    summary = {}
    for v in names:
        alone = statistics.median(m["images_per_s"] for m in results[v]["alone"])
        rival = statistics.median(m["images_per_s"] for m in results[v]["competitor"])
        summary[v] = {"alone": alone, "competitor": rival, "ratio": rival / alone}
        print(f"{v:16s} {alone:8.2f} {rival:11.2f} {rival / alone:6.2f}")
    if "before" in summary and "after" in summary:
        print(f"after/before alone {summary['after']['alone'] / summary['before']['alone']:.2f}, "
              f"with a competitor "
              f"{summary['after']['competitor'] / summary['before']['competitor']:.2f}")
    if a.json is not None:
        a.json.write_text(json.dumps({"summary": summary, "runs": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
