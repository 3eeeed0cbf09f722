"""Fixtures shared by several test files (keep each cheap and session-scoped)."""

from __future__ import annotations

import os

import pytest

# The suite runs on pytest-xdist's workers, one per CPU (`-n auto --dist loadscope` in
# pyproject.toml: each test file on one worker, so its fixtures are built once). The files
# that take longest go first, so that the workers finish together instead of one of them
# starting a two-minute file last (their times on 2 cores: bench/RESULTS.md, "Test suite").
LONGEST_FIRST = ["test_train.py", "test_train_quality.py", "test_kill.py", "test_output.py",
                 "test_demo.py", "test_cluster.py", "test_export.py", "test_api.py"]


def pytest_xdist_auto_num_workers(config) -> int:
    """``-n auto``: the CPUs this process may use (affinity, cgroup quota), not the machine's."""
    from msapr.storage.processes import usable_cpus

    return max(1, int(usable_cpus()))


def _share_the_cpus() -> None:
    """Each worker's share of the CPUs as its compute threads (unless OMP_NUM_THREADS is set),
    for the tests' own torch and the commands they start, and threads that sleep when they
    wait: two workers with two spinning threads each on two cores take turns."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1 and "OMP_NUM_THREADS" not in os.environ:
        from msapr.storage.processes import usable_cpus

        os.environ["OMP_NUM_THREADS"] = str(max(1, int(usable_cpus()) // workers))
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


_share_the_cpus()


def pytest_collection_modifyitems(items):
    """Every test not marked ``slow`` is ``quick``: ``pytest -m quick`` is the inner loop. The
    longest files are moved to the front (a stable sort: each file's tests keep their order)."""
    for item in items:
        if item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.quick)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A checkpoint of the `tiny` preset, untrained, with 3 scenes in 2 datasets, written as
    `msapr train` writes one, and the model loaded back from it:
    ``(path, model, run_config, scenes)``.

    The backbone has the ImageNet Lite0 weights that ship in a wheel (no download): with a
    random backbone in eval mode the features all but vanish (std ~1e-6 at level 4), so
    every image and every scene get the same outputs and the scene argmax is a float-noise
    tie. The transformers and heads are random."""
    import torch
    from msapr.config.run import preset
    from msapr.config.structured import to_dict
    from msapr.model import build_model
    from msapr.model.checkpoint import load_model, save_checkpoint

    torch.manual_seed(0)
    cfg = preset("tiny")
    scenes = [{"dataset": "other", "scene": "hall"}, {"dataset": "synth", "scene": "room_a"},
              {"dataset": "synth", "scene": "room_b"}]
    model = build_model(cfg.model, len(scenes), load_backbone_weights=True)
    path = tmp_path_factory.mktemp("ckpt") / "last.pt"
    save_checkpoint({"step": 0, "model": model.state_dict(), "config": to_dict(cfg),
                 "scenes": scenes, "msapr_version": "test"}, path)
    model, cfg, scenes = load_model(path)
    return path, model, cfg, scenes


# Small rendered datasets in the native layouts (msapr synth). Each takes about a second.
# `plan_dataset(layout=..., **SYNTH_SMALL)` minus `size` gives the exact poses they hold;
# the `*_plan` fixtures return that plan.
SYNTH_SMALL = {"scenes": 2, "train_seqs": 2, "test_seqs": 1, "frames": 12, "seed": 0}
SYNTH_SIZE = (64, 48)


@pytest.fixture(scope="session")
def synth_7scenes(tmp_path_factory):
    """Root of a 7Scenes-layout dataset: scenes room00, room01; seq-01, seq-02 train,
    seq-03 test; 12 frames each at 64x48."""
    from msapr.synth import write_dataset

    root = tmp_path_factory.mktemp("synth") / "7scenes"
    return write_dataset(root, layout="7scenes", size=SYNTH_SIZE, **SYNTH_SMALL)


@pytest.fixture(scope="session")
def synth_cambridge(tmp_path_factory):
    """Root of a Cambridge-layout dataset: scenes Plaza00, Plaza01; seq1, seq2 train, seq3
    test; 12 frames each at 64x48."""
    from msapr.synth import write_dataset

    root = tmp_path_factory.mktemp("synth") / "cambridge"
    return write_dataset(root, layout="cambridge", size=SYNTH_SIZE, **SYNTH_SMALL)


@pytest.fixture(scope="session")
def synth_7scenes_plan():
    """The plan (names, splits, exact poses) of ``synth_7scenes``."""
    from msapr.synth import plan_dataset

    return plan_dataset(layout="7scenes", **SYNTH_SMALL)


@pytest.fixture(scope="session")
def synth_cambridge_plan():
    """The plan (names, splits, exact poses) of ``synth_cambridge``."""
    from msapr.synth import plan_dataset

    return plan_dataset(layout="cambridge", **SYNTH_SMALL)


@pytest.fixture(scope="session")
def packed(tmp_path_factory, synth_7scenes, synth_cambridge):
    """A pack (msapr pack) of both synth datasets in one directory: datasets "7scenes"
    (room00, room01: scene_id 0, 1) and "cambridge" (Plaza00, Plaza01: 2, 3); 72 samples
    each (48 train, 24 test), stored as 64x48 JPEG, at most 8 samples per shard."""
    from msapr.pipeline.pack import PackOptions, pack

    out = tmp_path_factory.mktemp("packed") / "pack"
    pack(out, [str(synth_7scenes), str(synth_cambridge)],
         PackOptions(resize_short=64, shard_samples=8, workers=0))
    return out
