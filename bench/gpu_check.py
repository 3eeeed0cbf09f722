"""GPU check: the `paper-7scenes` recipe on rendered data at 224 px, on CUDA, fp32, bf16 and
fp16 (with its gradient scaler, as ``train.amp=fp16``).

    python bench/gpu_check.py [--work DIR] [--steps 200] [--warmup 20] [--workers 4] [--json]

Renders a small 7Scenes-layout dataset (4 scenes, 300x225), packs it, and trains the recipe's
model (B0 with random weights: no weight file is read) through the real loop's pieces: the
stream with its workers, the augmentation on the GPU, the loss and Adam. For each precision
it reports images/s, the mean step time (synchronised), the loader wait per step (how long
the step waited for its batch: 0 means the GPU never starved), the peak GPU memory and, for
fp16, the steps its scaler skipped (the warmup's too).
A few minutes on one GPU. Without CUDA it says so and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from msapr.config.run import preset
from msapr.config.structured import merge
from msapr.model import PoseLoss, build_model
from msapr.pipeline.augment import Augmenter
from msapr.pipeline.pack import PackOptions, pack
from msapr.synth import write_dataset
from msapr.train import distributed
from msapr.train.loop import train_stream
from msapr.train.step import (
    PoseTask,
    amp_dtype,
    build_optimizer,
    build_scaler,
    to_device,
    train_one_step,
)


def run(packs: list[Path], amp: str, steps: int, warmup: int, workers: int) -> dict:
    cfg = merge(preset("paper-7scenes"), {
        "model": {"backbone_weights": "none"}, "data": {"scenes": [], "workers": workers},
        "train": {"amp": amp}})
    env = distributed.DistEnv()
    device = torch.device("cuda")
    torch.manual_seed(0)
    stream = train_stream(cfg, packs, env)
    model = build_model(cfg.model, len(stream.scenes), load_backbone_weights=False)
    task = PoseTask(model, PoseLoss(cfg.loss)).to(device).to(memory_format=torch.channels_last)
    optimizer = build_optimizer(list(task.parameters()), cfg.train)
    augment = Augmenter(cfg.augment, train=True)
    dtype, scaler = amp_dtype(cfg.train), build_scaler(cfg.train, device)
    skipped = torch.zeros((), device=device)
    batches = iter(stream.loader())
    torch.cuda.reset_peak_memory_stats(device)
    waits, times = [], []
    task.train()
    for step in range(1, warmup + steps + 1):
        t0 = time.perf_counter()
        raw = next(batches)
        t1 = time.perf_counter()
        batch = augment(to_device(raw, device), step=step, seed=0)
        batch["image"] = batch["image"].contiguous(memory_format=torch.channels_last)
        names, values = train_one_step(task, optimizer, batch, step=step, amp=dtype,
                                       check=False, scaler=scaler)
        if scaler is not None:
            skipped += values[names.index("skipped_steps")]
        torch.cuda.synchronize(device)
        t2 = time.perf_counter()
        if step > warmup:
            waits.append(t1 - t0)
            times.append(t2 - t0)
    total = sum(times)
    return {"amp": amp, "steps": steps, "batch_size": cfg.train.batch_size,
            "images_per_s": steps * cfg.train.batch_size / total,
            "step_ms": 1000 * total / steps, "loader_wait_ms_per_step": 1000 * sum(waits) / steps,
            "peak_memory_gib": torch.cuda.max_memory_allocated(device) / 2**30,
            "skipped_steps": int(skipped.item())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; run it on a machine with a GPU", file=sys.stderr)
        sys.exit(2)
    work = args.work or Path(tempfile.mkdtemp(prefix="msapr-gpu-check-"))
    data = work / "data"
    if not (work / "pack" / "scenes.parquet").exists():
        write_dataset(data, layout="7scenes", scenes=4, train_seqs=2, test_seqs=1, frames=60,
                      size=(300, 225), seed=0)
        pack(work / "pack", [str(data)], PackOptions(resize_short=256))
    results = {"device": torch.cuda.get_device_name(0), "torch": torch.__version__,
               "runs": [run([work / "pack"], amp, args.steps, args.warmup, args.workers)
                        for amp in ("none", "bf16", "fp16")]}
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(f"{results['device']}, torch {results['torch']}, paper-7scenes at 224, batch 8")
    for r in results["runs"]:
        name = "fp32" if r["amp"] == "none" else r["amp"]
        print(f"  {name}: {r['images_per_s']:.0f} img/s, "
              f"step {r['step_ms']:.1f} ms, loader wait {r['loader_wait_ms_per_step']:.2f} "
              f"ms/step, peak memory {r['peak_memory_gib']:.2f} GiB, "
              f"{r['skipped_steps']} steps skipped")


if __name__ == "__main__":
    main()
