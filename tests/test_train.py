"""msapr train: checkpoints, exact resume after a kill, DDP, incremental scenes (the learning
runs: test_train_quality.py)."""

from __future__ import annotations

import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from msapr.config.errors import MsaprError
from msapr.model.checkpoint import read_checkpoint, save_checkpoint
from msapr.train import checkpoint, incremental
from msapr.train.metrics_jsonl import MetricsLog, read_metrics

# ----------------------------------------------------------------------------- unit


def test_rng_state_round_trips_through_a_weights_only_checkpoint(tmp_path):
    random.seed(1)
    np.random.seed(2)  # noqa: NPY002 (the global state is what the loop must restore)
    torch.manual_seed(3)
    state = checkpoint.capture_rng()
    expected = (random.random(), np.random.rand(), torch.rand(1).item())  # noqa: NPY002
    save_checkpoint({"rng": [state]}, tmp_path / "c.pt")
    loaded = torch.load(tmp_path / "c.pt", weights_only=True)
    random.seed(9)
    np.random.seed(9)  # noqa: NPY002
    torch.manual_seed(9)
    checkpoint.restore_rng(loaded["rng"][0])
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected  # noqa: NPY002


def test_periodic_checkpoints_are_pruned_and_last_is_the_newest(tmp_path):
    for step in (5, 10, 15, 20):
        checkpoint.write(tmp_path, {"step": step}, periodic=True, keep=2)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["last.pt", "step-0000015.pt", "step-0000020.pt"]
    assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 20
    checkpoint.write(tmp_path, {"step": 25}, periodic=True, keep=0)
    assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 25


def test_reading_a_file_that_is_not_a_checkpoint_says_so(tmp_path):
    with pytest.raises(MsaprError, match="does not exist"):
        read_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(MsaprError, match="is not an msapr checkpoint"):
        read_checkpoint(tmp_path / "junk.pt")
    torch.save({"step": 1}, tmp_path / "partial.pt")
    with pytest.raises(MsaprError, match="missing model, config, scenes"):
        read_checkpoint(tmp_path / "partial.pt")


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"step": 0, "model": Evil(), "config": {}, "scenes": []}, tmp_path / "evil.pt")
    with pytest.raises(MsaprError, match="is not an msapr checkpoint") as e:
        read_checkpoint(tmp_path / "evil.pt")
    assert "weights_only" not in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_metrics_log_drops_records_after_the_resume_step(tmp_path):
    path = tmp_path / "metrics.jsonl"
    log = MetricsLog(path)
    for step in range(1, 6):
        log.write({"kind": "train", "step": step, "loss": float(step)})
    log.close()
    with open(path, "a") as f:
        f.write('{"kind": "train", "st')  # a line cut short by a kill
    MetricsLog(path, resume_step=3).close()
    assert [r["step"] for r in read_metrics(path)] == [1, 2, 3]


def test_new_scenes_are_appended_and_batches_mapped_by_name():
    old = [("synth", "b"), ("synth", "a")]
    data = [("other", "x"), ("synth", "a"), ("synth", "b"), ("synth", "c")]
    merged = incremental.merged_scenes(old, data)
    assert merged == [("synth", "b"), ("synth", "a"), ("other", "x"), ("synth", "c")]
    assert incremental.scene_lut(merged, data).tolist() == [2, 1, 0, 3]
    with pytest.raises(MsaprError, match="does not know: synth/c"):
        incremental.scene_lut(old, [("synth", "c")])


# ----------------------------------------------------------------------------- end to end

# Settings that make a step cheap: a 32 px crop of 48 px images, 4 images a step. The model
# keeps the tiny preset's shape; only what the tests need to see changes.
FAST = [
    "augment.crop=32", "augment.resize_short=48", "train.batch_size=4", "data.workers=1",
    "data.shuffle_buffer=16", "train.log_every=1", "data.val_fraction=0.1",
]


