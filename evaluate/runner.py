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
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch
from msapr.config.errors import MsaprError
from msapr.config.run import AugmentConfig, DataConfig
from msapr.config.version import MSAPR_VERSION
from msapr.console import Progress
from msapr.evaluate import curves, plots
from msapr.evaluate.image_table import Predictions, to_table, write_parquet
from msapr.evaluate.metrics import confusion_matrix
from msapr.evaluate.report import build_report, render_markdown
from msapr.manifests.baseline import SceneBaseline, TrainingPoses, training_poses_of_rows
from msapr.manifests.io import (
    column_array,
    position_units,
    rows_of_scenes_by_split,
)
from msapr.model.checkpoint import LoadedModel, load_model
from msapr.model.device import resolve_device
from msapr.model.eval_loop import run_model, sync
from msapr.model.inference import inference_model
from msapr.model.temperature import tempered
from msapr.model.threads import set_threads
from msapr.pipeline.augment import Augmenter
from msapr.pipeline.decode import NO_SKIP_HINT
from msapr.pipeline.selection import Selection, select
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
    temperature: float | None = None,
) -> tuple[Predictions, dict[str, Any], torch.Tensor | None]:
    """Run ``model`` over stream batches ``{image uint8 (B,3,H,W), position (B,3),
    orientation (B,4), scene (B,) = index into data_scenes, key [B]}``
    (:func:`msapr.model.eval_loop.run_model`, the loop validation uses too).

    ``prepare`` turns a stream batch into one whose ``image`` is the model's float ``[0, 1]``
    input on the model's device (the test-time centre crop). The model picks the scene itself
    (argmax). Returns the predictions, the eval-batch timing (the model's forward only,
    synchronised on GPU, the first batch left out as warm-up when there are more), and up to
    ``keep_for_timing`` prepared images for the batch-1 timing. ``temperature``: the scene
    probabilities' (:mod:`msapr.model.temperature`; ``None``: as the model gives them).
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
        log_probs = tempered(out["scene_log_probs"].double(), temperature).cpu().numpy()
        probs = tempered(out["scene_log_probs"].float(), temperature).exp().cpu().numpy()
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
            scene_probs=probs,
            scene_log_probs=log_probs,
            in_shortlist=_in_shortlist(out, to_model_index[data_index]),
        ))
    if not parts:
        raise MsaprError("the stream delivered no images for the selected scenes and split")
    timed = times[1:] if len(times) > 1 else times
    n = sum(k for _, k in timed)
    timing = {"ms_per_image_batch": 1000 * sum(t for t, _ in timed) / n, "n_timed_batch": n}
    return Predictions.concatenate(parts), timing, torch.cat(kept) if kept else None


def _in_shortlist(out: dict[str, torch.Tensor], truth: np.ndarray) -> np.ndarray | None:
    """Per image, whether its true scene (model indices ``truth``) was decoded; ``None``
    for a model without a shortlist."""
    if "shortlist" not in out:
        return None
    decoded = out["shortlist"].cpu().numpy()
    return (decoded == truth[:, None]).any(axis=1)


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
    training: dict[tuple[str, str], TrainingPoses] | None = None,
    make_plots: bool = True,
    run_dir: Path | None = None,
    min_scene_prob: float = 0.0,
) -> dict[str, Any]:
    """Write the report directory ``out`` (replacing an earlier report there) and return the
    report. ``training`` (per scene) gives the nearest-training-pose reference and the
    training cameras drawn behind the trajectories; ``run_dir``: the checkpoint's run folder,
    whose training curves join the plots (``plots/training_*.png``, the checkpoint's step
    marked); ``min_scene_prob``: the images below it abstain (kept, marked and counted)."""
    out = Path(out)
    train_positions = {s: t.position for s, t in (training or {}).items()}
    check_report_dir(out)
    with atomic.staged_dir(out, replace=True) as tmp:
        (tmp / "plots").mkdir()
        table = to_table(pred, baselines, training, min_scene_prob)
        write_parquet(table, tmp / "predictions.parquet")
        report = build_report(table, pred.model_scenes, baselines, meta=meta, runtime=runtime,
                              units=meta.get("position_units"), min_scene_prob=min_scene_prob)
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
    plots.plot_reliability(report, root / "plots/reliability.png")
    plots.plot_coverage(table, [(e["dataset"], e["scene"]) for e in report["scenes"]],
                        root / "plots/coverage.png")
    return [*files, "plots/reliability.png", "plots/coverage.png"]


# ----------------------------------------------------------------------------- evaluate


@dataclass(frozen=True)
class EvalOptions:
    """How :func:`evaluate` runs (the options of ``msapr eval``).

    ``scenes``: ``DATASET/SCENE`` or ``SCENE`` names to evaluate (default: every scene in the
    packs, each of which the model must know). ``timing_images``: how many images to time at
    batch 1 (0 skips it). ``workers``: stream workers (None: the checkpoint's setting).
    ``precision``: ``fp32`` or ``bf16`` (:func:`msapr.model.inference.for_inference`).
    ``storage_options`` (over the checkpoint's ``data.storage_options``) configure the file
    systems of URLs. ``threads``: CPU compute threads (0:
    :func:`msapr.model.threads.choose_threads`). ``progress``: show the images done and the
    time left (stderr). ``make_plots``: the PNG plots, with the training curves of the
    checkpoint's run when its ``metrics.jsonl`` lies beside it. ``verify``: check every
    image's sha256 and pose against its manifest row as it is read (``data.verify``;
    ``always`` by default: a report must not rest on tampered ground truth).
    ``min_scene_prob``: images whose chosen scene's probability is below it abstain: kept in
    ``predictions.parquet`` (``abstained``), counted per scene, and the report gives the
    medians of the answered images beside those of all. ``temperature``: apply the
    checkpoint's ``scene_temperature`` to the scene probabilities (when it has one).
    """

    split: str = "test"
    scenes: Sequence[str] = ()
    batch_size: int = 32
    device: str = "auto"
    precision: str = "fp32"
    timing_images: int = 32
    workers: int | None = None
    make_plots: bool = True
    storage_options: dict | None = None
    threads: int = 0
    progress: bool = False
    verify: str = "always"
    min_scene_prob: float = 0.0
    temperature: bool = True

    def check(self) -> None:
        """An error naming the option for a batch size or a ``verify`` that cannot be."""
        if self.batch_size < 1:
            raise MsaprError(f"--batch-size must be at least 1, got {self.batch_size}")
        if self.verify not in ("always", "first-epoch", "never"):
            raise MsaprError(f"--verify {self.verify!r}: choose always, first-epoch or never")
        if not 0.0 <= self.min_scene_prob <= 1.0:
            raise MsaprError(f"--min-scene-prob must be in [0, 1], got {self.min_scene_prob}")


def evaluate(checkpoint: Path | str, packs: Sequence[Path | str], out: Path,
             options: EvalOptions | None = None) -> dict[str, Any]:
    """Evaluate ``checkpoint`` on ``packs`` (folders or URLs; remote shards are streamed, each
    test shard read once, never cached) and write the report folder ``out``; returns the
    report (the content of ``report.json``). The checkpoint, the selection and the manifests
    are each read once."""
    checkpoint, opts = Path(checkpoint), options or EvalOptions()
    opts.check()
    check_report_dir(Path(out))  # before the work, not after it
    dev = resolve_device(opts.device)
    loaded = load_model(checkpoint, dev)
    model = inference_model(loaded.model, opts.precision)
    data_cfg = _data_config(loaded.config.data, opts)
    packs = [location(p, data_cfg.storage_options) for p in packs]
    set_threads(opts.threads, workers=data_cfg.workers)
    # Scenes first: a model of other scenes is the real problem, whatever else may not fit.
    selection = select(packs, data_cfg, opts.split, "all")
    data_scenes = [tuple(s) for s in selection.identities]
    to_model = match_scenes(data_scenes, loaded.scenes, checkpoint)
    stream = _test_stream(packs, data_cfg, loaded.config.augment, selection, opts.batch_size)
    prepare = partial(_centre_crop, Augmenter(loaded.config.augment, train=False), device=dev)
    expected, train_rows = _read_manifests(packs, opts.split, data_scenes)

    bar = Progress(f"evaluating {opts.split}", len(expected), unit="images",
                   enabled=opts.progress)
    t0 = time.perf_counter()
    with bar:
        pred, timing, kept = predict_batches(
            model, _counted(stream.loader(), bar), model_scenes=loaded.scenes,
            data_scenes=data_scenes, to_model_index=to_model, prepare=prepare,
            keep_for_timing=opts.timing_images, temperature=_temperature(loaded, opts))
    wall = time.perf_counter() - t0
    _check_complete(pred, expected, opts.split)
    runtime = _runtime(dev, opts, timing, wall, len(pred.key))
    if kept is not None and opts.timing_images > 0:
        bar.message(f"timing {min(len(kept), opts.timing_images)} images one by one")
        runtime |= time_batch1(model, kept, dev)

    training = training_poses_of_rows(train_rows, data_scenes, packs)
    baselines = {s: t.baseline() for s, t in training.items()}
    if opts.make_plots:
        bar.message("drawing the plots")
    meta = _meta(checkpoint, loaded, packs, opts, selection)
    return write_outputs(out, pred, baselines, meta=meta, runtime=runtime, training=training,
                         make_plots=opts.make_plots, min_scene_prob=opts.min_scene_prob,
                         run_dir=curves.run_of_checkpoint(checkpoint))


def _temperature(loaded: LoadedModel, opts: EvalOptions) -> float | None:
    """The temperature the scene probabilities get: the checkpoint's, unless turned off."""
    return loaded.scene_temperature if opts.temperature else None


def _data_config(data: DataConfig, opts: EvalOptions) -> DataConfig:
    """The checkpoint's data settings for reading the test images: ``on_error="fail"``, as a
    report must cover every test image (a malformed one is an error naming its shard, never a
    silently smaller test set), no cache, the requested scenes, workers and verification."""
    return replace(data, datasets=[], scenes=list(opts.scenes or []), on_error="fail",
                   workers=data.workers if opts.workers is None else opts.workers,
                   storage_options={**data.storage_options, **(opts.storage_options or {})},
                   cache_dir="", verify=opts.verify)


def _test_stream(packs: Sequence[Path], data_cfg: DataConfig, augment: AugmentConfig,
                 selection: Selection, batch_size: int) -> SceneStream:
    """Every image of ``selection`` once, centre-cropped in the loader's workers as for
    validation during training (so packs whose images differ in size, indoor 4:3 and outdoor
    16:9, evaluate together), all read by one process (rank 0 of 1, also in a torchrun job)."""
    spec = StreamSpec(split=selection.split, part="all", mode="once", batch_size=batch_size,
                      view=StreamView.from_augment(augment, train=False),
                      selection=selection, hint=NO_SKIP_HINT)
    return SceneStream(packs, data_cfg, spec, rank=0, world_size=1)


def _runtime(dev: torch.device, opts: EvalOptions, timing: dict[str, Any], wall: float,
             n_images: int) -> dict[str, Any]:
    """The report's ``runtime`` before the batch-1 timing (which fills its three fields)."""
    return {"device": str(dev), "device_name": device_description(dev),
            "synchronized": dev.type == "cuda", "batch_size": opts.batch_size,
            "precision": opts.precision,
            "torch_version": torch.__version__, **timing,
            "ms_per_image_batch1": None, "ms_per_image_batch1_median": None,
            "n_timed_batch1": 0, "eval_seconds": wall,
            "images_per_second": n_images / wall if wall > 0 else None}


def _meta(checkpoint: Path, loaded: LoadedModel, packs: Sequence[Path], opts: EvalOptions,
          selection: Selection) -> dict[str, Any]:
    by_name = {str(p): p for p in packs}
    units: dict[str, str] = {}
    for sc in selection.scenes:  # the selection knows which pack holds each dataset
        if sc.dataset not in units:
            units[sc.dataset] = position_units(by_name.get(sc.pack, sc.pack), sc.dataset)
    return {
        "msapr_version": MSAPR_VERSION,
        "checkpoint": {"path": str(checkpoint), "step": int(loaded.step),
                       "msapr_version": loaded.msapr_version},
        "packs": [str(p) for p in packs],
        "split": opts.split,
        "scenes_requested": list(opts.scenes or []),
        "crop": loaded.config.augment.crop,
        "position_units": units,
        "scene_temperature": _temperature(loaded, opts),
        "checkpoint_scene_temperature": loaded.scene_temperature,
        "min_scene_prob": opts.min_scene_prob,
    }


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


def _read_manifests(packs: Sequence[Path], split: str, scenes: Sequence[tuple[str, str]]
                    ) -> tuple[dict[str, tuple[str, np.ndarray, np.ndarray]], pa.Table]:
    """The selected scenes' manifest rows, each file read once: ``split``'s as ``key -> (seq,
    position (3,), orientation (4,))`` (float64, as packed), what the stream must deliver,
    and the train split's table, the baselines' training poses."""
    rows = rows_of_scenes_by_split(packs, scenes, [split, "train"])
    t = rows[split]
    pos, ori = column_array(t, "position"), column_array(t, "orientation")
    expected = {k: (q, pos[i], ori[i]) for i, (k, q) in enumerate(
        zip(t.column("key").to_pylist(), t.column("seq").to_pylist(), strict=True))}
    return expected, rows["train"]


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
