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


def test_margin_check_says_what_no_change_would_show(tmp_path, capsys):
    # One scene; the baseline's seeds 0.2 / 0.3 (position, sd 0.0707 around 0.25) and the
    # variant's the same: no change, a pooled spread of 28% of the mean.
    files = {n: [_run(tmp_path / f"{n}{i}.json", p, 0.1 + 0.01 * i, 1.0)
                 for i, p in enumerate((0.2, 0.3))] for n in ("base", "var")}
    table = seeds.compare(files)
    m = seeds.margin_check(table, "base", "var", 0.05)
    assert (m["measures"], m["beyond"], m["worse_beyond"]) == (2, 0, 0)
    assert m["mean_change"] == pytest.approx(0.0, abs=1e-12)
    # position: se of a no-change difference 0.283 * sqrt(1/2 + 1/2) = 0.283, so
    # P(|d| > 0.05) = 2 (1 - Phi(0.177)) = 0.860
    sd = 0.0707107 / 0.25
    p_pos = 2 * (1 - seeds._normal_cdf(0.05 / sd))
    assert p_pos == pytest.approx(0.860, abs=1e-3)
    sd_q = 0.00707107 / 0.105
    p_ori = 2 * (1 - seeds._normal_cdf(0.05 / sd_q))
    assert m["expected_beyond_if_no_change"] == pytest.approx(p_pos + p_ori)
    assert m["all_within_if_no_change"][1] == pytest.approx((1 - p_pos) * (1 - p_ori))
    assert m["all_within_if_no_change"][8] > m["all_within_if_no_change"][1]
    assert seeds.main([f"{n}={f[0]},{f[1]}" for n, f in files.items()] + ["--margin", "0.05"]) == 0
    assert "var: 0 of 2 measures beyond ±5% (0 worse)" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="two or more seeds"):
        seeds.main([f"base={files['base'][0]}", f"var={files['var'][0]}", "--margin", "0.05"])
    with pytest.raises(SystemExit, match="give a fraction"):
        seeds.main([f"base={files['base'][0]},{files['base'][1]}", "--margin", "5"])


def test_chi2_percentile():
    for dof, q in ((3, 7.815), (10, 18.307), (20, 31.410), (40, 55.758)):
        assert seeds.chi2_95(dof) == pytest.approx(q, rel=0.01)


def test_margin_check_with_no_spread(tmp_path):
    files = {n: [_run(tmp_path / f"{n}{i}.json", 0.2, 0.1, 1.0) for i in range(2)]
             for n in ("base", "var")}
    m = seeds.margin_check(seeds.compare(files), "base", "var", 0.05)
    assert m["expected_beyond_if_no_change"] == 0 and m["sum_z2"] == 0
    assert m["all_within_if_no_change"][1] == 1
