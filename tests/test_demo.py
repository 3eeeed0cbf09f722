"""The main job end to end, smaller: synth -> pack -> train -> eval through the real CLI;
then rerun into the same folder, as is and with another seed."""

import json

import pytest
from msapr.cli import demo
from msapr.cli.demo import run_demo
from msapr.config.errors import MsaprError

SCENE_KEYS = {
    "dataset", "scene", "scene_id", "n", "median_position_m", "median_orientation_deg",
    "mean_position_m", "mean_orientation_deg", "p90_position_m", "p90_orientation_deg",
    "scene_accuracy", "recall", "baseline_median_position_m", "baseline_median_orientation_deg",
}


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory):
    """The quick demo's folder and report directory, after one run."""
    out = tmp_path_factory.mktemp("demo")
    return out, run_demo(out, quick=True)


@pytest.mark.slow
def test_quick_demo_beats_the_mean_pose_baseline(quick_demo):
    _, report_dir = quick_demo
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


def _mtimes(folder):
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_the_demo_reruns_into_its_folder(quick_demo, monkeypatch):
    out, report_dir = quick_demo
    folder = report_dir.parent
    assert folder == out / "quick"
    made = {name: _mtimes(folder / name) for name in ("data", "pack", "run")}
    assert all(made.values())
    # Again with the same plan: the datasets, the pack and the finished run are kept.
    assert run_demo(out, quick=True) == report_dir
    assert {name: _mtimes(folder / name) for name in made} == made
    assert (report_dir / "report.json").is_file()
    plan = json.loads((folder / "demo-plan.json").read_text())
    assert plan["done"] == sorted(["indoor", "outdoor", "pack", "train", "eval"])

    # Another seed has a folder of its own beside the first; stopped as it starts training
    # (the training itself is the first run's, as tested above).
    real_run = demo._run

    def stop_at_train(args):
        if args[0] == "train":
            raise KeyboardInterrupt
        real_run(args)

    monkeypatch.setattr(demo, "_run", stop_at_train)
    with pytest.raises(KeyboardInterrupt):
        run_demo(out, quick=True, seed=1)
    assert {name: _mtimes(folder / name) for name in made} == made
    other = out / "quick-seed-1"
    assert json.loads((other / "demo-plan.json").read_text())["done"] == [
        "indoor", "outdoor", "pack"]
    assert (other / "pack").is_dir() and not (other / "run").exists()

    # Rerun after the interruption: what finished is kept, an interrupted run continues.
    (other / "run").mkdir()
    (other / "run" / "last.pt").write_bytes(b"")  # what an interrupted run leaves
    ran = []
    monkeypatch.setattr(demo, "_run", ran.append)
    run_demo(out, quick=True, seed=1)
    assert [a[0] for a in ran] == ["inspect", "train", "eval"]
    assert ran[1][-2:] == ["--resume", "auto"]


def test_the_demo_leaves_a_folder_it_did_not_make(tmp_path):
    (tmp_path / "data" / "indoor").mkdir(parents=True)
    (tmp_path / "data" / "indoor" / "mine.txt").write_text("not the demo's")
    with pytest.raises(MsaprError, match=r"holds indoor but no demo-plan.json"):
        run_demo(tmp_path)
    assert (tmp_path / "data" / "indoor" / "mine.txt").is_file()
    assert not (tmp_path / "demo-plan.json").exists()
