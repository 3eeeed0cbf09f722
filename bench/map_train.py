"""`msapr map` -> `msapr pack` -> `msapr train --preset tiny` -> `msapr eval`, against the
same frames packed with their rendered true poses: does training on a map lose accuracy?

The capture: one room of ``msapr synth --layout capture`` (3 training walks and 1 test walk,
``walk-04``, of ``--frames`` frames each, ``--size``; ``--video`` writes each walk as an mp4,
every video frame kept by the map). Two packs of the same frames (``--resize-short``, the
`tiny` preset's by default):

* ``mapped``: the capture mapped with `msapr map --scale-from` one known distance (the true
  one between the first frame and the one half-way through the sorted names, as
  bench/map_speed.py chooses it) and the map output packed
  (format ``map``: the undistorted pinhole images, poses in the map's metric, gravity-up
  frame);
* ``truth``: the frames the map registered, their images as the map read them (the rendered
  photos, or the map's decoded video frames) with the renderer's poses, packed from a table
  (format ``table``: centre, camera-to-world ``wxyz``, the renderer's field of view).

Each pack trains `tiny` with the same seed and ``--steps`` (the decay kept at 70% of them,
as the preset places it), and its run's ``best.pt`` is evaluated on the test walk. Measured
per scene: the median position and orientation errors over the mean-pose baseline's
(`msapr eval`'s), for each pack, and the relative difference of the mapped-pose ratio from
the true-pose one (``mapped / truth - 1``), within ``--tolerance`` or not.

The last line of ``--json`` output is one JSON object. Timings are wall-clock on this
machine and depend on its load.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PRESET_STEPS = 3000  # the tiny preset's train.steps, whose decay sits at 70%
DECAY_AT = 0.7


def _msapr() -> list[str]:
    exe = Path(sys.executable).with_name("msapr")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "msapr.cli"]


def _distance_file(capture: Path, scene: str, out: Path) -> None:
    """One known distance, as bench/map_speed.py chooses it: the first frame and the one
    half-way through the sorted names."""
    from msapr.mapping.truth import read_truth

    truth = read_truth(capture / "truth.csv")
    names = sorted(k for (s, k) in truth if s == scene)
    a, b = names[0], names[2 * len(names) // 4 - 1]
    metres = np.linalg.norm(truth[(scene, a)][0] - truth[(scene, b)][0])
    out.write_text(f"image_a,image_b,distance_m\n{a},{b},{metres:.4f}\n")


def _map(capture: Path, out: Path, scene: str, known: Path, video: bool) -> dict:
    from msapr.mapping.frames import FrameSampling
    from msapr.mapping.run import MapOptions, ScaleChoice, map_capture
    from msapr.mapping.split import SplitRule

    sampling = FrameSampling(every=1) if video else FrameSampling()
    options = MapOptions(split=SplitRule(test_walks=("walk-04",)),
                         scale=ScaleChoice(scale_from=known), sampling=sampling)
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    result = map_capture(capture / scene, out, options, log=lambda m: None)
    summary = result.scenes[0].summary
    return {"seconds": time.perf_counter() - t, "registered": summary["registered"],
            "frames": summary["frames"]}


def _truth_table(root: Path, capture: Path, mapped: Path, scene: str, video: bool,
                 size: tuple[int, int]) -> Path:
    """A table of the frames the map registered, with their true poses; image paths
    relative to ``root``."""
    from msapr.mapping.align import frame_key
    from msapr.pipeline.sources.mapped import read_map_file
    from msapr.synth.render import Camera

    splits = read_map_file(mapped)["scenes"][scene]["splits"]
    registered = {frame_key(n): n for n in splits}
    cam = Camera.for_size(*size)
    hfov = math.degrees(2 * math.atan(cam.width / (2 * cam.fx)))
    images = (mapped / "work" / scene / "images") if video else (capture / scene)
    table = root / "truth-table.csv"
    with open(capture / "truth.csv", newline="") as f, open(table, "w", newline="") as g:
        writer = csv.writer(g, lineterminator="\n")
        writer.writerow(["image", "scene", "seq", "split", "x", "y", "z",
                         "qw", "qx", "qy", "qz", "hfov"])
        for row in csv.DictReader(f):
            name = registered.get(frame_key(row["image"]))
            if row["scene"] != scene or name is None:
                continue
            image = (images / name).relative_to(root).as_posix()
            writer.writerow([image, scene, name.split("/", 1)[0], row["split"],
                             *(row[k] for k in ("x", "y", "z", "qw", "qx", "qy", "qz")),
                             f"{hfov:.6f}"])
    return table


def _pack(out: Path, source: Path, name: str, resize_short: int, root: Path | None) -> dict:
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.pipeline.sources.options import SourceOptions

    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    report = pack(out, [str(source)], PackOptions(resize_short=resize_short),
                  SourceOptions(name=name, root=root))
    ds = report.datasets[0]
    return {"seconds": time.perf_counter() - t, "format": ds.format, "samples": ds.samples}


def _train_eval(pack: Path, run: Path, report: Path, steps: int, seed: int) -> dict:
    cmd = [*_msapr(), "train", "--data", str(pack), "--out", str(run), "--preset", "tiny",
           "--seed", str(seed), "--quiet"]
    if steps != PRESET_STEPS:
        cmd += ["--steps", str(steps), "--set", f"train.lr_step={round(DECAY_AT * steps)}"]
    shutil.rmtree(run, ignore_errors=True)
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    train_s = time.perf_counter() - t
    checkpoint = run / "best.pt" if (run / "best.pt").exists() else run / "last.pt"
    shutil.rmtree(report, ignore_errors=True)
    t = time.perf_counter()
    subprocess.run([*_msapr(), "eval", str(checkpoint), "--data", str(pack), "--out",
                    str(report), "--quiet", "--no-plots", "--timing-images", "0"], check=True,
                   stdout=subprocess.DEVNULL)
    eval_s = time.perf_counter() - t
    scenes = {}
    for s in json.loads((report / "report.json").read_text())["scenes"]:
        scenes[s["scene"]] = {
            "median_position_m": s["median_position_m"],
            "median_orientation_deg": s["median_orientation_deg"],
            "baseline_median_position_m": s["baseline_median_position_m"],
            "baseline_median_orientation_deg": s["baseline_median_orientation_deg"],
            "position_ratio": s["median_position_m"] / s["baseline_median_position_m"],
            "orientation_ratio": (s["median_orientation_deg"]
                                  / s["baseline_median_orientation_deg"]),
        }
    return {"checkpoint": checkpoint.name, "train_s": train_s, "eval_s": eval_s,
            "scenes": scenes}


def _compare(mapped: dict, truth: dict, tolerance: float) -> dict:
    out = {}
    for scene in sorted(set(mapped) & set(truth)):
        m, t = mapped[scene], truth[scene]
        out[scene] = {}
        for k in ("position", "orientation"):
            diff = m[f"{k}_ratio"] / t[f"{k}_ratio"] - 1
            out[scene][k] = {"mapped": m[f"{k}_ratio"], "truth": t[f"{k}_ratio"],
                             "relative_difference": diff, "within": abs(diff) <= tolerance}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--video", action="store_true")
    ap.add_argument("--steps", type=int, default=1500,
                    help=f"tiny's train.steps (the preset's own: {PRESET_STEPS})")
    ap.add_argument("--seed", type=int, default=0, help="training seed of both runs")
    ap.add_argument("--resize-short", type=int, default=None,
                    help="msapr pack --resize-short (default: tiny's augment.resize_short)")
    ap.add_argument("--tolerance", type=float, default=0.10)
    ap.add_argument("--keep", type=Path, default=None, help="Work here and keep the files.")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import pycolmap
    from msapr.config.run import resolve
    from msapr.synth import write_dataset

    resize = args.resize_short or resolve("tiny").augment.resize_short
    width, height = (int(v) for v in args.size.lower().split("x"))
    root = (args.keep or Path(tempfile.mkdtemp(prefix="map-train-"))).resolve()
    root.mkdir(parents=True, exist_ok=True)
    capture, mapped = root / "capture", root / "map"
    t = time.perf_counter()
    if not capture.exists():
        write_dataset(capture, layout="capture", scenes=1, train_seqs=3, test_seqs=1,
                      frames=args.frames, size=(width, height), video=args.video)
    render_s = time.perf_counter() - t
    scene = sorted(p.name for p in capture.iterdir() if p.is_dir())[0]
    known = root / "distance.csv"
    _distance_file(capture, scene, known)
    result = {"machine": platform.processor() or platform.machine(),
              "pycolmap": pycolmap.__version__, "frames_per_walk": args.frames,
              "size": args.size, "video": args.video, "steps": args.steps, "seed": args.seed,
              "resize_short": resize, "tolerance": args.tolerance, "render_s": render_s}
    result["map"] = _map(capture, mapped, scene, known, args.video)
    table = _truth_table(root, capture, mapped, scene, args.video, (width, height))
    result["pack"] = {
        "mapped": _pack(root / "pack-mapped", mapped, "mapped", resize, None),
        "truth": _pack(root / "pack-truth", table, "truth", resize, root),
    }
    runs = {name: _train_eval(root / f"pack-{name}", root / f"run-{name}",
                              root / f"report-{name}", args.steps, args.seed)
            for name in ("mapped", "truth")}
    result["runs"] = runs
    result["scenes"] = _compare(runs["mapped"]["scenes"], runs["truth"]["scenes"],
                                args.tolerance)
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)

    m = result["map"]
    print(f"map: {m['registered']}/{m['frames']} registered in {m['seconds']:.0f} s; packs: "
          + ", ".join(f"{k} {v['samples']} ({v['seconds']:.0f} s)"
                      for k, v in result["pack"].items()))
    for name, r in runs.items():
        print(f"{name}: train {r['train_s']:.0f} s ({args.steps} steps), eval "
              f"{r['eval_s']:.0f} s, {r['checkpoint']}")
    for scene_name, r in result["scenes"].items():
        print(f"{scene_name}: ratio to the mean-pose baseline, mapped / true poses:")
        for k, v in r.items():
            print(f"  {k:<11} {v['mapped']:.3f} / {v['truth']:.3f}: "
                  f"{100 * v['relative_difference']:+.1f}% "
                  f"({'within' if v['within'] else 'OUTSIDE'} {100 * args.tolerance:.0f}%)")
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
