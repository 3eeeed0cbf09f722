"""`msapr verify`: re-read every shard of a pack and check it against the manifests."""

from __future__ import annotations

import typer
from msapr.cli.storage import parse_storage_options, storage_option

_SHOWN = 50  # problems listed in full; the rest are counted


def command(
    pack_dir: str = typer.Argument(..., metavar="DIR", help="A pack made by `msapr pack`: a "
                                   "folder or a URL (s3://bucket/pack, https://host/pack, ...)."),
    workers: int = typer.Option(
        None, min=0, help="Processes reading shards (default: every core; 0: none)."
    ),
    storage_option: list[str] = storage_option(),
) -> None:
    """Check every sample of every shard against its manifest row: present, image sha256,
    image decodes at the stored size, pose and labels equal, no extra samples or shards;
    and the registry against the manifests. Prints what is wrong; exits 1 if anything is."""
    from msapr.manifests.verify import verify_pack
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress
    from rich.table import Table

    err = Console(stderr=True)
    progress = Progress("verifying", BarColumn(), MofNCompleteColumn(), console=err,
                        transient=True, disable=not err.is_terminal)
    with progress:
        task = progress.add_task("verify", total=None)
        report = verify_pack(pack_dir, workers,
                             lambda done, total: progress.update(task, completed=done,
                                                                 total=total),
                             parse_storage_options(storage_option))
    console = Console()
    if report.ok:
        console.print(f"[green]OK[/]: {report.samples} samples in {report.shards} shards of "
                      f"{pack_dir} match their manifests")
        return
    table = Table(title=f"{len(report.problems)} problems in {pack_dir}")
    for col in ("file", "key", "problem"):
        table.add_column(col, overflow="fold")
    for p in report.problems[:_SHOWN]:
        table.add_row(p.where, p.key, p.what)
    console.print(table)
    if len(report.problems) > _SHOWN:
        console.print(f"... and {len(report.problems) - _SHOWN} more")
    console.print(f"[red]FAILED[/]: {len(report.problems)} problems ({report.samples} samples "
                  f"read from {report.shards} shards)")
    raise typer.Exit(1)