@pytest.fixture(scope="session")
def small_pack(tmp_path_factory):
    """A pack of two rendered rooms (7Scenes layout, 2 training sequences of 16 frames)."""
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.synth import write_dataset

    root = tmp_path_factory.mktemp("train-data")
    raw = write_dataset(root / "synth", layout="7scenes", scenes=2, train_seqs=2, test_seqs=1,
                        frames=16, size=(64, 48), seed=0)
    pack(root / "pack", [str(raw)], PackOptions(resize_short=48, workers=0, shard_samples=8))
    return root / "pack"


# One thread: float sums then happen in one order whatever the machine's load (a BLAS free to
# pick its thread count would make two identical runs differ in the last bits).
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _msapr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "msapr.cli", *args], capture_output=True,
                          text=True, env=ENV)


def _train_args(pack: Path, out: Path, steps: int, every: int, *extra: str) -> list[str]:
    sets = [f"--set={s}" for s in FAST]
    return ["train", "--data", str(pack), "--out", str(out), "--steps", str(steps),
            "--checkpoint-every", str(every), "--no-progress", *sets, *extra]


def _losses(run: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in read_metrics(run / "metrics.jsonl", "train")]


@pytest.mark.slow
def test_a_run_killed_after_a_checkpoint_resumes_with_the_same_losses(small_pack, tmp_path):
    steps, every = 8, 3
    whole = _msapr(*_train_args(small_pack, tmp_path / "whole", steps, every))
    assert whole.returncode == 0, whole.stderr

    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "msapr.cli",
                             *_train_args(small_pack, cut, steps, every)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    deadline = time.monotonic() + 300
    while not (cut / "step-0000003.pt").exists():
        assert proc.poll() is None, "the run ended before its first checkpoint"
        assert time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = read_checkpoint(cut / "last.pt")["step"]
    assert killed_at < steps

    again = _msapr("train", "--data", str(small_pack), "--out", str(cut), "--resume",
                   "--no-progress")
    assert again.returncode == 0, again.stderr
    a, b = _losses(tmp_path / "whole"), _losses(cut)
    assert [s for s, _ in a] == [s for s, _ in b] == list(range(1, steps + 1))
    assert np.allclose([v for _, v in a], [v for _, v in b], rtol=0, atol=1e-6)
    ckpt_a = read_checkpoint(tmp_path / "whole" / "last.pt")
    ckpt_b = read_checkpoint(cut / "last.pt")
    for k, v in ckpt_a["model"].items():
        assert torch.allclose(v.float(), ckpt_b["model"][k].float(), atol=1e-6), k


DDP_SCRIPT = """
import json, os, sys, torch
from pathlib import Path
from msapr.config.run import resolve
from msapr.config.structured import parse_overrides
from msapr.train.loop import train

pack, out, sets = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:]
rank = int(os.environ["RANK"])
keys = []

def finish(task):
    torch.save({k: v.detach().clone() for k, v in task.state_dict().items()},
               out.parent / f"weights-{rank}.pt")
    (out.parent / f"keys-{rank}.json").write_text(json.dumps(keys))

cfg = resolve("tiny", overrides=parse_overrides(sets))
train(cfg, [pack], out, progress=False, on_batch=lambda step, b: keys.extend(b["key"]),
      on_finish=finish)
"""


@pytest.mark.slow
def test_two_ranks_see_different_samples_and_end_with_the_same_weights(small_pack, tmp_path):
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    run = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
         str(script), str(small_pack), str(tmp_path / "run"), *FAST, "train.steps=4",
         "train.checkpoint_every=2", "train.val_every=2"],
        capture_output=True, text=True, env=ENV, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    keys = [json.loads((tmp_path / f"keys-{r}.json").read_text()) for r in (0, 1)]
    assert len(keys[0]) == len(keys[1]) == 4 * 4
    assert not set(keys[0]) & set(keys[1])  # each rank its own part of the stream
    w0, w1 = (torch.load(tmp_path / f"weights-{r}.pt", weights_only=True) for r in (0, 1))
    assert w0.keys() == w1.keys()
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    assert w0["criterion.s_q"].item() != pytest.approx(-3.0, abs=1e-6)  # learned, then synced
    ckpt = read_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt["step"] == 4 and ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2
    assert torch.equal(ckpt["criterion"]["s_x"], w0["criterion.s_x"])


