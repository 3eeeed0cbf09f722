"""bench/seeds.py: a variant's per-scene change over seeds, with its standard error."""

import importlib.util
import json
from pathlib import Path

import pytest

SPEC = importlib.util.spec_from_file_location(
    "bench_seeds", Path(__file__).resolve().parents[1] / "bench" / "seeds.py")
seeds = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(seeds)


def _run(path: Path, pos: float, ori: float, acc: float) -> Path:
    scene = {"scene": "indoor/room", "position_ratio": pos, "orientation_ratio": ori,
             "scene_accuracy": acc}
    path.write_text(json.dumps({"last": {"scenes": [scene]}}))
    return path


def test_change_and_its_standard_error_come_from_both_variants_seeds(tmp_path, capsys):
    base = [_run(tmp_path / "b0.json", 0.2, 0.1, 1.0), _run(tmp_path / "b1.json", 0.3, 0.1, 0.9)]
    var = [_run(tmp_path / "v0.json", 0.3, 0.12, 0.95), _run(tmp_path / "v1.json", 0.3, 0.08, 1.0)]
    cell = seeds.compare({"base": base, "var": var})["indoor/room"]["var"]
    # Baseline position mean 0.25, sd 0.0707; the variant 0.30 with no spread: +20% with a
    # standard error of sqrt(0.005 / 2) / 0.25 = 20%.
    assert cell["position_change"] == pytest.approx(0.2)
    assert cell["position_change_se"] == pytest.approx(0.2)
    assert cell["orientation_change"] == pytest.approx(0.0, abs=1e-12)
    assert (cell["min_accuracy"], cell["seeds"]) == (0.95, 2)
    assert seeds.main([f"base={base[0]},{base[1]}", f"var={var[0]},{var[1]}"]) == 0
    assert "+20% ± 20 / +0% ± " in capsys.readouterr().out


def test_bad_arguments_name_what_is_wrong(tmp_path):
    for bad in ("nofiles", "a=,"):
        with pytest.raises(SystemExit, match="expected NAME=FILE"):
            seeds.main([bad])
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(SystemExit, match=r"x\.json: not a `bench/real_motion\.py --json` file"):
        seeds.main([f"a={tmp_path / 'x.json'}"])
    (tmp_path / "y.json").write_text('{"last": {"scenes": [{"scene": "indoor/room"}]}}')
    with pytest.raises(SystemExit, match=r"y\.json: not a .*position_ratio"):
        seeds.main([f"a={tmp_path / 'y.json'}"])
