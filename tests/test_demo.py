"""The main job end to end, smaller: synth -> pack -> train -> eval through the real CLI."""

import json

import pytest
from msapr.cli.demo import run_demo

SCENE_KEYS = {
    "dataset", "scene", "scene_id", "n", "median_position_m", "median_orientation_deg",
    "mean_position_m", "mean_orientation_deg", "p90_position_m", "p90_orientation_deg",
    "scene_accuracy", "recall", "baseline_median_position_m", "baseline_median_orientation_deg",
}


@pytest.mark.slow
def test_quick_demo_beats_the_mean_pose_baseline(tmp_path):
    report_dir = run_demo(tmp_path / "demo", quick=True)
    report = json.loads((report_dir / "report.json").read_text())
    scenes = report["scenes"]
    assert {(s["dataset"], s["scene"]) for s in scenes} == {
        ("indoor", "room00"), ("indoor", "room01"), ("outdoor", "Plaza00")}
    for s in scenes:
        assert SCENE_KEYS <= set(s), SCENE_KEYS - set(s)
        assert s["n"] == 24
    # Trained for 60 steps only, the model must already place cameras better than the scene's
    # mean training position, on average over scenes, and tell the scenes apart. Orientation
    # needs more steps: at 60 it is still near the baseline, but not worse on average than
    # it by a quarter (random rotations would be far worse: a broken frame or head shows).
    pos = sum(s["median_position_m"] / s["baseline_median_position_m"] for s in scenes)
    assert pos / len(scenes) < 1.0
    rot = sum(s["median_orientation_deg"] / s["baseline_median_orientation_deg"] for s in scenes)
    assert rot / len(scenes) < 1.25
    assert sum(s["scene_accuracy"] for s in scenes) / len(scenes) > 0.9
    for name in ("report.md", "predictions.parquet"):
        assert (report_dir / name).is_file()
    assert list((report_dir / "plots").glob("*.png"))