def _cfg(*sets: str):
    from msapr.config.run import resolve
    from msapr.config.structured import parse_overrides

    return resolve("tiny", overrides=parse_overrides([*FAST, *sets]))


def test_a_non_finite_loss_stops_the_run_with_a_clear_message(small_pack, tmp_path):
    from msapr.train.loop import NonFiniteLoss, train

    def poison(step, batch):
        if step == 2:
            batch["position"][:] = float("nan")

    with pytest.raises(NonFiniteLoss, match=r"not finite at step 2 .*train\.grad_clip"):
        train(_cfg("train.steps=3", "train.checkpoint_every=1"), [small_pack], tmp_path / "r",
              progress=False, on_batch=poison)
    assert read_checkpoint(tmp_path / "r" / "last.pt")["step"] == 1  # the last good step


def test_scene_position_frames_are_fixed_from_the_training_part_and_saved(small_pack,
                                                                          tmp_path):
    from msapr.model.checkpoint import load_model
    from msapr.pipeline.selection import select
    from msapr.train.loop import train

    cfg = _cfg("train.steps=1", "train.checkpoint_every=1", "model.position_frame=scene")
    last = train(cfg, [small_pack], tmp_path / "r", progress=False)
    model, _, scenes = load_model(last)
    selection = select([small_pack], cfg.data, "train", "train")  # validation part held out
    assert [tuple(s) for s in scenes] == selection.identities
    for i in range(len(scenes)):
        xyz = selection.positions(i)
        assert len(xyz) == selection.scenes[i].n > 0
        centre = xyz.mean(axis=0)
        rms = np.sqrt(((xyz - centre) ** 2).sum(axis=1).mean())
        np.testing.assert_allclose(model.position_centre[i].numpy(), centre, rtol=1e-6)
        np.testing.assert_allclose(float(model.position_scale[i]), rms, rtol=1e-6)


def test_sequence_validation_holds_out_a_walk_of_each_scene_and_says_so(small_pack, tmp_path,
                                                                        capsys):
    from msapr.train.loop import train

    cfg = _cfg("train.steps=2", "train.val_every=2", "data.val_by=sequence")
    train(cfg, [small_pack], tmp_path / "r", progress=True)
    said = capsys.readouterr()
    line = next(t for t in (said.out + said.err).splitlines() if t.startswith("validation:"))
    # Two walks of 16 frames per room: one of each held out, 32 frames in all.
    assert re.fullmatch(r"validation: 32 held-out frames, whole training sequences "
                        r"\(data\.val_by=sequence\): synth/room00 seq-0\d; synth/room01 seq-0\d",
                        line), line
    fits = [r for r in read_metrics(tmp_path / "r" / "metrics.jsonl")
            if r.get("kind") == "temperature"]
    assert fits and all(r["held_out"] == 32 for r in fits)


