"""Exported model files: size and CPU latency against eager PyTorch, in one run.

    python bench/export_latency.py [--presets tiny paper] [--scenes 7] [--iters 20]

Random weights (latency and size do not depend on the values). Each preset's model is built,
exported to .pt2 and .onnx (when the `export` extra is installed) and timed at batch 1 on
uint8 input through the same UInt8Model wrapper, with the same number of threads for torch
and onnxruntime; eager PyTorch in the same process is the baseline, so the ratios hold on a
noisy machine (on an oversubscribed one, use --threads 1: spinning OpenMP threads distort
multi-threaded timings). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import tempfile
import time
from pathlib import Path

import torch
from msapr.config.run import preset
from msapr.evaluate.export import UInt8Model, export_model, load_exported
from msapr.model import build_model


def _interleaved_ms(runs: dict, iters: int, warmup: int = 3) -> dict[str, float]:
    """Median ms per call of each ``name: (fn, x)``, timed round-robin so that load changes
    on a shared machine hit every runtime alike."""
    for fn, x in runs.values():
        for _ in range(warmup):
            fn(x)
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(iters):
        for name, (fn, x) in runs.items():
            t = time.perf_counter()
            fn(x)
            times[name].append(time.perf_counter() - t)
    return {name: 1000 * statistics.median(v) for name, v in times.items()}


def bench(name: str, scenes: int, iters: int, tmp: Path) -> list[dict]:
    cfg = preset(name)
    torch.manual_seed(0)
    model = build_model(cfg.model, scenes, load_backbone_weights=False).eval()
    names = [("bench", f"scene{i}") for i in range(scenes)]
    crop = cfg.augment.crop
    x = torch.randint(0, 256, (1, 3, crop, crop), dtype=torch.uint8)
    wrapper = UInt8Model(model).eval()

    def eager(images):
        with torch.inference_mode():
            return wrapper(images)

    params = sum(p.numel() for p in model.parameters())
    rows = {"eager PyTorch": {"mb": params * 4 / 2**20}}
    runs = {"eager PyTorch": (eager, x)}
    formats = ["pt2"]
    if all(importlib.util.find_spec(m) for m in ("onnx", "onnxscript", "onnxruntime")):
        formats.append("onnx")
    for fmt in formats:
        t = time.perf_counter()
        path = export_model(model, cfg, names, fmt, tmp / f"{name}.{fmt}")
        rows[fmt] = {"mb": path.stat().st_size / 2**20, "export_s": time.perf_counter() - t}
        loaded = load_exported(path, threads=torch.get_num_threads())
        runs[fmt] = (loaded.run, x.numpy() if fmt == "onnx" else x)
    ms = _interleaved_ms(runs, iters)
    base = ms["eager PyTorch"]
    return [{"preset": name, "format": k, **v, "ms": ms[k], "ratio": ms[k] / base}
            for k, v in rows.items()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    ap.add_argument("--scenes", type=int, default=7)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0,
                    help="torch and onnxruntime intra-op threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch 1, "
          f"{args.scenes} scenes, median of {args.iters}")
    print("| preset | runtime | file MiB | ms / image | vs eager | export s |")
    print("|---|---|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as d:
        for name in args.presets:
            for r in bench(name, args.scenes, args.iters, Path(d)):
                exp = f"{r['export_s']:.1f}" if "export_s" in r else ""
                size = f"{r['mb']:.1f}" + (" (fp32 params)" if r["format"].startswith("eager")
                                           else "")
                print(f"| {r['preset']} | {r['format']} | {size} | {r['ms']:.1f} | "
                      f"{r['ratio']:.2f} | {exp} |", flush=True)


if __name__ == "__main__":
    main()
