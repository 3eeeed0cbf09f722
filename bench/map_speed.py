"""`msapr map` on a rendered capture: time per phase and accuracy against the true poses,
with plain exhaustive matching of the same frames as the baseline measured in the same run.

The capture: ``--scenes`` rooms of ``msapr synth --layout capture`` (3 training walks and 1
test walk of ``--frames`` frames each, ``--size``; ``--video`` writes each walk as an mp4,
so the frames are sampled from video). Measured:

* ``align``: `msapr map --align-to truth.csv` (every frame's true position known): seconds
  per phase (frames, features, matching, mapping, undistortion), frames registered, camera
  centre error (median, and as a fraction of the scene's extent) and rotation error after a
  least-squares similarity onto the truth;
* ``scale_from``: the same output mapped again with ``--scale-from`` one known distance
  (its features and matches reused, as a rerun does): the relative error of the distances
  between 200 random frame pairs more than half a metre apart;
* ``exhaustive``: the baseline, the same features matched exhaustively (every pair, what a
  user running COLMAP by hand on a small capture does) and mapped with the same mapper;
  ``matching_mapping_vs_exhaustive``: msapr's matching plus mapping seconds over it.

The last line of ``--json`` output is one JSON object. Compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _options(scale: dict, threads: int, every: int = 0):
    from msapr.mapping.frames import FrameSampling
    from msapr.mapping.run import MapOptions, ScaleChoice
    from msapr.mapping.sfm import SfmSettings
    from msapr.mapping.split import SplitRule

    return MapOptions(split=SplitRule(test_walks=("walk-04",)), scale=ScaleChoice(**scale),
                      sfm=SfmSettings(threads=threads), sampling=FrameSampling(every=every))


def _distance_errors(out: Path, truth: dict, scene: str, rng) -> dict:
    from msapr.mapping.truth import mapped_poses

    poses = mapped_poses(out / scene)
    names = sorted(k for k in poses if (scene, k) in truth)
    errors = []
    while len(errors) < 200:
        a, b = rng.choice(len(names), 2, replace=False)
        want = np.linalg.norm(truth[(scene, names[a])][0] - truth[(scene, names[b])][0])
        if want < 0.5:
            continue
        got = np.linalg.norm(poses[names[a]][0] - poses[names[b]][0])
        errors.append(abs(got / want - 1))
    return {"median": float(np.median(errors)), "p90": float(np.percentile(errors, 90))}


def _exhaustive(work: Path, threads: int) -> dict:
    """Match every pair of the work folder's frames (features copied from msapr's run) and
    map them: seconds and frames registered."""
    import pycolmap

    base = work.parent / "exhaustive"
    shutil.rmtree(base, ignore_errors=True)
    base.mkdir()
    db = base / "database.db"
    shutil.copy(work / "database.db", db)
    database = pycolmap.Database.open(db)
    database.clear_matches()
    database.clear_two_view_geometries()
    database.close()
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = threads
    t = time.perf_counter()
    pycolmap.match_exhaustive(db, matching_options=options, device=pycolmap.Device.cpu)
    matching = time.perf_counter() - t
    mapping_options = pycolmap.IncrementalPipelineOptions()
    mapping_options.num_threads = threads
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(db, work / "images", base / "models",
                                          options=mapping_options)
    mapping = time.perf_counter() - t
    best = max((m.num_reg_images() for m in models.values()), default=0)
    return {"matching_s": matching, "mapping_s": mapping, "registered": best}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=1)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--video", action="store_true")
    ap.add_argument("--every", type=int, default=0, help="with --video: the sharpest of every "
                    "K frames (1: every frame); 0: msapr map's default --fps")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="Work here and keep the files.")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import pycolmap
    from msapr.mapping.align import frame_key
    from msapr.mapping.run import map_capture
    from msapr.mapping.sfm import SfmSettings
    from msapr.mapping.truth import compare_with_truth, read_truth
    from msapr.synth import write_dataset

    threads = SfmSettings(threads=args.threads).num_threads()
    width, height = (int(v) for v in args.size.lower().split("x"))
    root = args.keep or Path(tempfile.mkdtemp(prefix="map-bench-"))
    capture = root / "capture"
    t = time.perf_counter()
    if not capture.exists():
        write_dataset(capture, layout="capture", scenes=args.scenes, train_seqs=3, test_seqs=1,
                      frames=args.frames, size=(width, height), video=args.video)
    render_s = time.perf_counter() - t
    truth = read_truth(capture / "truth.csv")
    rng = np.random.default_rng(0)
    result = {"machine": f"{platform.processor() or platform.machine()}, {threads} threads",
              "pycolmap": pycolmap.__version__, "frames_per_walk": args.frames,
              "size": args.size, "video": args.video, "every": args.every,
              "render_s": render_s, "scenes": {}}
    for scene in sorted(p.name for p in capture.iterdir() if p.is_dir()):
        out = root / f"map-{scene}"
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        mapped = map_capture(capture / scene, out,
                             _options({"align_to": capture / "truth.csv"}, threads, args.every),
                             log=lambda m: None)
        align_s = time.perf_counter() - t
        sm = mapped.scenes[0]
        errors = compare_with_truth(out, capture / "truth.csv")[scene]
        # A pair of mapped frames (a video's sampling keeps only some of its frames).
        names = sorted(k for k in map(frame_key, sm.summary["splits"]) if (scene, k) in truth)
        a, b = names[0], names[len(names) // 2 - 1]
        known = root / f"distance-{scene}.csv"
        metres = np.linalg.norm(truth[(scene, a)][0] - truth[(scene, b)][0])
        known.write_text(f"image_a,image_b,distance_m\n{a},{b},{metres:.4f}\n")
        t = time.perf_counter()
        rescaled = map_capture(capture / scene, out,
                               _options({"scale_from": known}, threads, args.every),
                               log=lambda m: None)
        scale_s = time.perf_counter() - t
        base = _exhaustive(out / "work" / scene, threads)
        ours = sm.seconds["matching"] + sm.seconds["mapping"]
        result["scenes"][scene] = {
            "align": {"seconds": align_s, "phases_s": sm.seconds,
                      "registered": sm.summary["registered"], "frames": sm.summary["frames"],
                      "pairs": sm.summary["matching"]["pairs"], "truth": errors},
            "scale_from": {"seconds": scale_s, "phases_s": rescaled.scenes[0].seconds,
                           "distance_error": _distance_errors(out, truth, scene, rng)},
            "exhaustive": base,
            "matching_mapping_vs_exhaustive": ours / (base["matching_s"] + base["mapping_s"]),
        }
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)
    for scene, r in result["scenes"].items():
        al, sf, ex = r["align"], r["scale_from"], r["exhaustive"]
        tr = al["truth"]
        print(f"{scene}: {al['registered']}/{al['frames']} frames registered "
              f"({tr['frames']} rendered) in {al['seconds']:.0f} s "
              f"({', '.join(f'{k} {v:.0f} s' for k, v in al['phases_s'].items())}); centre "
              f"error {1000 * tr['centre_error_median_m']:.1f} mm = "
              f"{100 * tr['centre_error_median_of_extent']:.2f}% of {tr['extent_m']:.2f} m, "
              f"rotation {tr['rotation_error_median_deg']:.2f} deg (max "
              f"{tr['rotation_error_max_deg']:.2f})")
        print(f"  one known distance: rerun {sf['seconds']:.0f} s, distances off by "
              f"{100 * sf['distance_error']['median']:.2f}% (p90 "
              f"{100 * sf['distance_error']['p90']:.2f}%)")
        print(f"  exhaustive baseline: {ex['registered']} registered, matching "
              f"{ex['matching_s']:.0f} s + mapping {ex['mapping_s']:.0f} s; msapr's "
              f"{al['pairs']} pairs: x{r['matching_mapping_vs_exhaustive']:.2f} of its time")
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
