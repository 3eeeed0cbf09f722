"""Does `tiny` hold on real camera motion and on scenes its recipe was not tuned on?

Renders five scenes (three indoor, two outdoor) with ``msapr synth``, packs them into one
pack, trains one ``tiny`` model on all five, evaluates the test split and prints each scene's
median errors as ratios to the mean-pose baseline's, its scene accuracy and where its
misclassified images went. Scene sets (``--scenes``):

* ``tuning``: the real trajectories of the reference implementation's label CSVs (``--labels``,
  the folder of its ``abs_7scenes_pose.csv_*`` and ``abs_cambridge_pose_sorted.csv_*`` files;
  their datasets' licences are not ours, so they are never stored here): 7Scenes chess,
  fire, heads (every 10th pose; 400, 200, 100 training frames) and Cambridge KingsCollege
  (every 3rd, 407) and ShopFacade (every pose, 231), with their real test sequences.
  Targets: position <= 0.5x, orientation <= 0.4x the baseline's, scene accuracy >= 95%.
* ``judged``: scenes the recipe was never tuned on: msapr's own camera paths with another
  seed, other image sizes, 4 training + 1 test sequences of 50 frames per scene, and two
  look-alike courtyards (``--look-alike``: one hue for both). Targets: position <= 0.5x,
  orientation <= 0.25x, scene accuracy >= 95%.
* ``judged-real``: the other real trajectories (7Scenes office, pumpkin, stairs at 50
  frames per sequence; Cambridge OldHospital, StMarysChurch), another seed and look-alike
  courtyards; the ``tuning`` targets.

    python bench/real_motion.py --labels /tmp/refcsv --work /tmp/rm
    python bench/real_motion.py --scenes judged --work /tmp/rm-judged --set data.mixing=uniform

The pack holds the images at the recipe's ``augment.resize_short`` (``tiny``'s 96, or what
``--set augment.resize_short=N`` says, with ``augment.crop`` at most that), so ``--set``
can also try another input size.

Column ``nearest``: the position/orientation ratios of the training view nearest each test
image's pose (:func:`nearest_view`), how far the test walk leaves the training coverage.
Column ``alike``: the same for the training image most alike in pixels
(:func:`look_alike_view`). Column ``nll``: the mean negative log-probability of the true scene
(:func:`scene_nll`), the scene classifier's measure that moves with every image. Under each
table a line of what the scene probabilities are worth (:func:`confidence`): the expected
calibration error, and the accuracy of the images answered at the threshold that keeps 90%.

Exit status 0 when every scene meets its targets, 1 otherwise; ``--json FILE`` writes the
numbers. Wall times depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

# scene set -> (targets, [(dataset, layout, size, seed, look_alike, source)]) where source is
# {"scene": every} for real trajectories (csv convention by layout) or a generated-path plan.
SETS = {
    "tuning": ((0.5, 0.4, 0.95), [
        ("indoor", "7scenes", "160x120", 0, False,
         {"trajectory": {"chess": 10, "fire": 10, "heads": 10}}),
        ("outdoor", "cambridge", "192x108", 1, False,
         {"trajectory": {"KingsCollege": 3, "ShopFacade": 1}}),
    ]),
    "judged": ((0.5, 0.25, 0.95), [
        ("indoor", "7scenes", "176x132", 5, False,
         {"paths": {"scenes": 3, "train_seqs": 4, "test_seqs": 1, "frames": 50}}),
        ("outdoor", "cambridge", "160x120", 6, True,
         {"paths": {"scenes": 2, "train_seqs": 4, "test_seqs": 1, "frames": 50}}),
    ]),
    "judged-real": ((0.5, 0.4, 0.95), [
        ("indoor", "7scenes", "176x132", 3, False,
         {"trajectory": {"office": 20, "pumpkin": 20, "stairs": 10}}),
        ("outdoor", "cambridge", "160x120", 4, True,
         {"trajectory": {"OldHospital": 4, "StMarysChurch": 6}}),
    ]),
}
CONVENTION = {"7scenes": "c2w", "cambridge": "w2c"}  # the reference's CSVs (docs/reference.md)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, required=True, help="folder for data, pack, run, report")
    p.add_argument("--scenes", choices=sorted(SETS), default="tuning", help="scene set")
    p.add_argument("--labels", type=Path, default=None,
                   help="folder of the reference's label CSVs (tuning, judged-real)")
    p.add_argument("--steps", type=int, default=None, help="train.steps (default: the preset)")
    p.add_argument("--set", dest="sets", action="append", default=[],
                   help="training override KEY=VALUE (repeatable)")
    p.add_argument("--checkpoint", choices=("last", "best"), default="last",
                   help="which checkpoint the targets judge (both are reported)")
    p.add_argument("--reuse-data", action="store_true",
                   help="keep WORK/data and WORK/pack from an earlier run of the same set")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    return p.parse_args(argv)


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def make_data(a: argparse.Namespace, resize_short: int) -> tuple[Path, dict[str, float]]:
    """Render and pack the scene set (the pack at the recipe's ``augment.resize_short``, so
    it holds what training reads), or reuse WORK's data made with the same spec."""
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.pipeline.sources import SourceOptions
    from msapr.synth import plan_trajectory, write_dataset, write_plan

    data, pack_dir = a.work / "data", a.work / "pack"
    spec = {"scenes": a.scenes, "sets": SETS[a.scenes][1], "resize_short": resize_short,
            "labels": str(a.labels)}
    stamp = a.work / "data-spec.json"
    if a.reuse_data and stamp.exists() and json.loads(stamp.read_text()) == json.loads(
            json.dumps(spec)):
        return pack_dir, {}
    shutil.rmtree(data, ignore_errors=True)
    shutil.rmtree(pack_dir, ignore_errors=True)
    t0 = time.perf_counter()
    roots = []
    for name, layout, size, seed, alike, source in SETS[a.scenes][1]:
        out = data / name
        if "paths" in source:
            write_dataset(out, layout=layout, size=_size(size), seed=seed, look_alike=alike,
                          **source["paths"])
        else:
            if a.labels is None:
                sys.exit(f"--scenes {a.scenes} renders real trajectories: pass --labels FOLDER "
                         "(the reference implementation's label CSVs)")
            steps = source["trajectory"]
            plan = plan_trajectory(
                f"csv:{a.labels}", layout=layout, every=steps, seed=seed, look_alike=alike,
                options=SourceOptions(convention=CONVENTION[layout], scenes=sorted(steps)))
            write_plan(out, plan, size=_size(size))
        roots.append(out)
    t1 = time.perf_counter()
    pack(pack_dir, [str(r) for r in roots], PackOptions(resize_short=resize_short))
    t2 = time.perf_counter()
    stamp.write_text(json.dumps(spec))
    return pack_dir, {"synth_s": t1 - t0, "pack_s": t2 - t1}


