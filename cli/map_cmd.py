"""`msapr map`: walks of photos or videos -> posed, metric, split scenes that `pack` reads."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import typer


class CameraModel(StrEnum):
    simple_pinhole = "SIMPLE_PINHOLE"
    pinhole = "PINHOLE"
    simple_radial = "SIMPLE_RADIAL"
    radial = "RADIAL"
    opencv = "OPENCV"


class Mapper(StrEnum):
    incremental = "incremental"
    global_ = "global"


class Units(StrEnum):
    sfm = "sfm"


def _fmt(v: float, unit: str) -> str:
    return f"{v:.2f}" if unit == "m" else f"{v:.3g}"


def _others(summary: dict) -> str:
    """The models beside the largest: merged ones by their frames, then the ones left out."""
    merged = [f"{m['frames']} merged" for m in summary.get("merged_models", [])]
    return ", ".join([*merged, *map(str, summary["other_models"])]) or "-"


def _print_summary(result, console) -> None:
    from msapr.console import print_table

    rows = []
    for sc in result.scenes:
        s = sc.summary
        rows.append([sc.name, f"{s['registered']}/{s['frames']}", str(len(s["walks"])),
                     f"{s['reprojection_error_px']:.2f}", f"{s['track_length']:.1f}",
                     str(s["points"]), s["scale_source"],
                     _others(s)])
    print_table("mapped scenes", ["scene", "registered", "walks", "reproj. px", "track",
                                  "points", "scale", "other models"], rows, "lrrrrrll",
                console=console)
    cov = []
    for sc in result.scenes:
        unit = sc.summary["units"]
        u = " m" if unit == "m" else " SfM"
        for c in sc.coverage:
            cov.append([sc.name, c.seq, str(c.frames),
                        f"{_fmt(c.median_m, unit)}{u}", f"{_fmt(c.p90_m, unit)}{u}",
                        f"{_fmt(c.max_m, unit)}{u}", f"{c.median_deg:.1f}°",
                        f"{c.p90_deg:.1f}°", f"{c.max_deg:.1f}°"])
    if cov:
        print_table("test walks: distance and angle to the nearest training pose",
                    ["scene", "test walk", "frames", "median", "p90", "max", "median", "p90",
                     "max"], cov, "llrrrrrrr", console=console)


def command(
    capture: Path = typer.Argument(..., help="A scene folder (one sub-folder of photos or one "
                                   "video per walk) or a folder of such scene folders."),
    out: Path = typer.Option(..., "--out", help="Folder for the mapped scenes (one COLMAP "
                             "model per scene, msapr-map.json) and COLMAP's work files "
                             "(work/: features and matches, reused by a rerun)."),
    scene: list[str] = typer.Option([], "--scene", help="Map only this scene (repeatable)."),
    test_walk: list[str] = typer.Option(
        [], "--test-walk", help="This walk is the test split (repeatable); the others train. "
        "Choose a walk that the training walks cross."),
    test_every: int = typer.Option(0, help="Walks N, 2N, ... (by name) are test."),
    test_frames_every: int = typer.Option(
        0, help="Every K-th frame of every walk is test: refused without --allow-interleaved "
        "(neighbouring frames leak)."),
    allow_interleaved: bool = typer.Option(
        False, "--allow-interleaved", help="Accept --test-frames-every."),
    scale_from: Path = typer.Option(
        None, metavar="FILE", help="CSV image_a,image_b,distance_m: known distances in metres "
        "between camera centres (frames named walk-01/000012.png; a 'scene' column for a "
        "capture of several scenes)."),
    align_to: Path = typer.Option(
        None, metavar="FILE", help="Known camera positions of some frames in metres (CSV or "
        "Parquet, columns image,x,y,z; scene too for several scenes): a robust similarity fit."),
    merge: bool = typer.Option(
        False, "--merge", help="With --align-to: models that matching could not join are "
        "placed by their known positions (3 or more each) and kept with the largest."),
    align_max_error: float = typer.Option(
        0.5, metavar="M", help="With --align-to: a known position further than this from the "
        "fit is an outlier (metres)."),
    units: Units = typer.Option(None, help="sfm: no scale; reports say 'SfM units'."),
    fps: float = typer.Option(2.0, help="Videos: frames kept per second of video (the "
                              "sharpest of each window)."),
    every: int = typer.Option(0, help="Videos: keep the sharpest of every K frames instead of "
                              "--fps."),
    max_size: int = typer.Option(1024, metavar="PX", help="Long side of the frames mapped "
                                 "and written (0: as captured)."),
    camera_model: CameraModel = typer.Option(CameraModel.simple_radial, help="COLMAP camera "
                                             "model; intrinsics are refined."),
    single_camera: bool = typer.Option(
        False, "--single-camera", help="One camera for every walk (the same device and zoom); "
        "default: one per walk."),
    mapper: Mapper = typer.Option(Mapper.incremental, help="COLMAP's incremental mapper or "
                                  "GLOMAP's global one."),
    overlap: int = typer.Option(10, help="Each frame is matched with this many next frames "
                                "of its walk."),
    cross_pairs: int = typer.Option(
        3000, help="The most frame pairs matched across walks (all pairs below it; above, "
        "every walk subsampled evenly; 0: none)."),
    vocab_tree: Path = typer.Option(
        None, metavar="FILE", help="A COLMAP vocabulary tree file: add retrieval pairs "
        "(not shipped: COLMAP's site has them)."),
    max_features: int = typer.Option(8192, help="SIFT features per frame at most."),
    threads: int = typer.Option(0, help="CPU threads for COLMAP (0: every usable CPU)."),
    seed: int = typer.Option(0, help="COLMAP's random seed."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only the result."),
) -> None:
    """Map walks (folders of photos, or videos) into posed, metric scenes with structure
    from motion (pycolmap): SIFT, matching along and across walks, mapping, bundle
    adjustment, metric scale and gravity's up, undistortion. `msapr pack OUT` reads the
    result as one dataset (sequence = walk, the test split chosen here). Ends with the
    coverage of each test walk by the training walks, and OUT/coverage.png (top view)."""
    import time

    from msapr.console import make_console
    from msapr.mapping.frames import FrameSampling
    from msapr.mapping.plot import top_view
    from msapr.mapping.run import MapOptions, ScaleChoice, map_capture
    from msapr.mapping.sfm import SfmSettings
    from msapr.mapping.split import SplitRule

    t0 = time.perf_counter()
    options = MapOptions(
        split=SplitRule(tuple(test_walk), test_every, test_frames_every, allow_interleaved),
        scale=ScaleChoice(scale_from, align_to, units.value if units else None,
                          align_max_error),
        sampling=FrameSampling(max_size, fps, every),
        sfm=SfmSettings(camera_model.value, single_camera, mapper.value, overlap, cross_pairs,
                        vocab_tree, max_features, threads, seed),
        scenes=tuple(scene), merge=merge)
    err = make_console(stderr=True)
    result = map_capture(capture, out, options,
                         log=(lambda _m: None) if quiet else (lambda m: err.print(m)))
    plot = top_view(result.scenes, out / "coverage.png")
    _print_summary(result, make_console())
    seconds = time.perf_counter() - t0
    frames = sum(s.summary["registered"] for s in result.scenes)
    typer.echo(f"mapped {frames} frames of {len(result.scenes)} scene(s) into {out} in "
               f"{seconds:.0f} s; top view: {plot}; next: msapr pack {out} --out PACK")
