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
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress; only the result."),
) -> None:
    """Check every sample of every shard against its manifest row: present, image sha256,
    image decodes at the stored size, pose and labels equal, no extra samples or shards;
    and the registry against the manifests. Prints what is wrong; exits 1 if anything is."""
    from msapr.console import Progress, make_console, print_table
    from msapr.manifests.verify import verify_pack

    with Progress("verifying", unit="shards", enabled=not quiet) as bar:
        report = verify_pack(pack_dir, workers,
                             lambda done, total: bar.update(done, total=total),
                             parse_storage_options(storage_option))
    from rich.markup import escape

    console = make_console()
    for what in report.skipped:
        console.print(f"skipped: {escape(what)}")
    if report.ok:
        console.print(f"[green]OK[/]: {report.samples} samples in {report.shards} shards of "
                      f"{escape(str(pack_dir))} match their manifests")
        return
    print_table(f"{len(report.problems)} problems in {pack_dir}", ["file", "key", "problem"],
                [[p.where, p.key, p.what] for p in report.problems[:_SHOWN]], "lll",
                console=console)
    if len(report.problems) > _SHOWN:
        console.print(f"... and {len(report.problems) - _SHOWN} more")
    console.print(f"[red]FAILED[/]: {len(report.problems)} problems ({report.samples} samples "
                  f"read from {report.shards} shards)")
    raise typer.Exit(1)
