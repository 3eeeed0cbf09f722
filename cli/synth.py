"""`msapr synth`: render a multi-scene dataset with exact poses, in a real dataset's layout."""

from __future__ import annotations

import re
import time
from enum import StrEnum
from pathlib import Path

import typer
from msapr.config.errors import MsaprError


class Layout(StrEnum):
    sevenscenes = "7scenes"
    cambridge = "cambridge"


def parse_size(text: str) -> tuple[int, int]:
    """``"160x120"`` -> (160, 120); anything else is an error naming ``--size``."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if m is None:
        raise MsaprError(f"--size {text!r}: give WIDTHxHEIGHT in pixels, e.g. 160x120")
    return int(m.group(1)), int(m.group(2))


def command(
    out: Path = typer.Argument(
        ..., help="Dataset root to create (must not exist, or be empty); scene folders go inside."
    ),
    layout: Layout = typer.Option(
        Layout.sevenscenes,
        help="7scenes: indoor rooms as seq-XX/frame-NNNNNN.color.png + .pose.txt with "
        "TrainSplit.txt/TestSplit.txt; cambridge: outdoor plazas as seqN/frameNNNNN.png "
        "with dataset_train.txt/dataset_test.txt.",
    ),
    scenes: int = typer.Option(3, help="Number of distinct scenes (1-100)."),
    train_seqs: int = typer.Option(2, help="Training sequences per scene."),
    test_seqs: int = typer.Option(1, help="Test sequences per scene (numbered after training)."),
    frames: int = typer.Option(50, help="Frames per sequence."),
    size: str = typer.Option("160x120", help="Image size WIDTHxHEIGHT in pixels."),
    seed: int = typer.Option(0, help="Same seed, same bytes; different seeds, different worlds."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress; only the result."),
) -> None:
    """Render N distinct textured scenes along smooth camera paths, in 7Scenes or Cambridge
    layout, with the exact pose of every frame. No download; same seed, same files."""
    from msapr.synth import write_dataset

    width, height = parse_size(size)
    t0 = time.perf_counter()
    root = write_dataset(
        out,
        layout=layout.value,
        scenes=scenes,
        train_seqs=train_seqs,
        test_seqs=test_seqs,
        frames=frames,
        size=(width, height),
        seed=seed,
        progress=not quiet,
    )
    n = scenes * (train_seqs + test_seqs) * frames
    typer.echo(
        f"wrote {n} images ({scenes} scenes x {train_seqs}+{test_seqs} sequences x {frames} "
        f"frames, {width}x{height}) to {root} in {time.perf_counter() - t0:.1f} s"
    )
