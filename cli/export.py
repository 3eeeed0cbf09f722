"""`msapr export`: a self-contained model file (ONNX or torch.export .pt2) for thin clients."""

from __future__ import annotations

from pathlib import Path

import typer
from msapr.cli.choices import ExportFormat
from msapr.config.errors import MsaprError
from msapr.config.extras import install_hint


def command(
    checkpoint: Path = typer.Argument(..., help="Checkpoint written by `msapr train`."),
    fmt: ExportFormat = typer.Option(..., "--format", "-f", help="onnx (needs the "
                            "export extra) or pt2 (torch.export, loads with "
                            "torch.export.load)."),
    out: Path = typer.Option(..., "--out", "-o", help="File to write (.onnx or .pt2)."),
    check: bool = typer.Option(True, help="Run the written file once on random images and "
                               "compare it with the PyTorch model."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress; only the result."),
    temperature: bool = typer.Option(True, "--temperature/--no-temperature", help="Bake the "
                                     "checkpoint's scene temperature (fitted at the end of "
                                     "training) into scene_log_probs."),
) -> None:
    """Export a trained model that takes a uint8 image batch and returns scene
    log-probabilities, position and quaternion.

    Input `images`: uint8 (B, 3, S, S) RGB, already resized and centre-cropped to the model's
    crop S (the file's metadata says S and the resize); the conversion to float and the
    normalisation happen inside. Outputs: `scene_log_probs` (B, N), `position` (B, 3, camera
    centre in world coordinates), `orientation` (B, 4, unit quaternion w,x,y,z, camera to
    world). The batch size is dynamic. Scene names (index order) and the run config travel in
    the file: ONNX metadata_props `scenes` / `msapr`, or the .pt2 extra file `msapr.json`.
    """
    import importlib.util

    from msapr.console import Progress
    from msapr.evaluate.export import export_checked, export_model
    from msapr.model.checkpoint import load_model
    from msapr.model.temperature import Tempered
    from msapr.storage import atomic

    fmt = fmt.value
    if out.suffix != f".{fmt}":
        raise MsaprError(f"--out {out}: name the file with the .{fmt} suffix for --format {fmt}")
    atomic.check_output_file(out, "--out", f"model.{fmt}")
    checking = check and (fmt == "pt2" or importlib.util.find_spec("onnxruntime") is not None)
    bar = Progress(f"export {fmt}", 1, unit="steps", enabled=not quiet)
    bar.message(f"exporting {checkpoint} to {fmt} (tracing the model: up to a minute)"
                + (", then checking it against PyTorch on random images" if checking else ""))
    loaded = load_model(checkpoint, device="cpu")  # refuses non-finite weights
    cfg, scenes = loaded.config, loaded.scenes
    model = Tempered(loaded.model, loaded.scene_temperature if temperature else None)
    diff = None
    if checking:
        # Checked before it is published: a file that differs never takes --out's name.
        diff = export_checked(model, cfg, scenes, fmt, out)  # type: ignore[arg-type]
    else:
        export_model(model, cfg, scenes, fmt, out)  # type: ignore[arg-type]
    bar.update(1)
    bar.close()
    size_mb = out.stat().st_size / 2**20
    typer.echo(f"wrote {out} ({size_mb:.1f} MiB, {len(scenes)} scenes, input uint8 "
               f"(B, 3, {cfg.augment.crop}, {cfg.augment.crop}))")
    t = model.scene_temperature
    typer.echo(f"scene_log_probs at the scene temperature {t:.3g}" if t is not None
               else "scene_log_probs without a temperature")
    if diff is not None:
        typer.echo(f"checked: max |difference| to PyTorch {diff:.2e}")
    elif check:
        typer.echo(f"not checked: onnxruntime is not installed ({install_hint('export')})")
