"""`msapr plot`: PNG figures of the training curves of one or more runs, overlaid."""

from __future__ import annotations

from pathlib import Path

import typer
from msapr.config.errors import MsaprError


def command(
    runs: list[Path] = typer.Argument(..., metavar="RUN...", help="Run folders written by "
                                      "`msapr train` (or their metrics.jsonl files)."),
    out: Path = typer.Option(None, "--out", "-o", help="Folder for the PNGs (default: "
                             "RUN/curves for one run; required for several)."),
    label: list[str] = typer.Option([], "--label", help="A name per run for the legend, in "
                                    "order (default: the folder names)."),
) -> None:
    """Plot training curves: the loss and its terms, the learning rate, s_x/s_q, images/s,
    and each scene's validation position/orientation error, several runs overlaid.

    Writes OUT/loss.png, OUT/optimisation.png and (when a run validated) OUT/validation.png.
    """
    from msapr.evaluate.curves import plot_runs

    if out is None:
        if len(runs) > 1:
            raise MsaprError("--out is needed when plotting several runs (the figures belong "
                             "to none of them)")
        out = (runs[0].parent if runs[0].is_file() else runs[0]) / "curves"
    files = plot_runs(runs, out, labels=label or None)
    typer.echo(f"wrote {', '.join(str(f) for f in files)}")
