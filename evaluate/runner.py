"""``evaluate``: a checkpoint on packed data, to a report directory.

Steps, in order: rebuild the model from the checkpoint alone; select the data's scenes and
match them to the model's by ``(dataset, scene)``; stream every test image once through the
test-time centre crop and the model (the scene it predicts selects the pose, as in the paper);
check every image came exactly once; fit the mean-pose baseline from the training manifests;
time the model at batch 1 and at the eval batch; write ``predictions.parquet``, the plots,
``report.md`` and ``report.json``.

The report directory is built under a temporary name beside ``out`` and renamed into place,
so ``out`` holds either the previous complete report or the new one, never half of one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from msapr.config.errors import MsaprError
from msapr.config.version import MSAPR_VERSION
from msapr.console import Progress
from msapr.evaluate import curves, plots
from msapr.evaluate.image_table import Predictions, to_table, write_parquet
from msapr.evaluate.metrics import confusion_matrix
from msapr.evaluate.report import build_report, render_markdown
from msapr.manifests.baseline import SceneBaseline, TrainingPoses, training_poses_from_packs
from msapr.manifests.io import column_array, rows_of_scenes
from msapr.model.checkpoint import load_model
from msapr.model.device import resolve_device
from msapr.model.eval_loop import run_model, sync
from msapr.model.inference import inference_model
from msapr.model.threads import set_threads
from msapr.pipeline.augment import Augmenter
from msapr.pipeline.decode import NO_SKIP_HINT
from msapr.pipeline.selection import select
from msapr.pipeline.stream import SceneStream, StreamSpec, StreamView
from msapr.storage import atomic
from msapr.storage.remote import location

REPORT_FILES = ("report.json", "report.md", "predictions.parquet")


def match_scenes(data_scenes: Sequence[tuple[str, str]],
                 model_scenes: Sequence[tuple[str, str]], checkpoint: Path | str = "checkpoint"
                 ) -> np.ndarray:
    """The model's index of each data scene, ``(len(data_scenes),)`` int64.

    Raises :class:`MsaprError` naming every data scene the model was not trained on. Model
    scenes missing from the data are fine (a subset can be evaluated).
    """
    index = {tuple(s): i for i, s in enumerate(model_scenes)}
    unknown = [f"{d}/{s}" for d, s in data_scenes if (d, s) not in index]
    if unknown:
        known = ", ".join(f"{d}/{s}" for d, s in model_scenes)
        raise MsaprError(
            f"the data has {len(unknown)} scene(s) that {checkpoint} was not trained on: "
            f"{', '.join(unknown)}. The model knows: {known}. Select the scenes to evaluate "
            "with --scene DATASET/SCENE (repeatable), or pass the packs the model was trained on"
        )
    return np.array([index[(d, s)] for d, s in data_scenes], dtype=np.int64)


def predict_batches(
    model: torch.nn.Module,
    batches: Iterable[dict[str, Any]],
    *,
    model_scenes: Sequence[tuple[str, str]],
    data_scenes: Sequence[tuple[str, str]],
    to_model_index: np.ndarray,
    prepare: Callable[[dict[str, Any]], dict[str, Any]],
    keep_for_timing: int = 0,
) -> tuple[Predictions, dict[str, Any], torch.Tensor | None]:
    """Run ``model`` over stream batches ``{image uint8 (B,3,H,W), position (B,3),
    orientation (B,4), scene (B,) = index into data_scenes, key [B]}``
    (:func:`msapr.model.eval_loop.run_model`, the loop validation uses too).

    ``prepare`` turns a stream batch into one whose ``image`` is the model's float ``[0, 1]``
    input on the model's device (the test-time centre crop). The model picks the scene itself
    (argmax). Returns the predictions, the eval-batch timing (the model's forward only,
    synchronised on GPU, the first batch left out as warm-up when there are more), and up to
    ``keep_for_timing`` prepared images for the batch-1 timing.
    """
    parts: list[Predictions] = []
    kept: list[torch.Tensor] = []
    n_kept = 0
    times: list[tuple[float, int]] = []
    for batch, out, seconds in run_model(model, batches, prepare):
        images = batch["image"]
        if n_kept < keep_for_timing:
            kept.append(images[: keep_for_timing - n_kept].clone())
            n_kept += len(kept[-1])
        times.append((seconds, len(images)))
        data_index = batch["scene"].cpu().numpy().astype(np.int64)
        pairs = [data_scenes[i] for i in data_index]
        parts.append(Predictions(
            model_scenes=list(model_scenes),
            key=list(batch["key"]),
            dataset=[d for d, _ in pairs],
            scene=[s for _, s in pairs],
            scene_index=to_model_index[data_index],
            position_gt=batch["position"].double().cpu().numpy(),
            orientation_gt=batch["orientation"].double().cpu().numpy(),
            position=out["position"].double().cpu().numpy(),
            orientation=out["orientation"].double().cpu().numpy(),
            pred_scene_index=out["scene"].cpu().numpy().astype(np.int64),
            scene_probs=out["scene_log_probs"].float().exp().cpu().numpy(),
        ))
    if not parts:
        raise MsaprError("the stream delivered no images for the selected scenes and split")
    timed = times[1:] if len(times) > 1 else times
    n = sum(k for _, k in timed)
    timing = {"ms_per_image_batch": 1000 * sum(t for t, _ in timed) / n, "n_timed_batch": n}
    return Predictions.concatenate(parts), timing, torch.cat(kept) if kept else None


@torch.inference_mode()
def time_batch1(model: torch.nn.Module, images: torch.Tensor, device: torch.device,
                warmup: int = 3) -> dict[str, Any]:
    """Milliseconds per image feeding ``images`` (N, 3, H, W) one at a time, synchronised."""
    for i in range(min(warmup, len(images))):
        model(images[i : i + 1])
    ms = []
    for i in range(len(images)):
        sync(device)
        t0 = time.perf_counter()
        model(images[i : i + 1])
        sync(device)
        ms.append(1000 * (time.perf_counter() - t0))
    return {"ms_per_image_batch1": float(np.mean(ms)),
            "ms_per_image_batch1_median": float(np.median(ms)), "n_timed_batch1": len(ms)}


def device_description(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({torch.get_num_threads()} threads)"


# ----------------------------------------------------------------------------- outputs


def write_outputs(
    out: Path,
    pred: Predictions,
    baselines: dict[tuple[str, str], SceneBaseline],
    *,
    meta: dict[str, Any],
    runtime: dict[str, Any],
    train_positions: dict[tuple[str, str], np.ndarray] | None = None,
    training: dict[tuple[str, str], TrainingPoses] | None = None,
    make_plots: bool = True,
    run_dir: Path | None = None,
) -> dict[str, Any]:
    """Write the report directory ``out`` (replacing an earlier report there) and return the
    report. ``training`` (per scene) gives the nearest-training-pose reference and the
    training cameras drawn behind the trajectories (``train_positions``, per scene (M, 3),
    overrides the latter); ``run_dir``: the checkpoint's run folder, whose training curves join
    the plots (``plots/training_*.png``, the checkpoint's step marked)."""
    out = Path(out)
    if train_positions is None:
        train_positions = {s: t.position for s, t in (training or {}).items()}
    check_report_dir(out)
    with atomic.staged_dir(out, replace=True) as tmp:
        (tmp / "plots").mkdir()
        table = to_table(pred, baselines, training)
        write_parquet(table, tmp / "predictions.parquet")
        report = build_report(table, pred.model_scenes, baselines, meta=meta, runtime=runtime)
        plot_files = (_write_plots(tmp, table, report, pred.model_scenes, train_positions or {})
                      if make_plots else [])
        curve_files = []
        if make_plots and run_dir is not None:
            step = (meta.get("checkpoint") or {}).get("step")
            curve_files = [f"plots/{p.name}" for p in curves.plot_runs(
                [run_dir], tmp / "plots", prefix="training_",
                mark_step=step if isinstance(step, int) and step >= 0 else None)]
        report["files"] = {"predictions": "predictions.parquet", "markdown": "report.md",
                           "plots": plot_files, "curves": curve_files}
        atomic.write_text(tmp / "report.md", render_markdown(report))
        # Strict JSON (no NaN), two-space indented.
        atomic.write_json(tmp / "report.json", report, indent=2)
    return report


def check_report_dir(out: Path) -> None:
    """``out`` can take a report: absent, empty, or an earlier report (replaced whole)."""
    atomic.check_output_dir(out, "--out")
    if out.exists() and any(out.iterdir()) and not (out / "report.json").exists():
        raise MsaprError(
            f"--out {out} is a non-empty folder without an earlier report.json; give a new or "
            "empty folder (msapr replaces a report folder as a whole)"
        )


def _write_plots(root: Path, table, report, model_scenes, train_positions) -> list[str]:
    files = []
    for ds in report["datasets"]:
        names = [e["scene"] for e in report["scenes"] if e["dataset"] == ds["dataset"]]
        rel = f"plots/cdf_{plots.safe_name(ds['dataset'])}.png"
        plots.plot_error_cdf(table, ds["dataset"], names, root / rel)
        files.append(rel)
    for e in report["scenes"]:
        rel = (f"plots/trajectory_{plots.safe_name(e['dataset'])}_"
               f"{plots.safe_name(e['scene'])}.png")
        plots.plot_trajectory(table, e["dataset"], e["scene"], root / rel,
                              train_positions.get((e["dataset"], e["scene"])))
        files.append(rel)
    rows = [e["scene_id"] for e in report["scenes"]]
    counts = confusion_matrix(column_array(table, "scene_index"),
                              column_array(table, "pred_scene_index"), rows, len(model_scenes))
    plots.plot_confusion(counts, [f"{e['dataset']}/{e['scene']}" for e in report["scenes"]],
                         [f"{d}/{s}" for d, s in model_scenes], root / "plots/confusion.png", rows)
    files.append("plots/confusion.png")
    return files


# ----------------------------------------------------------------------------- evaluate


def evaluate(
    checkpoint: Path,
    packs: list[Path | str],
    out: Path,
    *,
    split: str = "test",
    scenes: Sequence[str] | None = None,
    batch_size: int = 32,
    device: str = "auto",
    precision: str = "fp32",
    timing_images: int = 32,
    workers: int | None = None,
    make_plots: bool = True,
    storage_options: dict | None = None,
    threads: int = 0,
    progress: bool = False,
    verify: str = "always",
) -> dict[str, Any]:
    """Evaluate ``checkpoint`` on ``packs`` and write the report folder ``out``; returns the
    report (the content of ``report.json``).

    ``scenes``: ``DATASET/SCENE`` or ``SCENE`` names to evaluate (default: every scene in the
    packs, each of which the model must know). ``timing_images``: how many images to time at
    batch 1 (0 skips it). ``workers``: stream workers (default: the checkpoint's setting).
    ``precision``: ``fp32`` or ``bf16`` (:func:`msapr.model.inference.for_inference`).
    ``packs`` are folders or URLs; ``storage_options`` (over the checkpoint's
    ``data.storage_options``) configure the file systems of URLs. Remote shards are streamed
    (each test shard is read once), never cached.
    ``threads``: CPU compute threads (0: :func:`msapr.model.threads.choose_threads`).
    ``progress``: show the images done and the time left (stderr). The training curves of
    the checkpoint's run join the plots when its ``metrics.jsonl`` lies beside it.
    ``verify``: check every image's sha256 and pose against its manifest row as it is read
    (``data.verify``; ``always`` by default: a report must not rest on tampered ground
    truth).
    """
    checkpoint = Path(checkpoint)
    if batch_size < 1:
        raise MsaprError(f"--batch-size must be at least 1, got {batch_size}")
    if verify not in ("always", "first-epoch", "never"):
        raise MsaprError(f"--verify {verify!r}: choose always, first-epoch or never")
    check_report_dir(Path(out))  # before the work, not after it
    dev = resolve_device(device)
    model, cfg, model_scenes = load_model(checkpoint, dev)
    model = inference_model(model, precision)

    # on_error="fail": a report must cover every test image; a malformed one is an error
    # naming its shard, never a silently smaller test set.
    data_cfg = replace(cfg.data, datasets=[], scenes=list(scenes or []), on_error="fail",
                       workers=cfg.data.workers if workers is None else workers,
                       storage_options={**cfg.data.storage_options, **(storage_options or {})},
                       cache_dir="", verify=verify)
    packs = [location(p, data_cfg.storage_options) for p in packs]
    set_threads(threads, workers=data_cfg.workers)
    # Scenes first: a model of other scenes is the real problem, whatever else may not fit.
    selection = select(packs, data_cfg, split, "all")
    data_scenes = [tuple(s) for s in selection.identities]
    to_model = match_scenes(data_scenes, model_scenes, checkpoint)
    # The centre crop is cut in the loader's workers, as for validation during training, so
    # packs whose images differ in size (indoor 4:3, outdoor 16:9) evaluate together.
    # One process reads every image (rank 0 of 1, also inside a torchrun job).
    spec = StreamSpec(split=split, part="all", mode="once", batch_size=batch_size,
                      view=StreamView.from_augment(cfg.augment, train=False),
                      selection=selection, hint=NO_SKIP_HINT)
    stream = SceneStream(packs, data_cfg, spec, rank=0, world_size=1)
    augment = Augmenter(cfg.augment, train=False)

    expected = _manifest_rows(packs, split, data_scenes)
    bar = Progress(f"evaluating {split}", len(expected), unit="images", enabled=progress)
    t0 = time.perf_counter()
    with bar:
        pred, timing, kept = predict_batches(
            model, _counted(stream.loader(), bar), model_scenes=model_scenes,
            data_scenes=data_scenes, to_model_index=to_model,
            prepare=lambda b: _centre_crop(augment, b, dev), keep_for_timing=timing_images)
    wall = time.perf_counter() - t0
    _check_complete(pred, expected, split)

    runtime = {"device": str(dev), "device_name": device_description(dev),
               "synchronized": dev.type == "cuda", "batch_size": batch_size,
               "precision": precision,
               "torch_version": torch.__version__, **timing,
               "ms_per_image_batch1": None, "ms_per_image_batch1_median": None,
               "n_timed_batch1": 0, "eval_seconds": wall,
               "images_per_second": len(pred.key) / wall if wall > 0 else None}
    if kept is not None and timing_images > 0:
        bar.message(f"timing {min(len(kept), timing_images)} images one by one")
        runtime |= time_batch1(model, kept, dev)

    training = training_poses_from_packs(packs, data_scenes)
    baselines = {s: t.baseline() for s, t in training.items()}
    step, ck_version = _checkpoint_info(checkpoint)
    meta = {
        "msapr_version": MSAPR_VERSION,
        "checkpoint": {"path": str(checkpoint), "step": step, "msapr_version": ck_version},
        "packs": [str(p) for p in packs],
        "split": split,
        "scenes_requested": list(scenes or []),
        "crop": cfg.augment.crop,
    }
    if make_plots:
        bar.message("drawing the plots")
    return write_outputs(out, pred, baselines, meta=meta, runtime=runtime,
                         training=training, make_plots=make_plots,
                         run_dir=curves.run_of_checkpoint(checkpoint))


def _counted(batches: Iterable[dict[str, Any]], bar: Progress) -> Iterable[dict[str, Any]]:
    for batch in batches:
        yield batch
        bar.advance(len(batch["key"]))


def _centre_crop(augment, batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """The stream batch on ``device`` with ``image`` as float [0, 1] centre crops: the training
    pipeline's own test view, so evaluation sees images exactly as validation did."""
    moved = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
             for k, v in batch.items()}
    return augment(moved, step=0, seed=0)


def _checkpoint_info(path: Path) -> tuple[int | None, str | None]:
    # mmap: only the two small fields are read from the file, not the weights.
    ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    return int(ckpt.get("step", -1)), ckpt.get("msapr_version")


def _manifest_rows(packs: Sequence[Path], split: str, scenes: Sequence[tuple[str, str]]
                   ) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """``key -> (seq, position (3,), orientation (4,))`` (float64, as packed) of every
    manifest row of the selected scenes in ``split``."""
    t = rows_of_scenes(packs, scenes, split)
    pos, ori = column_array(t, "position"), column_array(t, "orientation")
    return {k: (q, pos[i], ori[i]) for i, (k, q) in enumerate(
        zip(t.column("key").to_pylist(), t.column("seq").to_pylist(), strict=True))}


def _check_complete(pred: Predictions, expected: dict[str, tuple[str, np.ndarray, np.ndarray]],
                    split: str) -> None:
    """Every manifest row of the selection exactly once, or an error. Then takes each row's
    sequence and its float64 ground truth from the manifest (the stream's labels are float32;
    the report's errors are those of the packed poses, exactly)."""
    seen = set(pred.key)
    dup = len(pred.key) - len(seen)
    missing = len(set(expected) - seen)
    extra = sorted(seen - set(expected))
    if dup or missing or extra:
        raise MsaprError(
            f"the {split} stream did not deliver each manifest row exactly once ({dup} "
            f"duplicates, {missing} missing, {len(extra)} not in the manifests"
            f"{', e.g. ' + extra[0] if extra else ''}); run `msapr verify` on the packs"
        )
    rows = [expected[k] for k in pred.key]
    pred.seq = [r[0] for r in rows]
    pred.position_gt = np.stack([r[1] for r in rows])
    pred.orientation_gt = np.stack([r[2] for r in rows])
