"""msapr train: checkpoints, exact resume after a kill, DDP, incremental scenes, quality."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch
from msapr.config.errors import MsaprError
from msapr.train import checkpoint, incremental
from msapr.train.progress import MetricsLog, read_metrics

# ----------------------------------------------------------------------------- unit


def test_rng_state_round_trips_through_a_weights_only_checkpoint(tmp_path):
    random.seed(1)
    np.random.seed(2)  # noqa: NPY002 (the global state is what the loop must restore)
    torch.manual_seed(3)
    state = checkpoint.capture_rng()
    expected = (random.random(), np.random.rand(), torch.rand(1).item())  # noqa: NPY002
    checkpoint.save_atomic({"rng": [state]}, tmp_path / "c.pt")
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
        checkpoint.read(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(MsaprError, match="cannot be loaded safely"):
        checkpoint.read(tmp_path / "junk.pt")
    torch.save({"step": 1}, tmp_path / "partial.pt")
    with pytest.raises(MsaprError, match="missing model, config, scenes"):
        checkpoint.read(tmp_path / "partial.pt")


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"step": 0, "model": Evil(), "config": {}, "scenes": []}, tmp_path / "evil.pt")
    with pytest.raises(MsaprError, match="weights_only"):
        checkpoint.read(tmp_path / "evil.pt")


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
