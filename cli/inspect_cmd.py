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
    coverage: bool = typer.Option(
        False, "--coverage", help="Also: how far each test sequence lies from the training "
        "views (distance and angle to each test frame's nearest training pose)."),
    storage_option: list[str] = storage_option(),
) -> None:
    """Per dataset, scene and split: samples, shards (count x samples each, MB), stored
    image sizes, horizontal fields of view (degrees; - where the pack does not know them)
    and the camera centres' extent (x, y, z in metres, or SfM units for a capture mapped
    without a scale). Reads only the manifests; `msapr verify` checks the shards' bytes."""
    from msapr.console import print_table
    from msapr.manifests.coverage import pack_coverage
    from msapr.manifests.inspect import inspect_pack

    options = parse_storage_options(storage_option)
    summary = inspect_pack(pack_dir, options)
    walks = pack_coverage(pack_dir, options) if coverage else None
    if as_json:
        if walks is not None:
            summary["coverage"] = [w.as_dict() for w in walks]
        typer.echo(json.dumps(summary, indent=2))
        return
    t = summary["totals"]
    metres = all(d["units"] == "m" for d in summary["datasets"])
    unit = "m" if metres else "m or SfM"
    header = ["scene", "id", "split", "samples", "shards", "MB", "size", "fov", f"x ({unit})",
              f"y ({unit})", f"z ({unit})"]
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
        if d["units"] != "m":
            notes.append(f"{d['dataset']}: positions in SfM units (mapped without a scale: "
                         "msapr map --units sfm)")
        if d["scale_sources"]:
            notes.append(f"{d['dataset']}: mapped by msapr map; scale from " + "; ".join(
                f"{sc}: {src}" for sc, src in d["scale_sources"].items()))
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
    if walks is not None:
        _print_coverage(walks, {d["dataset"]: d["units"] for d in summary["datasets"]})


def _print_coverage(walks, units: dict[str, str]) -> None:
    from msapr.console import print_table

    rows = []
    for w in walks:
        u = " m" if units.get(w.dataset) == "m" else " SfM"
        rows.append([f"{w.dataset}/{w.scene}", w.seq, str(w.frames),
                     *(f"{v:.3g}{u}" for v in (w.median_m, w.p90_m, w.max_m)),
                     *(f"{v:.1f}°" for v in (w.median_deg, w.p90_deg, w.max_deg))])
    print_table("test sequences: distance and angle to the nearest training pose",
                ["scene", "test seq", "frames", "median", "p90", "max", "median", "p90",
                 "max"], rows, "llrrrrrrr")


def _fovs(fovs: dict[str, int]) -> str:
    """``{"57.36": 20}`` -> ``"57.4"``; unknown -> ``"-"``; several -> all, comma-separated."""
    return ", ".join("-" if k == "unknown" else f"{float(k):.1f}" for k in fovs)