def nearest_view(pack_dir: Path) -> dict[str, tuple[float, float]]:
    """Per scene ("dataset/scene"), how far its test walk leaves the training coverage: the
    medians of the nearest training pose's errors (``msapr eval``'s oracle reference,
    :meth:`msapr.manifests.baseline.TrainingPoses.nearest`) as ratios to the mean-pose
    baseline's. A regressor that only recognised training views would score this; a target
    below it asks for interpolation or more."""
    import numpy as np
    from msapr.manifests.baseline import training_poses_from_packs
    from msapr.manifests.io import column_array, read_scenes, rows_of_scenes

    registry = read_scenes(pack_dir)
    scenes = sorted(zip(registry.column("dataset").to_pylist(),
                        registry.column("scene").to_pylist(), strict=True))
    training = training_poses_from_packs([pack_dir], scenes)
    out = {}
    for dataset, scene in scenes:
        rows = rows_of_scenes([pack_dir], [(dataset, scene)], "test")
        p, q = column_array(rows, "position"), column_array(rows, "orientation")
        if not len(p):
            continue
        train = training[(dataset, scene)]
        bp, bq = (np.median(e) for e in train.baseline().errors(p, q))
        near = train.nearest(p, q)
        out[f"{dataset}/{scene}"] = (float(np.median(near.position_error) / bp),
                                     float(np.median(near.orientation_error) / bq))
    return out


