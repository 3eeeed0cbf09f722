"""Does the `tiny` preset learn rendered scenes? synth -> pack -> train -> eval, end to end.

Renders indoor scenes (7Scenes layout) and, with ``--outdoor``, outdoor scenes (Cambridge
layout) that train together with them, packs both into one pack, trains ``tiny`` on every
scene at once, evaluates the test split and prints, per scene, the median errors next to the
mean-pose baseline's (``msapr eval``'s: mean training position, chordal-mean rotation) with
the issue's targets: position <= 0.5x, orientation <= 0.25x the baseline's, scene
classification > 95%.

    python bench/tiny_accuracy.py --work /tmp/tiny-acc --outdoor
    python bench/tiny_accuracy.py --work /tmp/tiny-acc --outdoor --reuse-data --set train.lr=5e-4

Exit status 0 when every scene meets the targets, 1 otherwise. ``--json FILE`` writes the
numbers. Timings are wall-clock on this machine and depend on its load.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

POSITION_TARGET = 0.5
ORIENTATION_TARGET = 0.25
SCENE_TARGET = 0.95


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, required=True, help="folder for data, pack, run, report")
    p.add_argument("--outdoor", action="store_true", help="add Cambridge-layout scenes")
    p.add_argument("--scenes", type=int, default=3, help="scenes per layout")
    p.add_argument("--train-seqs", type=int, default=3)
    p.add_argument("--frames", type=int, default=100, help="frames per sequence")
    p.add_argument("--indoor-size", default="160x120", help="rendered WxH, indoor")
    p.add_argument("--outdoor-size", default="192x108", help="rendered WxH, outdoor")
    p.add_argument("--resize-short", type=int, default=128, help="msapr pack --resize-short")
    p.add_argument("--seed", type=int, default=0, help="synth seed")
    p.add_argument("--steps", type=int, default=None, help="train.steps (default: the preset)")
    p.add_argument("--set", dest="sets", action="append", default=[],
                   help="training override KEY=VALUE (repeatable)")
    p.add_argument("--reuse-data", action="store_true",
                   help="keep WORK/data and WORK/pack from an earlier run with the same sizes")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    return p.parse_args(argv)


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def make_data(a: argparse.Namespace) -> tuple[Path, dict[str, float]]:
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.synth import write_dataset

    data, pack_dir = a.work / "data", a.work / "pack"
    spec = {k: getattr(a, k) for k in ("outdoor", "scenes", "train_seqs", "frames",
                                       "indoor_size", "outdoor_size", "resize_short", "seed")}
    stamp = a.work / "data-spec.json"
    if a.reuse_data and stamp.exists() and json.loads(stamp.read_text()) == spec:
        return pack_dir, {}
    shutil.rmtree(data, ignore_errors=True)
    shutil.rmtree(pack_dir, ignore_errors=True)
    layouts = [("indoor", "7scenes", a.indoor_size)]
    if a.outdoor:
        layouts.append(("outdoor", "cambridge", a.outdoor_size))
    t0 = time.perf_counter()
    roots = [write_dataset(data / name, layout=layout, scenes=a.scenes,
                           train_seqs=a.train_seqs, test_seqs=1, frames=a.frames,
                           size=_size(size), seed=a.seed)
             for name, layout, size in layouts]
    t1 = time.perf_counter()
    pack(pack_dir, [str(r) for r in roots], PackOptions(resize_short=a.resize_short))
    t2 = time.perf_counter()
    stamp.write_text(json.dumps(spec))
    return pack_dir, {"synth_s": t1 - t0, "pack_s": t2 - t1}


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    from msapr.config.run import resolve
    from msapr.config.structured import parse_overrides
    from msapr.evaluate.runner import EvalOptions, evaluate
    from msapr.train.loop import train

    a.work.mkdir(parents=True, exist_ok=True)
    pack_dir, timings = make_data(a)
    sets = list(a.sets) + ([f"train.steps={a.steps}"] if a.steps else [])
    sets.append(f"augment.resize_short={a.resize_short}")
    cfg = resolve("tiny", overrides=parse_overrides(sets))
    run = a.work / "run"
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.perf_counter()
    last = train(cfg, [pack_dir], run)
    timings["train_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = evaluate(last, [pack_dir], a.work / "report",
                      EvalOptions(make_plots=False, timing_images=0))
    timings["eval_s"] = time.perf_counter() - t0

    rows, ok = [], True
    print(f"\n{'scene':<24} {'pos m':>7} {'base':>7} {'ratio':>6} {'ori deg':>8} {'base':>7} "
          f"{'ratio':>6} {'scene':>6}")
    for s in report["scenes"]:
        pr = s["median_position_m"] / s["baseline_median_position_m"]
        orr = s["median_orientation_deg"] / s["baseline_median_orientation_deg"]
        passed = (pr <= POSITION_TARGET and orr <= ORIENTATION_TARGET
                  and s["scene_accuracy"] > SCENE_TARGET)
        ok &= passed
        name = f"{s['dataset']}/{s['scene']}"
        print(f"{name:<24} {s['median_position_m']:7.3f} {s['baseline_median_position_m']:7.3f} "
              f"{pr:6.2f} {s['median_orientation_deg']:8.2f} "
              f"{s['baseline_median_orientation_deg']:7.2f} {orr:6.2f} "
              f"{s['scene_accuracy']:6.3f} {'ok' if passed else 'MISS'}")
        rows.append({"scene": name, "median_position_m": s["median_position_m"],
                     "baseline_median_position_m": s["baseline_median_position_m"],
                     "position_ratio": pr, "median_orientation_deg": s["median_orientation_deg"],
                     "baseline_median_orientation_deg": s["baseline_median_orientation_deg"],
                     "orientation_ratio": orr, "scene_accuracy": s["scene_accuracy"],
                     "passed": passed})
    print(f"targets: position <= {POSITION_TARGET}x, orientation <= {ORIENTATION_TARGET}x the "
          f"baseline's, scene accuracy > {SCENE_TARGET}")
    print("timings: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items())
          + f"; steps {cfg.train.steps}, batch {cfg.train.batch_size}")
    if a.json:
        a.json.write_text(json.dumps({"scenes": rows, "timings": timings, "passed": ok,
                                      "args": {k: str(v) for k, v in vars(a).items()}},
                                     indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
