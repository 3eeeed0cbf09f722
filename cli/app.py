"""The `msapr` command line: one small module per command, each calling library functions.

Each command module imports the library it wires inside its command function: `msapr --help`
imports every command module, and that keeps `--help` and the light commands (synth, pack,
inspect, verify) from loading torch (seconds) or pyarrow before they need it. Nothing
imports ``msapr.cli``.
"""

from __future__ import annotations

import os
import sys

import typer
from msapr.cli import (
    attention,
    demo,
    eval_cmd,
    export,
    import_reference,
    inspect_cmd,
    pack,
    predict,
    synth,
    train,
    verify,
)
from msapr.cli import config as config_cmd
from msapr.config.errors import MsaprError

app = typer.Typer(
    name="msapr",
    help="Multi-scene absolute camera pose regression: pack datasets into shards, train one "
    "MS-Transformer for many scenes, evaluate it per scene.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Markdown joins a docstring's wrapped lines into paragraphs (rich mode keeps the breaks).
    rich_markup_mode="markdown",
)

@app.callback()
def options(
    max_pixels: int = typer.Option(
        None, "--max-pixels", metavar="N", help="Refuse images of more than N pixels in every "
        "command and worker (pack, the training and evaluation stream, verify, predict, "
        "attention): a small file can claim a huge size (a decompression bomb). Default "
        "89478485 (Pillow's bound), or the environment variable MSAPR_MAX_PIXELS."),
) -> None:
    """Options before the command apply to all of msapr."""
    if max_pixels is not None:
        if max_pixels < 1:
            raise MsaprError(f"--max-pixels {max_pixels}: give a pixel count >= 1")
        # The environment reaches every worker process (forked or spawned) and every path.
        os.environ["MSAPR_MAX_PIXELS"] = str(max_pixels)
    elif os.environ.get("MSAPR_MAX_PIXELS"):
        from msapr.manifests.images import max_pixels as limit

        limit()  # a bad value is an error now, not in the middle of a pack


app.command("synth")(synth.command)
app.command("pack")(pack.command)
app.command("inspect")(inspect_cmd.command)
app.command("verify")(verify.command)
app.command("train")(train.command)
app.command("eval")(eval_cmd.command)
app.command("predict")(predict.command)
app.command("export")(export.command)
app.command("attention")(attention.command)
app.command("import-reference")(import_reference.command)
app.command("config")(config_cmd.command)
app.command("demo")(demo.command)


def main() -> None:
    try:
        app()
    except MsaprError as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
