"""msapr train: checkpoints, exact resume after a kill, DDP, incremental scenes, quality."""

from __future__ import annotations

import json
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
from msapr.config.errors import MsaprError
from msapr.model.checkpoint import checkpoint_scenes, read_checkpoint, save_checkpoint
from msapr.train import checkpoint, incremental
from msapr.train.progress import MetricsLog, read_metrics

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
    with pytest.raises(MsaprError, match="cannot be loaded safely"):
        read_checkpoint(tmp_path / "junk.pt")
    torch.save({"step": 1}, tmp_path / "partial.pt")
    with pytest.raises(MsaprError, match="missing model, config, scenes"):
        read_checkpoint(tmp_path / "partial.pt")


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"step": 0, "model": Evil(), "config": {}, "scenes": []}, tmp_path / "evil.pt")
    with pytest.raises(MsaprError, match="weights_only"):
        read_checkpoint(tmp_path / "evil.pt")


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


@pytest.mark.slow
def test_cli_refuses_what_would_make_a_different_run(small_pack, tmp_path):
    run = tmp_path / "run"
    first = _msapr(*_train_args(small_pack, run, 2, 2))
    assert first.returncode == 0, first.stderr
    config = json.loads((run / "config.json").read_text())
    assert config["scenes"] == [{"dataset": "synth", "scene": "room00"},
                                {"dataset": "synth", "scene": "room01"}]
    assert {r["kind"] for r in read_metrics(run / "metrics.jsonl")} == {"train", "val"}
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


# ----------------------------------------------------------------------------- quality

# Two rendered rooms, and a third one in another dataset that arrives later. 64x48 images,
# trained on their full-height 48 px crops: small enough for CI, large enough to learn.
QUALITY = [
    "augment.crop=48", "augment.resize_short=48", "train.batch_size=8", "data.workers=1",
    "data.shuffle_buffer=32", "train.log_every=10", "data.val_fraction=0.05",
    "train.val_every=0", "train.checkpoint_every=0",
]
BASE_STEPS = 300


@pytest.fixture(scope="session")
def rooms(tmp_path_factory):
    """Packs: ``old`` (synth/room00, synth/room01) and ``new`` (annex/room00); 3 training
    sequences and 2 test sequences of 32 frames per room."""
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.synth import write_dataset

    root = tmp_path_factory.mktemp("rooms")
    packs = {}
    for key, dataset, seed, n in (("old", "synth", 0, 2), ("new", "annex", 1, 1)):
        raw = write_dataset(root / "raw" / dataset, layout="7scenes", scenes=n, train_seqs=3,
                            test_seqs=2, frames=32, size=(64, 48), seed=seed)
        packs[key] = root / dataset
        pack(packs[key], [str(raw)], PackOptions(resize_short=48, workers=0, shard_samples=32))
    return packs


def _test_errors(ckpt: Path, packs: list[Path], out: Path) -> dict[str, dict]:
    """Per scene: test-split medians and the mean-pose baseline's (msapr eval's numbers)."""
    from msapr.evaluate.runner import evaluate

    report = evaluate(ckpt, packs, out, make_plots=False, timing_images=0, workers=0)
    return {f"{s['dataset']}/{s['scene']}": s for s in report["scenes"]}


@pytest.fixture(scope="session")
def base_run(rooms, tmp_path_factory):
    """``tiny`` trained from scratch on the two old rooms: (last.pt, test errors)."""
    from msapr.train.loop import train

    out = tmp_path_factory.mktemp("base")
    cfg = _quality_cfg(f"train.steps={BASE_STEPS}", f"train.lr_step={BASE_STEPS * 2 // 3}")
    last = train(cfg, [rooms["old"]], out / "run", progress=False)
    return last, _test_errors(last, [rooms["old"]], out / "report")


def _quality_cfg(*sets: str):
    from msapr.config.run import resolve
    from msapr.config.structured import parse_overrides

    return resolve("tiny", overrides=parse_overrides([*QUALITY, *sets]))


def _ratios(entry: dict) -> tuple[float, float]:
    return (entry["median_position_m"] / entry["baseline_median_position_m"],
            entry["median_orientation_deg"] / entry["baseline_median_orientation_deg"])


@pytest.mark.slow
def test_a_short_run_learns_and_beats_the_mean_pose_baseline(base_run):
    last, errors = base_run
    losses = [loss for _, loss in _losses(last.parent)]
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    assert set(errors) == {"synth/room00", "synth/room01"}
    for name, entry in errors.items():
        pos, ori = _ratios(entry)
        assert pos < 0.8 and ori < 0.6, (name, pos, ori)
        assert entry["scene_accuracy"] > 0.9, name


@pytest.mark.slow
def test_a_new_scene_is_learnt_from_the_old_model_without_losing_the_old_ones(
        rooms, base_run, tmp_path):
    """--init-from with a new room: the old rooms stay as good (the average of their medians,
    the paper's per-dataset number, within 10%; no room more than 25% worse), the new room
    beats its baseline, in a third of the base run's steps; a model trained from scratch for
    as many steps is far worse on the old rooms."""
    from msapr.train.loop import train

    base, before = base_run
    steps = BASE_STEPS // 3
    # A fine-tune re-warms a model whose rate had decayed to 5e-5: 2e-4 moves the new query
    # quickly without undoing the old scenes (5e-4 did; 1e-4 left the new room unlearnt).
    cfg = _quality_cfg(f"train.steps={steps}", f"train.lr_step={steps * 2 // 3}",
                       "train.lr=2e-4")
    packs = [rooms["old"], rooms["new"]]
    grown = train(cfg, packs, tmp_path / "grown", init_from=base, progress=False)
    after = _test_errors(grown, packs, tmp_path / "report")
    assert checkpoint_scenes(read_checkpoint(grown)) == [
        ("synth", "room00"), ("synth", "room01"), ("annex", "room00")]  # old indices kept

    old = ("synth/room00", "synth/room01")
    for key in ("median_position_m", "median_orientation_deg"):
        mean_before = np.mean([before[n][key] for n in old])
        mean_after = np.mean([after[n][key] for n in old])
        assert mean_after <= 1.1 * mean_before, (key, mean_before, mean_after)
        for n in old:
            assert after[n][key] <= 1.25 * before[n][key], (n, key)
    pos, ori = _ratios(after["annex/room00"])
    assert pos < 1 and ori < 1, (pos, ori)

    anew = train(_quality_cfg(f"train.steps={steps}", f"train.lr_step={steps * 2 // 3}"),
                 packs, tmp_path / "anew", progress=False)
    scratch = _test_errors(anew, packs, tmp_path / "report-anew")
    for key in ("median_position_m", "median_orientation_deg"):
        assert (np.mean([scratch[n][key] for n in old])
                > 1.2 * np.mean([after[n][key] for n in old])), key
