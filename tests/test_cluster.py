"""Cluster stops: SIGTERM/SIGUSR1 finish the step and write last.pt, and a requeued job
reruns its very command line with `--resume auto` and continues with the same losses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from msapr.cli.train import resume_argv
from msapr.model.checkpoint import read_checkpoint
from msapr.train.metrics_jsonl import read_metrics
from msapr.train.signals import StopSignals
from test_tracking import assert_same, metrics_scalars, tensorboard_scalars

# One thread: the same float sums in every process, so the losses match to the last bit.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
STEPS = 16
# log_every 1: a stop between log steps would otherwise restart the logging window (its mean
# over fewer steps), which the checkpoint does not carry yet.
FAST = ["augment.crop=32", "augment.resize_short=48", "train.batch_size=4", "data.workers=1",
        "data.shuffle_buffer=16", "train.log_every=1", "data.val_fraction=0.1",
        "train.val_every=8", "train.checkpoint_every=0"]


def test_resume_auto_becomes_the_hidden_flag_of_the_train_command():
    assert resume_argv(["train", "--out", "r", "--resume", "auto", "--steps", "3"]) == [
        "train", "--out", "r", "--resume-auto", "--steps", "3"]
    assert resume_argv(["train", "--resume=auto"]) == ["train", "--resume-auto"]
    assert resume_argv(["train", "--resume", "--steps", "3"]) == [
        "train", "--resume", "--steps", "3"]
    assert resume_argv(["eval", "--resume", "auto"]) == ["eval", "--resume", "auto"]


def test_stop_signals_are_recorded_and_the_old_handlers_restored():
    before = signal.getsignal(signal.SIGUSR1)
    with StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGUSR1)
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)  # a second signal changes nothing
        time.sleep(0.05)
        assert stop.received == "SIGUSR1"
    assert signal.getsignal(signal.SIGUSR1) == before


def test_scene_stream_takes_rank_and_world_size_from_torch_distributed(packed, monkeypatch):
    import torch.distributed as dist
    from msapr.config.run import DataConfig
    from msapr.pipeline.stream import SceneStream

    monkeypatch.setattr(dist, "is_initialized", lambda: True)
    monkeypatch.setattr(dist, "get_rank", lambda: 1)
    monkeypatch.setattr(dist, "get_world_size", lambda: 2)
    s = SceneStream([packed], DataConfig(workers=0), batch_size=4, image_size=32)
    assert (s.rank, s.world_size) == (1, 2)
    s = SceneStream([packed], DataConfig(workers=0), batch_size=4, image_size=32, rank=0,
                    world_size=1)
    assert (s.rank, s.world_size) == (0, 1)


def _command(pack: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "msapr", "train", "--data", str(pack), "--out", str(out),
            "--preset", "tiny", "--steps", str(STEPS), "--resume", "auto",
            *[f"--set={s}" for s in FAST], *extra]


def _losses(run: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in read_metrics(run / "metrics.jsonl", "train")]


@pytest.mark.slow
def test_sigterm_then_the_same_command_with_resume_auto_gives_the_losses_of_one_run(
        packed, tmp_path):
    whole = subprocess.run(_command(packed, tmp_path / "whole"), capture_output=True,
                           text=True, env=ENV)  # no last.pt yet: --resume auto starts it
    assert whole.returncode == 0, whole.stderr

    cut = tmp_path / "cut"
    log = (tmp_path / "cut.log").open("w")
    proc = subprocess.Popen(_command(packed, cut), stdout=log, stderr=subprocess.STDOUT,
                            env=ENV)
    deadline = time.monotonic() + 300
    while not (cut / "metrics.jsonl").exists() or not any(
            r["step"] >= 4 for r in read_metrics(cut / "metrics.jsonl", "train")):
        assert proc.poll() is None, "the run ended before it was signalled"
        assert time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 0  # a clean exit, which SLURM and Kubernetes requeue
    log.close()
    stopped = read_checkpoint(cut / "last.pt")["step"]
    assert 4 <= stopped < STEPS
    text = (tmp_path / "cut.log").read_text()
    assert f"stopped by SIGTERM at step {stopped}" in text and "--resume auto" in text

    changed = subprocess.run(_command(packed, cut, "--set", "train.lr=0.1"),
                             capture_output=True, text=True, env=ENV)
    assert changed.returncode == 2
    assert "--resume cannot change train.lr (train.lr: saved 0.0005, given 0.1)" in (
        changed.stderr)
    assert read_checkpoint(cut / "last.pt")["step"] == stopped  # nothing was touched

    again = subprocess.run(_command(packed, cut), capture_output=True, text=True, env=ENV)
    assert again.returncode == 0, again.stderr
    a, b = _losses(tmp_path / "whole"), _losses(cut)
    assert [s for s, _ in a] == [s for s, _ in b] == list(range(1, STEPS + 1))
    assert np.allclose([v for _, v in a], [v for _, v in b], rtol=0, atol=1e-6)
    val = [r["score"] for r in read_metrics(cut / "metrics.jsonl", "val")]
    assert val == pytest.approx([r["score"] for r in read_metrics(
        tmp_path / "whole" / "metrics.jsonl", "val")], abs=1e-6)
    # TensorBoard dropped the steps logged after the checkpoint, as metrics.jsonl did.
    assert_same(tensorboard_scalars(cut / "tb"), metrics_scalars(cut / "metrics.jsonl"))

    # A job requeued after the run finished finds nothing left to do.
    done = subprocess.run(_command(packed, cut), capture_output=True, text=True, env=ENV)
    assert done.returncode == 0, done.stderr
    assert _losses(cut) == b
    assert json.loads((cut / "config.json").read_text())["total_steps"] == STEPS


# Runs `msapr train` in a process that signals itself at a known moment: while the command
# resolves its settings (before the run), or as soon as the run has returned, and once more
# while the interpreter exits.
_SIGNAL_AT = """
import atexit, os, signal, sys
import msapr.train.loop as loop
import msapr.train.resume as resume
from msapr.cli.app import main