def look_alike_view(pack_dir: Path, side: int = 24) -> dict[str, tuple[float, float]]:
    """Per scene, what recognising images by their pixels gives (image retrieval, the
    baseline absolute pose regression is known to behave like): for each test image the
    training image of its scene most alike (the test recipe's centre crop, grey, ``side``
    x ``side``, zero mean, cosine similarity) and the medians of that image's position and
    orientation errors as ratios to the mean-pose baseline's."""
    import io

    import numpy as np
    from msapr.geometry.pose import orientation_error_deg, position_error
    from msapr.manifests.baseline import fit_baseline
    from msapr.manifests.io import column_array, read_scenes, rows_of_scenes
    from PIL import Image

    def pixels(rows) -> np.ndarray:
        out = []
        for shard, offset, size in zip(rows.column("shard").to_pylist(),
                                       rows.column("offset").to_pylist(),
                                       rows.column("size").to_pylist(), strict=True):
            with open(pack_dir / shard, "rb") as f:
                f.seek(offset)
                img = Image.open(io.BytesIO(f.read(size))).convert("L")
            w, h = img.size
            c = min(w, h) * 96 // 108  # tiny's centre crop of its stored images
            left, top = (w - c) // 2, (h - c) // 2
            img = img.crop((left, top, left + c, top + c)).resize((side, side), Image.BILINEAR)
            v = np.asarray(img, np.float64).ravel()
            v -= v.mean()
            out.append(v / (np.linalg.norm(v) + 1e-9))
        return np.stack(out)

    registry = read_scenes(pack_dir)
    out = {}
    for dataset, scene in sorted(zip(registry.column("dataset").to_pylist(),
                                     registry.column("scene").to_pylist(), strict=True)):
        train_rows = rows_of_scenes([pack_dir], [(dataset, scene)], "train")
        test_rows = rows_of_scenes([pack_dir], [(dataset, scene)], "test")
        if not test_rows.num_rows:
            continue
        tp, tq = column_array(train_rows, "position"), column_array(train_rows, "orientation")
        p, q = column_array(test_rows, "position"), column_array(test_rows, "orientation")
        bp, bq = (np.median(e) for e in fit_baseline(tp, tq).errors(p, q))
        j = (pixels(test_rows) @ pixels(train_rows).T).argmax(axis=1)
        out[f"{dataset}/{scene}"] = (float(np.median(position_error(p, tp[j])) / bp),
                                     float(np.median(orientation_error_deg(q, tq[j])) / bq))
    return out


def scene_nll(report_dir: Path) -> dict[str, float]:
    """Per scene, the mean negative log-probability the model gives each image's true scene
    (from ``predictions.parquet``): a measure of the classifier that moves with every image,
    where the accuracy of a scene with a few hard frames moves in whole images between
    seeds."""
    import numpy as np
    import pyarrow.parquet as pq
    from msapr.manifests.io import column_array

    t = pq.read_table(report_dir / "predictions.parquet")
    probs = column_array(t, "scene_probs").astype(np.float64)
    true = column_array(t, "scene_index").astype(np.int64)
    nll = -np.log(np.maximum(probs[np.arange(len(true)), true], 1e-12))
    names = np.array([f"{d}/{s}" for d, s in zip(column_array(t, "dataset"),
                                                 column_array(t, "scene"), strict=True)])
    return {n: float(nll[names == n].mean()) for n in sorted(set(names.tolist()))}


def scene_rows(report: dict, targets: tuple[float, float, float],
               nearest: dict[str, tuple[float, float]],
               alike: dict[str, tuple[float, float]],
               nll: dict[str, float] | None = None) -> list[dict]:
    pos_t, ori_t, acc_t = targets
    rows = []
    for s in report["scenes"]:
        pr = s["median_position_m"] / s["baseline_median_position_m"]
        orr = s["median_orientation_deg"] / s["baseline_median_orientation_deg"]
        rows.append({
            "scene": f"{s['dataset']}/{s['scene']}", "n_train": s["baseline_n_train"],
            "n_test": s["n"], "median_position_m": s["median_position_m"],
            "baseline_median_position_m": s["baseline_median_position_m"],
            "position_ratio": pr, "median_orientation_deg": s["median_orientation_deg"],
            "baseline_median_orientation_deg": s["baseline_median_orientation_deg"],
            "orientation_ratio": orr, "scene_accuracy": s["scene_accuracy"],
            "scene_nll": (nll or {}).get(f"{s['dataset']}/{s['scene']}"),
            "nearest_view_ratios": nearest.get(f"{s['dataset']}/{s['scene']}"),
            "look_alike_view_ratios": alike.get(f"{s['dataset']}/{s['scene']}"),
            "misclassified_as": {f"{m['dataset']}/{m['scene']}": m["n"]
                                 for m in s["misclassified_as"]},
            "shortlist_recall": s.get("shortlist_recall"),
            "passed": pr <= pos_t and orr <= ori_t and s["scene_accuracy"] >= acc_t})
    return rows


def confidence(report: dict) -> dict:
    """What the scene probabilities are worth (``msapr eval``'s calibration, at the
    checkpoint's temperature): the expected calibration error over all test images, and at
    the threshold that keeps at least 90% of them answered, the share answered and their
    accuracy."""
    cal = report["calibration"]
    kept = [p for p in cal["coverage_accuracy"] if p["coverage"] >= 0.9 - 1e-9]
    at90 = min(kept, key=lambda p: p["coverage"]) if kept else None
    return {"scene_temperature": report.get("scene_temperature"), "ece": cal["ece"],
            "coverage_90": at90}