@pytest.mark.slow
def test_cli_refuses_what_would_make_a_different_run(small_pack, tmp_path):
    run = tmp_path / "run"
    first = _msapr(*_train_args(small_pack, run, 2, 2))
    assert first.returncode == 0, first.stderr
    config = json.loads((run / "config.json").read_text())
    assert config["scenes"] == [{"dataset": "synth", "scene": "room00"},
                                {"dataset": "synth", "scene": "room01"}]
    kinds = {r["kind"] for r in read_metrics(run / "metrics.jsonl")}
    assert kinds == {"train", "val", "temperature"}
    assert (run / "best.pt").exists()

    again = _msapr(*_train_args(small_pack, run, 2, 2))
    assert again.returncode == 2 and "already holds a run" in again.stderr
    changed = _msapr("train", "--data", str(small_pack), "--out", str(run), "--resume",
                     "--set", "train.lr=0.1")
    assert changed.returncode == 2 and "--resume cannot change train.lr" in changed.stderr
    both = _msapr("train", "--data", str(small_pack), "--out", str(tmp_path / "x"),
                  "--steps", "3", "--epochs", "1")
    assert both.returncode == 2 and "--steps and --epochs" in both.stderr
    extended = _msapr("train", "--data", str(small_pack), "--out", str(run), "--resume",
                      "--steps", "3", "--no-progress")
    assert extended.returncode == 0, extended.stderr
    assert [s for s, _ in _losses(run)] == [1, 2, 3]


# ----------------------------------------------------------------------------- weight average


def test_the_weight_average_follows_its_formula_and_copies_integer_buffers():
    from msapr.train.average import WeightAverage

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    avg = WeightAverage(net, decay=0.5)
    want = net[0].weight.detach().clone()
    for n in range(6):
        with torch.no_grad():
            net[0].weight.add_(1.0)
        net[1].num_batches_tracked += 3
        d = 0.0 if n == 0 else min(0.5, (1 + n) / (10 + n))  # the first update copies
        want = want * d + net[0].weight.detach() * (1 - d)
        avg.update(net)
        assert torch.allclose(avg.module[0].weight, want, atol=1e-6), n
        assert int(avg.module[1].num_batches_tracked) == int(net[1].num_batches_tracked)
    assert avg.updates == 6 and not avg.module.training
    assert not any(p.requires_grad for p in avg.module.parameters())
    with pytest.raises(MsaprError, match=r"train\.ema_decay"):
        from msapr.config.run import TrainConfig

        TrainConfig(ema_decay=1.0).validate()


class _Stop(Exception):
    pass


def _whole_and_resumed(run: dict, pack, tmp_path) -> tuple[dict, dict]:
    """``run`` trained in one go, and again stopped at step 5 (its checkpoint of step 3
    kept) and resumed: both final checkpoints."""
    from msapr.train.loop import train

    def stop(step, _batch):
        if step == 5:
            raise _Stop

    whole, cut = tmp_path / "whole", tmp_path / "cut"
    train(run, [pack], whole, progress=False)
    with pytest.raises(_Stop):
        train(run, [pack], cut, progress=False, on_batch=stop)
    assert read_checkpoint(cut / "last.pt")["step"] == 3
    train(None, [pack], cut, resume=True, progress=False)
    return read_checkpoint(whole / "last.pt"), read_checkpoint(cut / "last.pt")


def _ema_run(steps: int = 6) -> dict:
    from msapr.config.run import merge, preset

    return merge(preset("tiny"), {
        "augment": {"crop": 32, "resize_short": 48},
        "data": {"workers": 0, "val_fraction": 0.1},
        "train": {"batch_size": 4, "steps": steps, "log_every": 1, "val_every": 3,
                  "checkpoint_every": 3, "ema_decay": 0.9}})


def test_a_run_with_a_weight_average_resumes_exactly_and_hands_the_average_on(small_pack,
                                                                              tmp_path):
    from msapr.model.checkpoint import load_model
    from msapr.train.loop import train

    a, b = _whole_and_resumed(_ema_run(), small_pack, tmp_path)
    whole = tmp_path / "whole"
    assert a["ema_updates"] == b["ema_updates"] == 6
    for field in ("model", "ema"):
        for k, v in a[field].items():
            assert torch.equal(v, b[field][k]), (field, k)
    assert any(not torch.equal(v, a["model"][k]) for k, v in a["ema"].items())
    # What eval, predict and export load is the average.
    model, _, _ = load_model(whole / "last.pt")
    for k, v in model.state_dict().items():
        assert torch.equal(v, a["ema"][k]), k
    # A run started from this one (--init-from) starts from the average too: with a step
    # size of 1e-12 its weights after one step are the average's (BatchNorm's statistics
    # moved with the step's batch).
    cfg = _ema_run(steps=1)
    cfg.train.lr, cfg.train.ema_decay, cfg.train.val_every = 1e-12, 0.0, 0
    train(cfg, [small_pack], tmp_path / "next", init_from=whole / "last.pt", progress=False)
    c = read_checkpoint(tmp_path / "next" / "last.pt")
    assert "ema" not in c
    for k, _ in model.named_parameters():
        assert torch.allclose(c["model"][k], a["ema"][k], atol=1e-8), k


