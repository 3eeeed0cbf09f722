"""`msapr eval`: per-scene report of a checkpoint on packed data (report.json, report.md,
predictions.parquet, plots)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from msapr.cli.choices import DEVICE_HELP, Precision, Split, Verify, complete_device
from msapr.cli.storage import check_data, parse_storage_options, storage_option


def command(
    checkpoint: Path = typer.Argument(..., help="Checkpoint written by `msapr train` "
                                      "(RUN/best.pt or RUN/last.pt); it alone rebuilds the "
                                      "model."),
    data: list[str] = typer.Option(..., "--data", help="Pack (msapr pack): a folder or a URL "
                                   "(s3://bucket/pack, gs://, az://, https://, pipe:); repeat "
                                   "for several packs."),
    out: Path = typer.Option(..., "--out", help="Report folder to create (or an earlier "
                             "report folder to replace)."),
    split: Split = typer.Option(Split("test"), help="Split to evaluate: test, or train."),
    scene: list[str] = typer.Option([], "--scene", metavar="DATASET/SCENE",
                                    help="Evaluate only this scene (a bare SCENE works when "
                                    "unique). Repeatable; default: every scene of the packs, "
                                    "each of which the model must know."),
    batch_size: int = typer.Option(32, min=1, help="Images per forward pass."),
    device: str = typer.Option("auto", help=DEVICE_HELP, autocompletion=complete_device),
    precision: Precision = typer.Option(Precision("fp32"), help="fp32, or bf16: bfloat16 "
                                        "weights for the backbone and transformers (faster "
                                        "on GPUs and on CPUs with bf16 units; pose heads stay "
                                        "fp32)."),
    timing_images: int = typer.Option(32, min=0, help="Images timed one by one for the "
                                      "batch-1 inference time (0 skips it)."),
    workers: int = typer.Option(None, min=0, help="Stream worker processes (default: the "
                                "checkpoint's data.workers)."),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Draw the PNG plots (and the "
                               "run's training curves when its metrics.jsonl is beside the "
                               "checkpoint)."),
    threads: int = typer.Option(0, min=0, help="CPU compute threads (0: the usable CPUs less "
                                "one per 4 loader workers, or OMP_NUM_THREADS)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress; only the tables "
                               "and the files written."),
    verify: Verify = typer.Option(Verify("always"), help="Check each image's sha256 and pose "
                                  "against its manifest row as it is read (data.verify): always (a "
                               "report must not rest on tampered ground truth), or never."),
    min_scene_prob: float = typer.Option(0.0, "--min-scene-prob", min=0.0, max=1.0,
                                         metavar="P", help="Abstain where the chosen scene's "
                                         "probability is below P: such images are kept in "
                                         "predictions.parquet (abstained), counted per scene, "
                                         "and the report gives the answered images' medians "
                                         "beside all images'."),
    temperature: bool = typer.Option(True, "--temperature/--no-temperature", help="Apply the "
                                     "checkpoint's scene temperature (fitted at the end of "
                                     "training) to the scene probabilities."),
    storage_option: list[str] = storage_option(),
) -> None:
    """Evaluate a checkpoint per scene, the way the MS-Transformer paper reports it.

    For every scene: median, mean and 90th-percentile position error (m, camera centres) and
    orientation error (deg), scene accuracy, recall at 5cm/5deg, 25cm/2deg, 50cm/5deg and
    5m/10deg, and the same medians for a do-nothing baseline (the scene's mean training pose);
    the scene probabilities' calibration (ECE, NLL) and abstentions (--min-scene-prob).
    Per dataset: the average of the per-scene medians. Writes OUT/report.json, OUT/report.md,
    OUT/predictions.parquet (one row per image) and OUT/plots/*.png.
    """
    from msapr.evaluate.runner import EvalOptions, evaluate

    check_data(data)
    options = EvalOptions(split=split.value, scenes=tuple(scene), batch_size=batch_size,
                          device=device, precision=precision.value, timing_images=timing_images,
                          workers=workers, make_plots=plots, threads=threads,
                          progress=not quiet, verify=verify.value,
                          min_scene_prob=min_scene_prob, temperature=temperature,
                          storage_options=parse_storage_options(storage_option))
    report = evaluate(checkpoint, list(data), out, options)
    _print(report, out)


def _print(report: dict[str, Any], out: Path) -> None:
    from msapr.console import make_console
    from msapr.evaluate.report import (
        confidence_table,
        confusion_table,
        dataset_tables,
        summary_table,
    )

    console = make_console()
    extra = [t for t in (summary_table(report), confusion_table(report),
                         confidence_table(report)) if t is not None]
    for t in [*dataset_tables(report), *extra]:
        t.print(console)
    t, ov = report.get("scene_temperature"), report["overall"]
    console.print(("scene probabilities at the checkpoint's temperature " + f"{t:.3g}"
                   if t is not None else "scene probabilities without a temperature")
                  + (f"; {ov['abstained']} of {ov['n']} images abstained (scene_prob < "
                     f"{report['min_scene_prob']:g})" if report.get("min_scene_prob") else ""),
                  markup=False, highlight=False)
    rt = report.get("runtime") or {}
    if rt.get("ms_per_image_batch") is not None:
        b1 = rt.get("ms_per_image_batch1")
        console.print(
            f"inference on {rt.get('device_name')}: "
            + (f"{b1:.1f} ms/image at batch 1, " if b1 is not None else "")
            + f"{rt['ms_per_image_batch']:.1f} ms/image at batch {rt.get('batch_size')}",
            markup=False, highlight=False)
    files = report.get("files") or {}
    plots = [*files.get("plots", []), *files.get("curves", [])]
    console.print(f"wrote {out / 'report.json'}, {out / 'report.md'}, "
                  f"{out / 'predictions.parquet'}"
                  + (f" and {len(plots)} plots in {out / 'plots'}" if plots else ""),
                  markup=False, highlight=False)
