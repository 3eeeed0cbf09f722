"""Exported model files: size and CPU latency against eager PyTorch, in one run.

    python bench/export_latency.py [--presets tiny paper] [--scenes 7] [--iters 20]

Random weights (latency and size do not depend on the values). Each preset's model is built,
exported to .pt2 and .onnx (when the `export` extra is installed) and timed at batch 1 on
uint8 input through the same UInt8Model wrapper; eager PyTorch in the same process is the
baseline, so the ratios hold on a noisy machine. Prints a Markdown table.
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


def _median_ms(fn, x, iters: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn(x)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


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

    base = _median_ms(eager, x, iters)
    params = sum(p.numel() for p in model.parameters())
    rows = [{"preset": name, "format": "eager PyTorch", "mb": params * 4 / 2**20, "ms": base}]
    formats = ["pt2"]
    if all(importlib.util.find_spec(m) for m in ("onnx", "onnxscript", "onnxruntime")):
        formats.append("onnx")
    for fmt in formats:
        t = time.perf_counter()
        path = export_model(model, cfg, names, fmt, tmp / f"{name}.{fmt}")
        export_s = time.perf_counter() - t
        loaded = load_exported(path)
        xin = x.numpy() if fmt == "onnx" else x
        ms = _median_ms(loaded.run, xin, iters)
        rows.append({"preset": name, "format": fmt, "mb": path.stat().st_size / 2**20, "ms": ms,
                     "export_s": export_s})
    for r in rows:
        r["ratio"] = r["ms"] / base
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    ap.add_argument("--scenes", type=int, default=7)
    ap.add_argument("--iters", type=int, default=20)
    args = ap.parse_args()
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