def print_confidence(c: dict) -> None:
    at = c["coverage_90"]
    t = c["scene_temperature"]
    print(f"scene probabilities (temperature {'none' if t is None else f'{t:.3g}'}): "
          f"ECE {c['ece']:.3f}"
          + (f"; answering {100 * at['coverage']:.0f}% (p >= {at['min_scene_prob']:.3g}): "
             f"{100 * at['accuracy']:.1f}% right" if at else ""))


def print_rows(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(f"{'scene':<22} {'train':>5} {'test':>4} {'pos m':>7} {'base':>6} {'ratio':>5} "
          f"{'ori deg':>7} {'base':>6} {'ratio':>5} {'scene':>6} {'nll':>5} {'nearest':>9} "
          f"{'alike':>9}")
    for r in rows:
        went = ", ".join(f"{k.split('/')[1]} {v}" for k, v in r["misclassified_as"].items())
        nv = r["nearest_view_ratios"] or (float("nan"), float("nan"))
        lv = r["look_alike_view_ratios"] or (float("nan"), float("nan"))
        nll = float("nan") if r.get("scene_nll") is None else r["scene_nll"]
        print(f"{r['scene']:<22} {r['n_train']:5d} {r['n_test']:4d} "
              f"{r['median_position_m']:7.3f} {r['baseline_median_position_m']:6.2f} "
              f"{r['position_ratio']:5.2f} {r['median_orientation_deg']:7.2f} "
              f"{r['baseline_median_orientation_deg']:6.2f} {r['orientation_ratio']:5.2f} "
              f"{100 * r['scene_accuracy']:5.1f}% {nll:5.3f} "
              f"{nv[0]:4.2f}/{nv[1]:4.2f} "
              f"{lv[0]:4.2f}/{lv[1]:4.2f} "
              f"{'ok' if r['passed'] else 'MISS'}"
              + (f"  (wrong: {went})" if went else ""))
    hits = [r for r in rows if r.get("shortlist_recall") is not None]
    if hits:
        print("shortlist recall (true scene decoded): " + ", ".join(
            f"{r['scene'].split('/')[1]} {100 * r['shortlist_recall']:.1f}%" for r in hits))


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    from msapr.config.run import resolve
    from msapr.config.structured import parse_overrides
    from msapr.evaluate.runner import EvalOptions, evaluate
    from msapr.train.loop import train

    a.work.mkdir(parents=True, exist_ok=True)
    sets = list(a.sets) + ([f"train.steps={a.steps}"] if a.steps else [])
    cfg = resolve("tiny", overrides=parse_overrides(sets))
    pack_dir, timings = make_data(a, cfg.augment.resize_short)
    nearest, alike = nearest_view(pack_dir), look_alike_view(pack_dir)
    run = a.work / "run"
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.perf_counter()
    last = train(cfg, [pack_dir], run)
    timings["train_s"] = time.perf_counter() - t0
    targets = SETS[a.scenes][0]
    # the scenes the model knows (all five unless data.datasets or data.scenes chose fewer)
    trained = [f"{e['dataset']}/{e['scene']}"
               for e in json.loads((run / "config.json").read_text())["scenes"]]
    results = {}
    for name, ckpt in (("last", last), ("best", run / "best.pt")):
        if not ckpt.exists():
            continue
        out = a.work / f"report-{name}"
        report = evaluate(ckpt, [pack_dir], out, EvalOptions(
            make_plots=False, timing_images=0, scenes=trained))
        results[name] = {"step": report["checkpoint"]["step"],
                         "scenes": scene_rows(report, targets, nearest, alike, scene_nll(out)),
                         "confidence": confidence(report)}
        print_rows(f"{name}.pt (step {results[name]['step']})", results[name]["scenes"])
        print_confidence(results[name]["confidence"])
    judged = results[a.checkpoint]["scenes"]
    ok = all(r["passed"] for r in judged)
    print(f"\nscene set {a.scenes}; targets: position <= {targets[0]}x, orientation <= "
          f"{targets[1]}x the baseline's, scene accuracy >= {100 * targets[2]:.0f}% "
          f"({a.checkpoint}.pt): {'met' if ok else 'MISSED'}")
    print("timings: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items())
          + f"; steps {cfg.train.steps}, batch {cfg.train.batch_size}; overrides: "
          + (" ".join(sets) or "none"))
    if a.json:
        a.json.write_text(json.dumps({"scene_set": a.scenes, "targets": targets,
                                      "overrides": sets, "judged": a.checkpoint,
                                      "passed": ok, "timings": timings, **results}, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
