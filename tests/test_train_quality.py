"""msapr train learns: a short run beats the mean-pose baseline, and a new scene is learnt
from an old model without losing the old ones (the slowest training tests, a file of their
own so that pytest-xdist runs them beside test_train.py's)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from msapr.model.checkpoint import checkpoint_scenes, read_checkpoint
from msapr.train.metrics_jsonl import read_metrics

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
    from msapr.evaluate.runner import EvalOptions, evaluate

    report = evaluate(ckpt, packs, out,
                      EvalOptions(make_plots=False, timing_images=0, workers=0))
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


def _losses(run: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in read_metrics(run / "metrics.jsonl", "train")]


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
