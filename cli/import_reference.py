"""`msapr import-reference`: turn the reference implementation's released checkpoint into an
msapr checkpoint that `msapr eval` reads."""

from __future__ import annotations

from pathlib import Path

import typer
from msapr.cli.choices import Convention
from msapr.config.errors import MsaprError


def command(
    src: Path = typer.Argument(..., help="The reference's checkpoint file (a state dict)."),
    out: Path = typer.Option(..., "--out", help="msapr checkpoint to write (e.g. ms7.pt)."),
    dataset: str = typer.Option(
        ..., help="Dataset name the scenes belong to, as in your pack (e.g. 7scenes)."
    ),
    frame: Convention = typer.Option(
        ..., help="Rotation frame of the quaternions the checkpoint was trained on: c2w or w2c "
        "(the reference's Cambridge labels are w2c; its 7Scenes labels do not say)."
    ),
    scenes: list[str] = typer.Option(
        [], "--scene", help="Scene names in the reference's scene-index order (repeat). Default: "
        "the reference's own alphabetical order for 7scenes or cambridge."
    ),
    nhead: int = typer.Option(8, help="Attention heads (not stored in the file; the reference "
                              "ran 8)."),
) -> None:
    """Import an MS-Transformer checkpoint released with the reference implementation."""
    from msapr.model.reference_import import REFERENCE_SCENES, write_msapr_checkpoint

    names = list(scenes)
    if not names:
        key = "cambridge" if "cambridge" in dataset.lower() else dataset.lower()
        if key not in REFERENCE_SCENES:
            raise MsaprError(f"--dataset {dataset}: no default scene order is known; list the "
                             "scenes with --scene in the reference's scene-index order")
        names = REFERENCE_SCENES[key]
    preset = "reference-cambridge" if "cambridge" in dataset.lower() else "reference-7scenes"
    path = write_msapr_checkpoint(src, out, [{"dataset": dataset, "scene": s} for s in names],
                                  frame.value, nhead=nhead, preset=preset)
    typer.echo(f"wrote {path}: {len(names)} scenes of {dataset} ({', '.join(names)}); "
               f"evaluate with: msapr eval {path} --data PACK --out REPORT")