def later(f):
    def call(*a, **k):
        out = f(*a, **k)
        os.kill(os.getpid(), signal.SIGTERM)
        return out
    return call

moment = sys.argv.pop(1)
if moment == "before":
    resume.resolve_start = later(resume.resolve_start)
else:
    loop.run_training = later(loop.run_training)
atexit.register(lambda: os.kill(os.getpid(), signal.SIGTERM))
sys.argv[0] = "msapr"
main()
"""


@pytest.mark.slow
@pytest.mark.parametrize("moment, step, then", [
    ("before", 1, "run the same command with --resume auto to continue"),
    ("after", 3, "the run is complete")])
def test_sigterm_at_any_moment_exits_0_and_says_so_without_progress(packed, tmp_path, moment,
                                                                   step, then):
    run = tmp_path / "run"
    cmd = _command(packed, run, "--no-progress")
    cmd[cmd.index("--steps") + 1] = "3"
    proc = subprocess.run([sys.executable, "-c", _SIGNAL_AT, moment, *cmd[3:]],
                          capture_output=True, text=True, env=ENV, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert f"stopped by SIGTERM at step {step}: wrote {run / 'last.pt'}; {then}" in (
        proc.stderr)
    assert proc.stdout.strip().endswith(f"wrote {run / 'last.pt'}")
    assert read_checkpoint(run / "last.pt")["step"] == step


@pytest.mark.parametrize("nodelist, host", [
    ("node07", "node07"), ("node[01-04,07]", "node01"), ("a1,b[2-3]", "a1"),
    ("gpu[3,5-6],cpu1", "gpu3"), ("r[1-2]-n[08-09]", "r1-n08"), ("x-[2-3]-ib", "x-2-ib"),
    (" n[0009] ", "n0009")])
def test_the_first_host_of_a_slurm_node_list(nodelist, host):
    from msapr.train.slurm import first_host

    assert first_host(nodelist) == host


@pytest.mark.parametrize("nodelist", ["", "node[1-2", "node]1[", "a[b[1]]", ",a"])
def test_a_node_list_that_is_not_one_is_an_error(nodelist):
    from msapr.config.errors import MsaprError
    from msapr.train.slurm import first_host

    with pytest.raises(MsaprError, match="first host of the SLURM node list"):
        first_host(nodelist)


def _slurm(rank: int, **extra: str) -> dict[str, str]:
    return {"SLURM_STEP_ID": "0", "SLURM_PROCID": str(rank), "SLURM_STEP_NUM_TASKS": "2",
            "SLURM_NTASKS": "2", "SLURM_LOCALID": str(rank), "SLURM_JOB_ID": "4711",
            "SLURM_JOB_NODELIST": "gpu[12-13]", **extra}


def test_a_slurm_job_step_gives_rank_world_size_and_where_the_ranks_meet(monkeypatch):
    from msapr.train import distributed

    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    for k, v in _slurm(1, SLURM_LOCALID="0").items():
        monkeypatch.setenv(k, v)
    env = distributed.detect()
    assert (env.rank, env.world_size, env.local_rank) == (1, 2, 0)
    assert env.init_method == f"tcp://gpu12:{10000 + 4711 % 20000}"
    monkeypatch.setenv("MASTER_ADDR", "10.0.0.5")
    monkeypatch.setenv("MASTER_PORT", "29511")
    assert distributed.detect().init_method == "tcp://10.0.0.5:29511"
    # torchrun's variables win (torchrun started by srun, one task per node).
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("WORLD_SIZE", "8")
    env = distributed.detect()
    assert (env.rank, env.world_size, env.init_method) == (3, 8, "")
    # The batch script itself (no job step) is one process, whatever the allocation.
    for name in ("RANK", "WORLD_SIZE", "SLURM_STEP_ID"):
        monkeypatch.delenv(name)
    assert distributed.detect().world_size == 1


@pytest.mark.parametrize(("tasks", "node", "here"), [
    ("4(x2),3", "0", 4), ("4(x2),3", "1", 4), ("4(x2),3", "2", 3), ("2", "0", 2),
    ("4(x2)", "5", None), ("many", "0", None), ("", "0", None)])
def test_tasks_on_this_node_from_slurm_step_tasks_per_node(tasks, node, here):
    from msapr.train.slurm import tasks_on_node

    assert tasks_on_node({"SLURM_STEP_TASKS_PER_NODE": tasks, "SLURM_NODEID": node}) == here


def test_a_slurm_step_shares_the_node_s_cpus_among_its_tasks_there(monkeypatch):
    """srun sets no LOCAL_WORLD_SIZE: without the step's tasks per node each of four tasks
    would start a thread per CPU of the whole node."""
    from msapr.model.threads import choose_threads
    from msapr.train import distributed

    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE"):
        monkeypatch.delenv(name, raising=False)
    for k, v in _slurm(1, SLURM_LOCALID="1", SLURM_STEP_NUM_TASKS="8",
                       SLURM_STEP_TASKS_PER_NODE="4(x2)", SLURM_NODEID="0").items():
        monkeypatch.setenv(k, v)
    here = distributed.detect().local_world_size
    assert here == 4
    assert choose_threads(0, env={}, cpus=16.0, ranks_here=here)[0] == 4
    assert choose_threads(0, env={"LOCAL_WORLD_SIZE": "2"}, cpus=16.0, ranks_here=here)[0] == 8


def _rank_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in ENV.items() if not k.startswith(("SLURM_", "TORCHELASTIC_"))
           and k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE",
                         "MASTER_ADDR", "MASTER_PORT")}
    return {**env, **extra}


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_with_slurm_variables_train_one_run_and_stop_together(packed, tmp_path):
    run, port = tmp_path / "run", str(_free_port())
    cmd = _command(packed, run, "--no-progress")
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=_rank_env(**_slurm(r, SLURM_JOB_NODELIST="localhost",
                                                     MASTER_PORT=port)))
             for r in (0, 1)]
    deadline = time.monotonic() + 300
    while not (run / "metrics.jsonl").exists() or not any(
            r["step"] >= 3 for r in read_metrics(run / "metrics.jsonl", "train")):
        assert all(p.poll() is None for p in procs), "a rank ended before it was signalled"
        assert time.monotonic() < deadline
        time.sleep(0.01)
    procs[1].send_signal(signal.SIGTERM)  # one rank's signal stops both after the same step
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert json.loads((run / "config.json").read_text())["world_size"] == 2
    saved = read_checkpoint(run / "last.pt")
    assert 3 <= saved["step"] < STEPS and saved["world_size"] == 2
    assert len(saved["stream"]) == 2
    assert f"stopped by SIGTERM at step {saved['step']}: wrote {run / 'last.pt'}" in outs[0]
    assert "stopped by" not in outs[1]  # rank 0 alone reports, as it alone writes


def test_msapr_torchrun_takes_the_stop_signals_off_the_agents_list():
    from msapr.train.launch import torchrun_argv

    tail = ["-m", "msapr", "train", "--out", "r"]
    assert torchrun_argv(["--nproc-per-node", "2"], ["--out", "r"], env={}) == [
        "--nproc-per-node", "2", "--signals-to-handle", "SIGINT,SIGHUP,SIGQUIT", *tail]
    assert torchrun_argv(["--signals_to_handle", "SIGUSR1,SIGTERM,SIGUSR2"], ["--out", "r"],
                         env={}) == ["--signals-to-handle", "SIGUSR2", *tail]
    assert torchrun_argv(["--signals-to-handle=SIGTERM"], ["--out", "r"], env={}) == [
        "--signals-to-handle", "SIGINT", *tail]
    assert torchrun_argv([], ["--out", "r"], env={"PET_SIGNALS_TO_HANDLE": "SIGHUP"}) == [
        "--signals-to-handle", "SIGHUP", *tail]


def _torchrun(pack: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "msapr", "torchrun", "--standalone", "--nproc-per-node", "2",
            *_command(pack, out, "--no-progress", *extra)[3:]]


def _signal_at(cmd: list[str], run: Path, step: int, sig: signal.Signals, log: Path) -> int:
    """Start ``cmd``, send ``sig`` to it (torchrun's agent) once the run has logged ``step``;
    its exit status."""
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=_rank_env())
        deadline = time.monotonic() + 300
        while not (run / "metrics.jsonl").exists() or not any(
                r["step"] >= step for r in read_metrics(run / "metrics.jsonl", "train")):
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline
            time.sleep(0.01)
        proc.send_signal(sig)
        return proc.wait(timeout=300)


@pytest.mark.slow
def test_two_torchrun_ranks_stop_on_sigterm_and_sigusr1_and_resume_exactly(packed, tmp_path):
    whole = subprocess.run(_torchrun(packed, tmp_path / "whole"), capture_output=True,
                           text=True, env=_rank_env(), timeout=600)
    assert whole.returncode == 0, whole.stdout + whole.stderr

    run, stops = tmp_path / "cut", []
    for sig, after in ((signal.SIGTERM, 3), (signal.SIGUSR1, 3)):
        log = tmp_path / f"{sig.name}.log"
        at = (stops[-1] if stops else 0) + after
        assert _signal_at(_torchrun(packed, run), run, at, sig, log) == 0, log.read_text()
        stops.append(read_checkpoint(run / "last.pt")["step"])
        text = log.read_text()
        # Both ranks stopped after one step, rank 0 wrote last.pt and said so, once.
        assert text.count("stopped by") == 1, text
        assert f"stopped by {sig.name} at step {stops[-1]}: wrote {run / 'last.pt'}" in text
    assert 3 <= stops[0] < stops[1] < STEPS

    again = subprocess.run(_torchrun(packed, run), capture_output=True, text=True,
                           env=_rank_env(), timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    a, b = _losses(tmp_path / "whole"), _losses(run)
    assert [s for s, _ in a] == [s for s, _ in b] == list(range(1, STEPS + 1))
    assert np.allclose([v for _, v in a], [v for _, v in b], rtol=0, atol=1e-6)
    saved = read_checkpoint(run / "last.pt")
    assert saved["step"] == STEPS and saved["world_size"] == 2
