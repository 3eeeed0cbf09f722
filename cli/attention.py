"""`msapr attention`: the paper's attention figures (3 and 4) for one image."""

from __future__ import annotations

from pathlib import Path

import typer
from msapr.cli.choices import DEVICE_HELP, complete_device


def command(
    checkpoint: Path = typer.Argument(..., help="Checkpoint written by `msapr train`."),
    image: Path = typer.Argument(..., help="Image file (any size; the model's test "
                                 "preprocessing is applied)."),
    out: Path = typer.Option(..., "--out", "-o", help="Directory for the PNG files "
                             "(created; files of the same names are replaced)."),
    device: str = typer.Option("auto", help=DEVICE_HELP, autocompletion=complete_device),
) -> None:
    """Draw what the model attends to in IMAGE, as in the paper's figures 3 and 4.

    Writes, at the image's size: position_encoder.png and orientation_encoder.png (last
    encoder layer, attention each token receives, head mean), encoder.png (input | position
    | orientation), one position_decoder_NN_<dataset>_<scene>.png per scene (the position
    decoder's cross-attention of that scene's query, captioned with the scene name and its
    probability; all scenes share one colour scale), position_decoder.png (all scenes on one
    sheet), maps.npz (the normalised token-grid maps) and attention.json. The model sees only
    the centre crop; the rest of the image is dimmed.
    """
    from msapr.evaluate.attention import write_attention

    files = write_attention(checkpoint, image, out, device=device)  # bad files: MsaprError
    for name, path in files.items():
        typer.echo(f"{name}\t{path}")
