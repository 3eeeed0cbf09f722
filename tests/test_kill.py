"""Fault injection: ``kill -9`` of ``msapr train`` (loader workers on) at random moments, inside
checkpoint writes included, ten times over one run. After each kill no worker of the dead
trainer may live on; when the run is finished by the same command line (``--resume auto``)
its losses and weights must be those of one uninterrupted run and no temporary file of an
interrupted write may be left in it.

The moments come from a seeded generator (``MSAPR_KILL_SEED``, default 0), and a failure
names the schedule, so a failing sequence can be replayed.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from msapr.model.checkpoint import read_checkpoint
from msapr.train.metrics_jsonl import read_metrics

pytestmark = pytest.mark.slow

KILLS = 10
STEPS = 48
# A 32 px crop of 48 px images, 4 a step, one loader worker; checkpoints every 2 steps and
# logs every 3, so that logging windows straddle the checkpoints a run resumes from.
SETTINGS = ["augment.crop=32", "augment.resize_short=48", "train.batch_size=4",
            "data.workers=1", "data.shuffle_buffer=16", "train.log_every=3",
            "data.val_fraction=0.1", "train.val_every=6"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def kill_pack(tmp_path_factory):
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.synth import write_dataset

    root = tmp_path_factory.mktemp("kill-data")
    raw = write_dataset(root / "synth", layout="7scenes", scenes=2, train_seqs=2, test_seqs=1,
                        frames=12, size=(64, 48), seed=0)
    pack(root / "pack", [str(raw)], PackOptions(resize_short=48, workers=0, shard_samples=8))
    return root / "pack"


def _command(pack: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "msapr.cli", "train", "--data", str(pack), "--out", str(out),
            "--preset", "tiny", "--steps", str(STEPS), "--checkpoint-every", "2",
            "--no-progress", "--resume", "auto", *[f"--set={s}" for s in SETTINGS]]


def _temps(run: Path) -> list[Path]:
    return [p for p in run.rglob("*") if ".tmp-" in p.name] if run.exists() else []


def _children(pid: int) -> set[int]:
    """The PIDs of ``pid``'s descendants (Linux /proc)."""
    found: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                with open(f"/proc/{p}/task/{t}/children") as f:
                    kids = {int(k) for k in f.read().split()}
            except OSError:
                continue
            todo += list(kids - found)
            found |= kids
    return found


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper is dead: it holds no memory and no file)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _last_step(run: Path) -> int:
    try:
        return int(read_checkpoint(run / "last.pt")["step"])
    except Exception:  # absent, or being replaced this instant
        return -1


def _version(path: Path) -> tuple[int, int] | None:
    """Which file ``path`` is now (replaced atomically, each write is a new inode)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns


def _kill_once(cmd: list[str], run: Path, moment: tuple[str, float], log: Path) -> str:
    """Start ``cmd``, kill -9 it at ``moment``; returns what happened."""
    kind, delay = moment
    last = run / "last.pt"
    start = _version(last)
    stale = set(_temps(run))  # left by the previous kill, for this start to remove
    with open(log, "ab") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=ENV)
    deadline = time.monotonic() + 120
    armed_at = None
    kids: set[int] = set()
    polls = 0
    while proc.poll() is None:
        assert time.monotonic() < deadline, f"{moment}: the run made no progress in 120 s"
        polls += 1
        if polls % 20 == 1:
            kids |= _children(proc.pid)
        if kind == "temp" and last.exists() and any(
                ".pt.tmp-" in p.name for p in set(_temps(run)) - stale):
            break  # inside a checkpoint write
        if kind == "startup" and armed_at is None:
            armed_at = time.monotonic()
        if kind == "step" and armed_at is None and _version(last) not in (None, start):
            armed_at = time.monotonic()
        if armed_at is not None and time.monotonic() - armed_at >= delay:
            break
        time.sleep(0.002)
    if proc.poll() is not None:
        return f"{moment}: ended by itself (exit {proc.returncode})"
    kids |= _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # The workers die with their parent (at once, or within their watchdog's poll).
    until = time.monotonic() + 10
    while any(_alive(k) for k in kids) and time.monotonic() < until:
        time.sleep(0.05)
    orphans = [k for k in kids if _alive(k)]
    for k in orphans:  # do not leave them to the rest of the suite
        os.kill(k, signal.SIGKILL)
    assert not orphans, f"{moment}: workers {orphans} outlived the killed trainer"
    return f"{moment}: killed at step {_last_step(run)} ({len(kids)} child processes)"


def test_kill_9_at_random_moments_then_resume_is_exact(kill_pack, tmp_path):
    seed = int(os.environ.get("MSAPR_KILL_SEED", "0"))
    rng = random.Random(seed)
    whole = subprocess.run(_command(kill_pack, tmp_path / "whole"), capture_output=True,
                           text=True, env=ENV)
    assert whole.returncode == 0, whole.stdout + whole.stderr

    run, log = tmp_path / "cut", tmp_path / "cut.log"
    cmd = _command(kill_pack, run)
    # Each kind of moment, shuffled: inside a checkpoint write, a random time into a start
    # (importing, opening the packs, spawning workers), a random time after a checkpoint.
    kinds = ["temp"] * 4 + ["startup"] * 2 + ["step"] * 4
    rng.shuffle(kinds)
    moments = [(k, round(rng.uniform(0.5, 4.0) if k == "startup" else
                         rng.uniform(0.0, 0.15), 3)) for k in kinds]
    history = []
    for moment in moments:
        history.append(_kill_once(cmd, run, moment, log))
        if "ended by itself" in history[-1]:
            break
    killed = [h for h in history if "killed" in h]
    schedule = f"seed {seed}:\n" + "\n".join(history)
    assert len(killed) == KILLS, schedule
    assert any("(0 child" not in h for h in killed), schedule  # workers were there to kill

    done = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
    assert done.returncode == 0, schedule + "\n" + done.stdout + done.stderr
    assert not _temps(run), f"{schedule}\nleft: {_temps(run)}"
    assert not (run / ".lock").exists()

    def losses(r: Path) -> list[tuple[int, float]]:
        return [(m["step"], m["loss"]) for m in read_metrics(r / "metrics.jsonl", "train")]

    a, b = losses(tmp_path / "whole"), losses(run)
    assert [s for s, _ in a] == [s for s, _ in b] == list(range(3, STEPS + 1, 3)), schedule
    assert np.allclose([v for _, v in a], [v for _, v in b], rtol=0, atol=1e-6), (
        f"{schedule}\nwhole {a}\ncut   {b}")
    ckpt_a, ckpt_b = read_checkpoint(tmp_path / "whole" / "last.pt"), read_checkpoint(
        run / "last.pt")
    assert ckpt_b["step"] == STEPS
    for k, v in ckpt_a["model"].items():
        assert torch.allclose(v.float(), ckpt_b["model"][k].float(), atol=1e-6), (schedule, k)
