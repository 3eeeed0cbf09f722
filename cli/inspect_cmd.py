"""`msapr inspect`: what a pack holds, per dataset, scene and split."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def _mb(n: int | None) -> str:
    return "?" if n is None else f"{n / 1e6:.1f}"


def _extent(lo: list[float], hi: list[float]) -> list[str]:
    return [f"{a:.1f}..{b:.1f}" for a, b in zip(lo, hi, strict=True)]


def command(
    pack_dir: Path = typer.Argument(..., metavar="DIR", help="A pack made by `msapr pack`."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Per dataset, scene and split: samples, shards (count x samples each, MB), stored
    image sizes and the camera centres' extent (x, y, z in metres). Reads only the
    manifests; `msapr verify` checks the shards' bytes."""
    from msapr.manifests.inspect import inspect_pack
    from rich import box
    from rich.console import Console
    from rich.table import Table

    summary = inspect_pack(pack_dir)
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    t = summary["totals"]
    table = Table(
        title=f"{summary['root']}: {t['datasets']} datasets, {t['scenes']} scenes, "
        f"{t['samples']} samples, {t['shards']} shards, {_mb(t['bytes'])} MB",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
        padding=(0, 1, 0, 0),
    )
    for col in ("scene", "id", "split", "samples", "shards", "MB", "size",
                "x (m)", "y (m)", "z (m)"):
        right = col in ("id", "samples", "MB")
        table.add_column(col, justify="right" if right else "left", no_wrap=True)
    for d in summary["datasets"]:
        for sc in d["scenes"]:
            for split, s in sc["splits"].items():
                lo, hi = s["shard_samples"]
                table.add_row(
                    f"{d['dataset']}/{sc['scene']}", str(sc["scene_id"]), split,
                    str(s["samples"]), f"{s['shards']} x {lo if lo == hi else f'{lo}-{hi}'}",
                    _mb(s["bytes"]), ", ".join(s["image_sizes"]),
                    *_extent(s["position_min"], s["position_max"]),
                )
        if d["rejects"]:
            table.add_row(f"[yellow]{d['dataset']}: {d['rejects']} samples rejected[/] (see "
                          f"rejects/{d['dataset']}.parquet)", *[""] * 9)
        renorm = [f"{sc['scene']}/{split} {s['renormalised']}" for sc in d["scenes"]
                  for split, s in sc["splits"].items() if s.get("renormalised")]
        if renorm:
            table.add_row(f"[yellow]{d['dataset']}: label quaternions renormalised[/] "
                          f"({', '.join(renorm)})", *[""] * 9)
        table.add_section()
    Console().print(table)
