"""The `msapr` command line: one small module per command, each calling library functions.

Each command module imports the library it wires inside its command function: `msapr --help`
imports every command module, and that keeps `--help` and the light commands (synth, pack,
inspect, verify) from loading torch (seconds) or pyarrow before they need it. Nothing
imports ``msapr.cli`` but the top package's ``python -m msapr``.

:func:`main` is the ``msapr`` command: it sets the OpenMP environment before torch loads
(:func:`cpu_environment`: waiting threads sleep, so a busy neighbour keeps its core) and
turns ``train --resume auto`` into the option typer parses.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping

import typer
from msapr.cli import (
    attention,
    demo,
    eval_cmd,
    export,
    import_reference,
    inspect_cmd,
    map_cmd,
    pack,
    plot,
    predict,
    synth,
    torchrun,
    train,
    verify,
)
from msapr.cli import config as config_cmd
from msapr.cli.os_errors import os_error_line
from msapr.cli.usage_errors import OneLineErrors
from msapr.config.errors import MsaprError

# What the msapr command sets before torch loads, unless the environment already says: OpenMP
# threads that wait sleep at once instead of spinning, so a busy neighbour (another job, the
# loader's workers) gets the core (bench/RESULTS.md "Threads"). GNU OpenMP (PyTorch's wheels)
# reads OMP_WAIT_POLICY; Intel's OpenMP reads KMP_BLOCKTIME.
CPU_ENVIRONMENT = {"OMP_WAIT_POLICY": "PASSIVE", "KMP_BLOCKTIME": "0"}


def cpu_environment(env: MutableMapping[str, str]) -> dict[str, str]:
    """Set :data:`CPU_ENVIRONMENT`'s variables that ``env`` lacks; returns those set. Only
    effective before torch is imported (OpenMP reads them once, when it loads)."""
    added = {k: v for k, v in CPU_ENVIRONMENT.items() if k not in env}
    env.update(added)
    return added

app = typer.Typer(
    name="msapr",
    # click's parser errors as one `error:` line, as main() prints msapr's own.
    cls=OneLineErrors,
    help="Multi-scene absolute camera pose regression: pack datasets into shards, train one "
    "MS-Transformer for many scenes, evaluate it per scene.",
    no_args_is_help=True,
    # --install-completion / --show-completion for bash, zsh, fish and PowerShell.
    add_completion=True,
    pretty_exceptions_enable=False,
    # Markdown joins a docstring's wrapped lines into paragraphs (rich mode keeps the breaks).
    rich_markup_mode="markdown",
)



def _print_version(value: bool) -> None:
    if value:
        from msapr.config.version import MSAPR_VERSION

        typer.echo(f"msapr {MSAPR_VERSION}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                 help="Print msapr's version and exit."),
    max_pixels: int = typer.Option(
        None, "--max-pixels", metavar="N", help="Refuse images of more than N pixels in every "
        "command and worker (pack, the training and evaluation stream, verify, predict, "
        "attention): a small file can claim a huge size (a decompression bomb). Default "
        "89478485 (Pillow's bound), or the environment variable MSAPR_MAX_PIXELS."),
) -> None:
    """Multi-scene absolute camera pose regression: pack datasets into shards, train one
    MS-Transformer for many scenes, evaluate it per scene."""
    if max_pixels is not None:
        if max_pixels < 1:
            raise MsaprError(f"--max-pixels {max_pixels}: give a pixel count >= 1")
        # The environment reaches every worker process (forked or spawned) and every path.
        os.environ["MSAPR_MAX_PIXELS"] = str(max_pixels)
    elif os.environ.get("MSAPR_MAX_PIXELS"):
        from msapr.manifests.images import max_pixels as limit

        limit()  # a bad value is an error now, not in the middle of a pack


app.command("synth")(synth.command)
app.command("map")(map_cmd.command)
app.command("pack")(pack.command)
app.command("inspect")(inspect_cmd.command)
app.command("verify")(verify.command)
app.command("train")(train.command)
app.command("torchrun", context_settings=torchrun.CONTEXT)(torchrun.command)
app.command("eval")(eval_cmd.command)
app.command("plot")(plot.command)
app.command("predict")(predict.command)
app.command("export")(export.command)
app.command("attention")(attention.command)
app.command("import-reference")(import_reference.command)
app.command("config")(config_cmd.command)
app.command("demo")(demo.command)


def main() -> None:
    # Before anything imports torch: OpenMP reads these once, when it loads.
    if "torch" not in sys.modules:
        cpu_environment(os.environ)
    try:
        app(args=train.resume_argv(sys.argv[1:]), obj={"process": True})
    except MsaprError as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except OSError as e:  # a path that cannot be written, named without a traceback
        line = os_error_line(e)
        if line is None:
            raise
        typer.secho(f"error: {line}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