def test_a_run_saves_no_credential_of_its_storage_options(small_pack, tmp_path):
    from msapr.config.redact import REDACTED
    from msapr.train.loop import train
    from msapr.train.resume import resolve_start

    secret = "Bearer s3cr3t-abc123"
    options = ('data.storage_options={"client_kwargs": {"headers": {"Authorization": "'
               + secret + '"}, "aws_secret_access_key": "' + secret + '"}, "anon": false}')
    cfg = _cfg("train.steps=2", "train.checkpoint_every=1", options)
    run = tmp_path / "r"
    last = train(cfg, [small_pack], run, progress=False)
    written = [p for p in run.rglob("*") if p.is_file()]
    assert last in written and run / "config.json" in written
    for p in written:  # raw bytes, and each checkpoint as loaded (its pickled strings)
        assert secret.encode() not in p.read_bytes(), p
        if p.suffix == ".pt":
            assert secret not in repr(torch.load(p, weights_only=True)), p
    for saved in (json.loads((run / "config.json").read_text())["config"],
                  read_checkpoint(last)["config"]):
        opts = saved["data"]["storage_options"]
        assert opts == {"client_kwargs": {"headers": {"Authorization": REDACTED},
                                          "aws_secret_access_key": REDACTED}, "anon": False}
    # A plain --resume on this local pack goes on (the options are never sent); the run's
    # settings hold the redacted form, which no URL pack will take (test_remote).
    start = resolve_start(run, lambda base: base, resume=True)
    assert start.cfg.data.storage_options["client_kwargs"]["headers"] == {
        "Authorization": REDACTED}


def _fp16_run(steps: int = 6, **train: object) -> dict:
    from msapr.config.run import merge, preset

    return merge(preset("tiny"), {
        "augment": {"crop": 32, "resize_short": 48},
        "data": {"workers": 0, "val_fraction": 0.0},
        "train": {"batch_size": 4, "steps": steps, "log_every": 1, "checkpoint_every": 3,
                  "amp": "fp16", "grad_clip": 1.0, "lr_step": 4, **train}})


def _eager_scaler(monkeypatch) -> None:
    """A scaler that starts far too high and grows every other step, so a short run skips
    steps and changes its scale: what a resume must carry over."""
    from msapr.train import stage

    monkeypatch.setattr(stage, "build_scaler", lambda cfg, device: torch.amp.GradScaler(
        device.type, init_scale=2.0 ** 10, growth_interval=2))


