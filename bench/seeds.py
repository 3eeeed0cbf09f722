"""How far a setting moves `tiny`'s per-scene results, against how far the seed alone does.

Reads the ``--json`` files of ``bench/real_motion.py`` runs, several seeds per variant, and
prints per scene the baseline variant's mean position and orientation ratio (to the mean-pose
baseline) with the seeds' standard deviation, and for each other variant its means as a
change from the baseline's, with the standard error of that change (from both variants'
seed spreads) and the lowest scene accuracy over its seeds. A change smaller than about twice
its standard error is not told apart from another draw of seeds.

    python bench/seeds.py tiny=/tmp/a-s0.json,/tmp/a-s1.json,/tmp/a-s2.json \\
        k3=/tmp/k3-s0.json,/tmp/k3-s1.json,/tmp/k3-s2.json

The first ``NAME=FILE,...`` is the baseline; ``--json FILE`` writes the numbers.

``--margin 0.05`` asks what a bar of "within 5% of the baseline on every scene measure" can
tell at these seed counts. For each variant it prints how many measures (a scene's
position or orientation) moved by more than the margin, how many would on average if the
variant changed nothing at all (each measure's seed spread, both variants' pooled, against
the margin), the chance that such a no-change variant stays within it on every measure,
at these seed counts and at twice, four and eight times as many, the mean change over all
measures, and the sum of the squared changes in standard errors, which under no change
follows a chi-squared law with one degree of freedom per measure (its 95th percentile
beside it).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def scene_rows(files: list[Path]) -> dict[str, list[tuple[float, float, float]]]:
    """Per scene ``dataset/scene``: one ``(position ratio, orientation ratio, accuracy)``
    per file (run), from its ``last`` checkpoint's results."""
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for f in files:
        try:
            for s in json.loads(f.read_text())["last"]["scenes"]:
                rows.setdefault(s["scene"], []).append(
                    (s["position_ratio"], s["orientation_ratio"], s["scene_accuracy"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SystemExit(f"{f}: not a `bench/real_motion.py --json` file ({e!r})") from None
    return rows


def _mean_sd(x: list[float]) -> tuple[float, float]:
    m = sum(x) / len(x)
    sd = math.sqrt(sum((v - m) ** 2 for v in x) / (len(x) - 1)) if len(x) > 1 else math.nan
    return m, sd


def compare(groups: dict[str, list[Path]]) -> dict[str, dict]:
    """Per scene: the baseline's (first group's) means and spreads, and each other group's
    relative change in position and orientation with its standard error."""
    names = list(groups)
    data = {n: scene_rows(fs) for n, fs in groups.items()}
    out: dict[str, dict] = {}
    for scene, base in data[names[0]].items():
        entry: dict[str, dict] = {}
        ref = [_mean_sd([r[k] for r in base]) for k in (0, 1)]
        for n in names:
            runs = data[n].get(scene)
            if not runs:
                continue
            cell = {"seeds": len(runs), "min_accuracy": min(r[2] for r in runs),
                    "mean_accuracy": sum(r[2] for r in runs) / len(runs)}
            for k, what in ((0, "position"), (1, "orientation")):
                m, sd = _mean_sd([r[k] for r in runs])
                (bm, bsd), nb = ref[k], len(base)
                cell[what] = m
                cell[f"{what}_sd"] = sd
                cell[f"{what}_change"] = m / bm - 1
                cell[f"{what}_change_se"] = math.sqrt(sd ** 2 / len(runs) + bsd ** 2 / nb) / bm
            entry[n] = cell
        out[scene] = entry
    return out


def markdown(table: dict[str, dict], names: list[str]) -> str:
    head = f"| scene | {names[0]} |" + "".join(f" {n} |" for n in names[1:])
    lines = [head, "|:--" * (len(names) + 1) + "|"]
    for scene, entry in table.items():
        b = entry[names[0]]
        cells = [f"{b['position']:.3f} / {b['orientation']:.3f} (sd {b['position_sd']:.3f} / "
                 f"{b['orientation_sd']:.3f}, {b['seeds']} seeds), lowest accuracy "
                 f"{100 * b['min_accuracy']:.0f}%"]
        for n in names[1:]:
            c = entry.get(n)
            cells.append("-" if c is None else
                         f"{100 * c['position_change']:+.0f}% ± {100 * c['position_change_se']:.0f}"
                         f" / {100 * c['orientation_change']:+.0f}% ± "
                         f"{100 * c['orientation_change_se']:.0f}, lowest accuracy "
                         f"{100 * c['min_accuracy']:.0f}% ({c['seeds']} seeds)")
        lines.append(f"| {scene} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _normal_cdf(z: float) -> float:
    return 0.5 * (1 + math.erf(z / math.sqrt(2)))


def chi2_95(dof: int) -> float:
    """The 95th percentile of the chi-squared law (Wilson and Hilferty's approximation,
    within 1% from 3 degrees of freedom up)."""
    a = 2 / (9 * dof)
    return dof * (1 - a + 1.6449 * math.sqrt(a)) ** 3


def margin_check(table: dict[str, dict], base: str, name: str, margin: float) -> dict:
    """What "within ``margin`` on every measure" tells for variant ``name`` against ``base``:
    see the module docstring. Needs two or more seeds of each."""
    spreads, changes, z2 = [], [], 0.0
    for entry in table.values():
        b, v = entry[base], entry.get(name)
        if v is None:
            continue
        for what in ("position", "orientation"):
            pooled = math.sqrt((b[f"{what}_sd"] ** 2 + v[f"{what}_sd"] ** 2) / 2) / b[what]
            spreads.append((pooled, b["seeds"], v["seeds"]))
            change, se = v[f"{what}_change"], v[f"{what}_change_se"]
            changes.append(change)
            z2 += (change / se) ** 2 if se else (math.inf if change else 0.0)

    def no_change(times: int) -> tuple[float, float]:
        # with no spread at all a variant that changes nothing moves nothing
        probs = [2 * (1 - _normal_cdf(margin / (sd * math.sqrt(1 / (times * na)
                                                                + 1 / (times * nb)))))
                 if sd else 0.0 for sd, na, nb in spreads]
        return sum(probs), math.prod(1 - q for q in probs)

    if not changes:
        raise SystemExit(f"{name}: no scene in common with {base}")
    mean, sd = _mean_sd(changes)
    chances = {t: no_change(t) for t in (1, 2, 4, 8)}
    return {"measures": len(changes), "beyond": sum(abs(c) > margin for c in changes),
            "worse_beyond": sum(c > margin for c in changes),
            "expected_beyond_if_no_change": chances[1][0],
            "all_within_if_no_change": {t: c[1] for t, c in chances.items()},
            "mean_change": mean, "mean_change_se": sd / math.sqrt(len(changes)),
            "sum_z2": z2, "sum_z2_95": chi2_95(len(changes))}


def margin_text(name: str, m: dict, margin: float) -> str:
    chances = ", ".join(f"{t}x {100 * q:.2g}%" for t, q in m["all_within_if_no_change"].items())
    return (f"{name}: {m['beyond']} of {m['measures']} measures beyond ±{100 * margin:.0f}% "
            f"({m['worse_beyond']} worse); a variant that changed nothing would put "
            f"{m['expected_beyond_if_no_change']:.1f} beyond on average, and stay within on "
            f"all {m['measures']} with chance (at these seed counts and multiples) {chances}; "
            f"mean change {100 * m['mean_change']:+.1f}% ± {100 * m['mean_change_se']:.1f}; "
            f"sum of z^2 {m['sum_z2']:.1f} (no change: below {m['sum_z2_95']:.1f} in 95%)")


def parse_groups(args: list[str]) -> dict[str, list[Path]]:
    groups: dict[str, list[Path]] = {}
    for a in args:
        name, _, files = a.partition("=")
        paths = [Path(f) for f in files.split(",") if f]
        if not name or not paths:
            raise SystemExit(f"{a!r}: expected NAME=FILE[,FILE...]")
        if name in groups:
            raise SystemExit(f"{name!r} is given twice")
        groups[name] = paths
    if not groups:
        raise SystemExit("give at least one NAME=FILE[,FILE...], the baseline first")
    return groups


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("groups", nargs="+", metavar="NAME=FILE,...",
                   help="a variant's run files, the baseline first")
    p.add_argument("--json", type=Path, default=None, help="write the numbers here")
    p.add_argument("--margin", type=float, default=None,
                   help="e.g. 0.05: what a bar of 'within 5%% on every scene' can tell")
    a = p.parse_args(argv)
    groups = parse_groups(a.groups)
    names = list(groups)
    if a.margin is not None:
        if not 0 < a.margin < 1:
            raise SystemExit(f"--margin {a.margin}: give a fraction, e.g. 0.05 for 5%")
        if any(len(f) < 2 for f in groups.values()):
            raise SystemExit("--margin needs two or more seeds of every variant")
    table = compare(groups)
    print(markdown(table, names))
    margins = {}
    if a.margin is not None:
        for n in names[1:]:
            margins[n] = margin_check(table, names[0], n, a.margin)
            print("\n" + margin_text(n, margins[n], a.margin))
    if a.json:
        a.json.write_text(json.dumps({**table, **({"margin": margins} if margins else {})},
                                     indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
