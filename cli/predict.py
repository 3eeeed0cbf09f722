"""`msapr predict`: scene, position and orientation for image files, from a checkpoint."""

from __future__ import annotations

from pathlib import Path

import typer
from msapr.cli.choices import DEVICE_HELP, Precision, complete_device


def command(
    checkpoint: Path = typer.Argument(..., help="Checkpoint written by `msapr train` "
                                      "(RUN/best.pt or RUN/last.pt)."),
    inputs: list[Path] = typer.Argument(..., metavar="IMAGE_OR_DIR...",
                                        help="Image files and/or directories of images "
                                        "(a directory's .jpg/.png/.webp/... files, sorted)."),
    scene: str | None = typer.Option(
        None, "--scene", metavar="DATASET/SCENE",
        help="Force the scene instead of taking the classifier's choice (a bare SCENE works "
        "when it is unique); scene_prob is then the classifier's probability of it."),
    out_csv: Path | None = typer.Option(None, "--csv", help="Write the predictions as CSV: "
                                        "file,dataset,scene,scene_prob,x,y,z,qw,qx,qy,qz,"
                                        "runner_up_dataset,runner_up_scene,runner_up_prob,"
                                        "abstained."),
    out_json: Path | None = typer.Option(None, "--json", help="Write predictions, scenes, "
                                         "preprocessing and skipped files as JSON."),
    batch_size: int = typer.Option(16, min=1, help="Images per forward pass."),
    device: str = typer.Option("auto", help=DEVICE_HELP, autocompletion=complete_device),
    precision: Precision = typer.Option(Precision("fp32"), help="fp32, or bf16: bfloat16 "
                                        "weights for the backbone and transformers (faster on "
                                        "GPUs and on CPUs with bf16 units; pose heads stay "
                                        "fp32)."),
    threads: int = typer.Option(0, min=0, help="CPU compute threads (0: the usable CPUs, or "
                                "OMP_NUM_THREADS)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Do not print one line per image "
                               "nor the progress."),
    min_scene_prob: float = typer.Option(0.0, "--min-scene-prob", min=0.0, max=1.0,
                                         metavar="P", help="Abstain where the chosen scene's "
                                         "probability is below P: the image keeps its row, "
                                         "marked abstained, and is counted."),
    temperature: bool = typer.Option(True, "--temperature/--no-temperature", help="Apply the "
                                     "checkpoint's scene temperature (fitted at the end of "
                                     "training) to the scene probabilities."),
) -> None:
    """Predict the scene and camera pose of each image with a trained model.

    Each image gets the model's test preprocessing (short side resized as in training, centre
    crop), so any size works. Poses: position = camera centre in world coordinates (metres);
    orientation = unit quaternion w,x,y,z of the camera-to-world rotation. Unreadable files
    are reported on stderr and skipped; the exit status is 1 only when no image could be read.
    """
    from msapr.evaluate.predict import predict

    skipped: list[str] = []

    def on_skip(path: Path, reason: str) -> None:
        skipped.append(str(path))
        typer.secho(f"skipped {reason}", fg=typer.colors.YELLOW, err=True)

    rows = predict(checkpoint, list(inputs), scene=scene, out_csv=out_csv, out_json=out_json,
                   batch_size=batch_size, device=device, precision=precision.value,
                   on_skip=on_skip, threads=threads, progress=not quiet,
                   min_scene_prob=min_scene_prob, temperature=temperature)
    if not quiet:
        for r in rows:
            x, y, z = r["position"]
            qw, qx, qy, qz = r["orientation"]
            second = (f"\tnext {r['runner_up_dataset']}/{r['runner_up_scene']} "
                      f"p={r['runner_up_prob']:.3f}" if r["runner_up_scene"] else "")
            typer.echo(f"{r['file']}\t{r['dataset']}/{r['scene']}\tp={r['scene_prob']:.3f}"
                       f"\tx,y,z={x:.4f},{y:.4f},{z:.4f}"
                       f"\tq(w,x,y,z)={qw:.5f},{qx:.5f},{qy:.5f},{qz:.5f}{second}"
                       + ("\tABSTAINED" if r["abstained"] else ""))
    written = [str(p) for p in (out_csv, out_json) if p is not None]
    abstained = sum(r["abstained"] for r in rows)
    typer.echo(f"{len(rows)} predicted, {len(skipped)} skipped"
               + (f", {abstained} abstained (scene_prob < {min_scene_prob:g})"
                  if min_scene_prob > 0 else "")
               + (f"; wrote {', '.join(written)}" if written else ""), err=True)
    if not rows:
        raise typer.Exit(1)
