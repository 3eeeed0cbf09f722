"""`msapr synth`: render a multi-scene dataset with exact poses, in a real dataset's layout."""

from __future__ import annotations

import re
import time
from pathlib import Path

import typer
from msapr.cli.choices import Convention, Layout, Position, QuatOrder
from msapr.config.errors import MsaprError


def parse_size(text: str) -> tuple[int, int]:
    """``"160x120"`` -> (160, 120); anything else is an error naming ``--size``."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if m is None:
        raise MsaprError(f"--size {text!r}: give WIDTHxHEIGHT in pixels, e.g. 160x120")
    return int(m.group(1)), int(m.group(2))


DEFAULTS = {"scenes": 3, "train_seqs": 2, "test_seqs": 1, "frames": 50}


def command(
    out: Path = typer.Argument(
        ..., help="Dataset root to create (must not exist, or be empty); scene folders go inside."
    ),
    layout: Layout = typer.Option(
        Layout("7scenes"),
        help="7scenes: indoor rooms as seq-XX/frame-NNNNNN.color.png + .pose.txt with "
        "TrainSplit.txt/TestSplit.txt; cambridge: outdoor plazas as seqN/frameNNNNN.png "
        "with dataset_train.txt/dataset_test.txt; capture: rooms as a user's walks for "
        "msapr map, walk-NN/NNNNNN.png (or walk-NN.mp4 with --video) and no poses, the truth "
        "in OUT/truth.csv.",
    ),
    scenes: int = typer.Option(None, help="Number of distinct scenes (1-100). [default: 3]"),
    train_seqs: int = typer.Option(None, help="Training sequences per scene. [default: 2]"),
    test_seqs: int = typer.Option(
        None, help="Test sequences per scene (numbered after training). [default: 1]"),
    frames: int = typer.Option(None, help="Frames per sequence. [default: 50]"),
    size: str = typer.Option("160x120", help="Image size WIDTHxHEIGHT in pixels."),
    seed: int = typer.Option(0, help="Same seed, same bytes; different seeds, different worlds."),
    look_alike: bool = typer.Option(
        False, "--look-alike", help="All scenes take their colours from one hue: scenes that "
        "differ only in layout and texture detail, like the courtyards of one campus."),
    trajectory: str = typer.Option(
        None, metavar="FILE", help="Render along these camera poses instead of generated "
        "paths, keeping their scenes, splits, sequences, frame order and exact poses: a "
        "7Scenes or Cambridge scene or root (split and pose files; no images needed), the "
        "reference implementation's label CSVs, or a table of poses; FORMAT:PATH forces the "
        "format (as msapr pack reads it). The world is built around the cameras."),
    every: int = typer.Option(
        1, help="With --trajectory: every K-th pose of each sequence, from the first."),
    scene: list[str] = typer.Option(
        [], "--scene", help="With --trajectory: only this scene of the file (repeatable)."),
    convention: Convention = typer.Option(
        None, help="With --trajectory (csv, table): the quaternions are c2w (camera-to-world) "
        "or w2c. Required for csv."),
    position: Position = typer.Option(
        Position("centre"), help="With --trajectory (table): x,y,z are the camera centre, or the "
        "w2c translation t."),
    quat_order: QuatOrder = typer.Option(
        QuatOrder("wxyz"), help="With --trajectory (table): order of the quaternion columns."),
    video: bool = typer.Option(False, "--video", help="With --layout capture: each walk as an "
                               "H.264 mp4 (10 frames per second) instead of a folder."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress; only the result."),
) -> None:
    """Render N distinct textured scenes along smooth camera paths, in 7Scenes or Cambridge
    layout, with the exact pose of every frame; or, with --trajectory, along given camera
    poses. No download; same seed, same files."""
    from msapr.synth import write_dataset, write_plan

    width, height = parse_size(size)
    counts = {"scenes": scenes, "train_seqs": train_seqs, "test_seqs": test_seqs,
              "frames": frames}
    t0 = time.perf_counter()
    if trajectory is None:
        for name, value in (("--every", every != 1), ("--scene", bool(scene)),
                            ("--convention", convention is not None)):
            if value:
                raise MsaprError(f"{name} needs --trajectory FILE")
        counts = {k: DEFAULTS[k] if v is None else v for k, v in counts.items()}
        root = write_dataset(out, layout=layout.value, size=(width, height), seed=seed,
                             look_alike=look_alike, progress=not quiet, video=video, **counts)
        n = counts["scenes"] * (counts["train_seqs"] + counts["test_seqs"]) * counts["frames"]
        what = (f"{counts['scenes']} scenes x {counts['train_seqs']}+{counts['test_seqs']} "
                f"sequences x {counts['frames']} frames")
    else:
        from msapr.pipeline.sources import SourceOptions
        from msapr.synth.along_poses import plan_trajectory

        given = [k for k, v in counts.items() if v is not None]
        if given:
            flag = "--" + given[0].replace("_", "-")
            raise MsaprError(f"{flag}: not used with --trajectory (the file gives the scenes, "
                             "sequences and frames; --every K keeps every K-th pose)")
        options = SourceOptions(
            convention=None if convention is None else convention.value,
            position=position.value, quat_order=quat_order.value,
            scenes=[s for item in scene for s in item.split(",") if s])
        plan = plan_trajectory(trajectory, layout=layout.value, every=every, seed=seed,
                               look_alike=look_alike, options=options)
        for note in plan.notes:
            typer.echo(note)
        root = write_plan(out, plan, size=(width, height), progress=not quiet, video=video)
        n = plan.num_frames
        seqs = sum(len(sc.sequences) for sc in plan.scenes)
        k = len(plan.scenes)
        what = f"{k} scene{'s' * (k != 1)}, {seqs} sequences along {trajectory}"
    typer.echo(f"wrote {n} images ({what}, {width}x{height}) to {root} in "
               f"{time.perf_counter() - t0:.1f} s")