def test_an_fp16_run_skips_overflowing_steps_and_resumes_exactly(small_pack, tmp_path,
                                                                monkeypatch):
    from msapr.model.checkpoint import OPTIONAL_KEYS, check_resumable

    _eager_scaler(monkeypatch)
    a, b = _whole_and_resumed(_fp16_run(), small_pack, tmp_path)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert a["scaler"] == b["scaler"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert a["scheduler"] == b["scheduler"]

    def records(run):
        return [(r["step"], r["loss"], r["skipped_steps"], r["lr"])
                for r in read_metrics(run / "metrics.jsonl", "train")]

    assert records(whole) == records(cut)
    skipped = [r[2] for r in records(whole)]
    assert set(skipped) == {0, 1} and isinstance(skipped[0], int)
    # The schedule's decay falls on its step whether or not updates were skipped.
    assert [r[3] for r in records(whole)] == pytest.approx([5e-4] * 3 + [5e-5] * 3)
    # A checkpoint written before the scaler existed resumes (the scaler starts afresh).
    assert "scaler" in OPTIONAL_KEYS
    old = {k: v for k, v in a.items() if k != "scaler"}
    check_resumable(old, whole / "last.pt")
    with pytest.raises(MsaprError, match="field 'scaler'"):
        check_resumable({**a, "scaler": {"scale": float("inf"), "_growth_tracker": 0}},
                        whole / "last.pt")


def test_a_compiled_run_trains_and_saves_plain_weights(small_pack, tmp_path, monkeypatch):
    from msapr.train import step
    from msapr.train.loop import train

    # Dynamo's graphs run as captured: no C++ compiler and no code generation, so the test
    # stays quick; that the steps went through torch.compile and the checkpoint are checked.
    graphs = []

    def backend(graph, example_inputs):
        graphs.append(graph)
        return graph.forward

    monkeypatch.setattr(step, "COMPILE_BACKEND", backend)
    cfg = _fp16_run(steps=2, amp="none", compile=True, grad_clip=0.0, lr_step=0)
    run = tmp_path / "run"
    train(cfg, [small_pack], run, progress=False)
    ckpt = read_checkpoint(run / "last.pt")
    assert ckpt["step"] == 2 and ckpt["config"]["train"]["compile"] is True
    assert graphs and not [k for k in ckpt["model"] if "_orig_mod" in k]
    assert not [k for k in ckpt["optimizer"]["state"] if not isinstance(k, int)]
    assert all(math.isfinite(r["loss"]) for r in read_metrics(run / "metrics.jsonl", "train"))


def test_only_fp16_scales_gradients():
    from msapr.config.run import TrainConfig
    from msapr.train.step import amp_dtype, build_scaler

    cpu = torch.device("cpu")
    assert isinstance(build_scaler(TrainConfig(amp="fp16"), cpu), torch.amp.GradScaler)
    assert amp_dtype(TrainConfig(amp="fp16")) == torch.float16
    for amp, dtype in (("none", None), ("bf16", torch.bfloat16)):
        assert build_scaler(TrainConfig(amp=amp), cpu) is None
        assert amp_dtype(TrainConfig(amp=amp)) == dtype


def test_init_from_may_add_or_drop_the_shortlist_and_keeps_every_other_weight(small_pack,
                                                                              tmp_path):
    from msapr.model.checkpoint import read_checkpoint
    from msapr.train.loop import train

    def run(name, *sets, init_from=None):
        cfg = _cfg("train.steps=1", "train.val_every=0", "train.lr=1e-12", *sets)
        return read_checkpoint(train(cfg, [small_pack], tmp_path / name, init_from=init_from,
                                     progress=False))

    exact = run("exact")
    added = run("added", "model.scene_shortlist=2", init_from=tmp_path / "exact" / "last.pt")
    assert added["config"]["model"]["scene_shortlist"] == 2
    assert {k for k in added["model"] if k.startswith("scene_shortlist.")}
    for k, v in exact["model"].items():  # a step of 1e-12 (BatchNorm statistics move)
        if "running_" not in k and "num_batches" not in k:
            torch.testing.assert_close(added["model"][k], v, rtol=0, atol=1e-6)
    dropped = run("dropped", "model.scene_shortlist=0",
                  init_from=tmp_path / "added" / "last.pt")
    assert dropped["config"]["model"]["scene_shortlist"] == 0
    assert not any(k.startswith("scene_shortlist.") for k in dropped["model"])
    # Any other architecture setting still comes with the weights.
    wider = run("wider", "model.d_model=128", init_from=tmp_path / "exact" / "last.pt")
    assert wider["config"]["model"]["d_model"] == exact["config"]["model"]["d_model"]
