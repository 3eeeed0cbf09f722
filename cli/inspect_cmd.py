"""`msapr inspect`: what a pack holds, per dataset, scene and split."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def _mb(n: int | None) -> str:
    return "?" if n is None else f"{n / 1e6:.1f}"


def _extent(lo: list[float], hi: list[float]) -> str:
    return "  ".join(f"{a:.2f}..{b:.2f}" for a, b in zip(lo, hi, strict=True))


def command(
    pack_dir: Path = typer.Argument(..., metavar="DIR", help="A pack made by `msapr pack`."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Per dataset, scene and split: samples, shards (count, MB, samples per shard), stored
    image sizes and the camera positions' extent (x, y, z in metres). Reads only the
    manifests; `msapr verify` checks the shards' bytes."""
    from msapr.manifests.inspect import inspect_pack
    from rich.console import Console
    from rich.table import Table

    summary = inspect_pack(pack_dir)
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    t = summary["totals"]
    table = Table(
        title=f"{summary['root']}: {t['datasets']} datasets, {t['scenes']} scenes, "
        f"{t['samples']} samples, {t['shards']} shards, {_mb(t['bytes'])} MB"
    )
    for col in ("dataset", "scene", "id", "split", "samples", "shards", "MB", "per shard",
                "image size", "position extent x  y  z (m)"):
        table.add_column(col, justify="right" if col in ("id", "samples", "shards", "MB")
                         else "left")
    for d in summary["datasets"]:
        for sc in d["scenes"]:
            for split, s in sc["splits"].items():
                lo, hi = s["shard_samples"]
                table.add_row(
                    d["dataset"], sc["scene"], str(sc["scene_id"]), split, str(s["samples"]),
                    str(s["shards"]), _mb(s["bytes"]), f"{lo}" if lo == hi else f"{lo}-{hi}",
                    ", ".join(s["image_sizes"]), _extent(s["position_min"], s["position_max"]),
                )
        if d["rejects"]:
            table.add_row(d["dataset"], f"[yellow]{d['rejects']} rejected samples[/]", "", "",
                          "", "", "", "", "", f"see rejects/{d['dataset']}.parquet")
        table.add_section()
    Console().print(table)
