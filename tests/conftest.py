"""Fixtures shared by several test files (keep each cheap and session-scoped)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A checkpoint of the `tiny` preset with random weights and 3 scenes in 2 datasets,
    written as `msapr train` writes one, and the model loaded back from it:
    ``(path, model, run_config, scenes)``."""
    import torch
    from msapr.config.run import preset
    from msapr.config.structured import to_dict
    try:
        from msapr.model import build_model
    except ImportError:  # while the model is being built in parallel
        pytest.skip("msapr.model.build_model is not there yet")
    from msapr.train.checkpoint import load_model, save_atomic

    torch.manual_seed(0)
    cfg = preset("tiny")
    scenes = [{"dataset": "other", "scene": "hall"}, {"dataset": "synth", "scene": "room_a"},
              {"dataset": "synth", "scene": "room_b"}]
    model = build_model(cfg.model, len(scenes), load_backbone_weights=False)
    path = tmp_path_factory.mktemp("ckpt") / "last.pt"
    save_atomic({"step": 0, "model": model.state_dict(), "config": to_dict(cfg),
                 "scenes": scenes, "msapr_version": "test"}, path)
    model, cfg, scenes = load_model(path)
    return path, model, cfg, scenes
