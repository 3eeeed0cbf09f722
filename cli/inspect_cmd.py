"""`msapr inspect`: what a pack holds, per dataset, scene and split."""

from __future__ import annotations

import json

import typer
from msapr.cli.storage import parse_storage_options, storage_option


def _mb(n: int | None) -> str:
    return "?" if n is None else f"{n / 1e6:.1f}"


def _extent(lo: list[float], hi: list[float]) -> list[str]:
    return [f"{a:.1f}..{b:.1f}" for a, b in zip(lo, hi, strict=True)]


def command(
    pack_dir: str = typer.Argument(..., metavar="DIR", help="A pack made by `msapr pack`: a "
                                   "folder or a URL (s3://bucket/pack, https://host/pack, ...)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    storage_option: list[str] = storage_option(),
) -> None:
    """Per dataset, scene and split: samples, shards (count x samples each, MB), stored
    image sizes, horizontal fields of view (degrees; - where the pack does not know them)
    and the camera centres' extent (x, y, z in metres). Reads only the
    manifests; `msapr verify` checks the shards' bytes."""
    from msapr.console import print_table
    from msapr.manifests.inspect import inspect_pack

    summary = inspect_pack(pack_dir, parse_storage_options(storage_option))
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    t = summary["totals"]
    header = ["scene", "id", "split", "samples", "shards", "MB", "size", "fov", "x (m)",
              "y (m)", "z (m)"]
    rows: list[list[str]] = []
    styles: list[str | None] = []
    sections: list[int] = []
    for d in summary["datasets"]:
        for sc in d["scenes"]:
            for split, s in sc["splits"].items():
                lo, hi = s["shard_samples"]
                rows.append([
                    f"{d['dataset']}/{sc['scene']}", str(sc["scene_id"]), split,
                    str(s["samples"]), f"{s['shards']} x {lo if lo == hi else f'{lo}-{hi}'}",
                    _mb(s["bytes"]), ", ".join(s["image_sizes"]), _fovs(s["fields_of_view"]),
                    *_extent(s["position_min"], s["position_max"]),
                ])
                styles.append(None)
        notes = []
        if d["rejects"]:
            notes.append(f"{d['dataset']}: {d['rejects']} samples rejected (see "
                         f"rejects/{d['dataset']}.parquet)")
        renorm = [f"{sc['scene']}/{split} {s['renormalised']}" for sc in d["scenes"]
                  for split, s in sc["splits"].items() if s.get("renormalised")]
        if renorm:
            notes.append(f"{d['dataset']}: label quaternions renormalised "
                         f"({', '.join(renorm)})")
        for note in notes:
            rows.append([note, *[""] * 10])
            styles.append("yellow")
        sections.append(len(rows) - 1)
    print_table(
        f"{summary['root']}: {t['datasets']} datasets, {t['scenes']} scenes, "
        f"{t['samples']} samples, {t['shards']} shards, {_mb(t['bytes'])} MB",
        header, rows, "lrlrlrlrlll", styles=styles, sections=sections)


def _fovs(fovs: dict[str, int]) -> str:
    """``{"57.36": 20}`` -> ``"57.4"``; unknown -> ``"-"``; several -> all, comma-separated."""
    return ", ".join("-" if k == "unknown" else f"{float(k):.1f}" for k in fovs)
