"""Training-step and inference time of msapr's MS-Transformer against the reference's, one run.

    python bench/model_speed.py --preset reference-7scenes [--rounds 5] [--json]

The baseline is the same architecture built the reference implementation's way
(``bench/reference_model.py``: ``efficientnet_pytorch`` backbone running the whole network,
``nn.MultiheadAttention`` DETR layers, one dropout rate 0.1 for everything). Every
configuration is timed in the same process, interleaved round by round (one step of each per
round), and each ratio is the median over rounds of the two times of the same round, so load
that comes and goes on a shared machine cancels out as far as it can; report the ratios.

* training step: batch 8 (``--batch``), 224x224 (``--size``), forward + loss + backward +
  Adam step (lr 1e-4, eps 1e-10, weight decay 1e-4), random weights and images, median over
  rounds after ``--warmup`` rounds;
* ``exact``: msapr with every setting as the reference (attention dropout 0.1, fp32);
* fast variants: attention dropout 0, bf16 autocast (where the CPU has bf16 units); the
  fastest is reported as ``train_step_fast_s`` (msapr's backbone is channels-last in all);
* ``--fp16``, ``--compile`` add rows timed in the same rounds (never chosen as the fast
  variant): ``attn0_fp16``, fp16 autocast with a ``torch.amp.GradScaler`` as
  ``train.amp=fp16`` runs; ``attn0_compile``, the model under ``torch.compile`` as
  ``train.compile=true`` (the warmup rounds take the compilation);
* scenes: the fast configuration with 4 and with 64 scenes;
* inference (timed first, in the fresh process; see ``main``): eval mode, one image,
  ``torch.inference_mode``: ``infer_b1_s`` as ``msapr eval`` and ``msapr predict`` run by
  default (fp32, BatchNorm folded into the convolutions and activations fused into them by
  ``msapr.model.inference.for_inference``), and the fastest variant as ``infer_b1_fast_s``
  (bf16 weights where the CPU has bf16 units: ``--precision bf16``).

The last line of ``--json`` output is one JSON object (keys listed in ``docs/model.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from msapr.config.run import preset
from msapr.model import PoseLoss, build_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_model import ReferenceMSTransformer


def cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in flags for f in ("amx_bf16", "avx512_bf16"))


class Config:
    """One timed configuration: a model, its optimiser and how a step runs."""

    def __init__(self, name, model, step, settings):
        self.name, self.model, self.step, self.settings = name, model, step, settings
        self.times: list[float] = []

    def run(self):
        t = time.perf_counter()
        self.step()
        self.times.append(time.perf_counter() - t)

    @property
    def median(self) -> float:
        return statistics.median(self.times)

    def ratio(self, base: Config) -> float:
        """Median over rounds of this config's time / ``base``'s time in the same round:
        robust to load that changes between rounds."""
        return statistics.median(t / b for t, b in zip(self.times, base.times, strict=True))


def _adam(params):
    return torch.optim.Adam(params, lr=1e-4, eps=1e-10, weight_decay=1e-4)


def reference_train(num_scenes, mcfg, batch):
    torch.manual_seed(0)
    model = ReferenceMSTransformer(
        num_scenes, mcfg.d_model, mcfg.nhead, mcfg.enc_layers_position, mcfg.dec_layers_position,
        mcfg.enc_layers_orientation, mcfg.dec_layers_orientation, mcfg.dim_feedforward,
        mcfg.dropout).train()
    s_x, s_q = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.full((1,), -3.0))
    opt = _adam([*model.parameters(), s_x, s_q])
    mean = torch.tensor(mcfg.normalize_mean).view(1, 3, 1, 1)
    std = torch.tensor(mcfg.normalize_std).view(1, 3, 1, 1)
    images = (batch["image"] - mean) / std  # the reference normalises in its data loader

    def step():
        res = model(images, batch["scene"])
        pose = res["pose"]
        l_x = torch.norm(batch["position"] - pose[:, :3], dim=1).mean()
        l_q = torch.norm(batch["orientation"] - F.normalize(pose[:, 3:], dim=1), dim=1).mean()
        loss = (l_x * torch.exp(-s_x) + s_x + l_q * torch.exp(-s_q) + s_q
                + F.nll_loss(res["scene_log_distr"], batch["scene"]))
        opt.zero_grad()
        loss.backward()
        opt.step()

    return model, step


def msapr_train(run_cfg, num_scenes, batch, *, amp=None, compiled=False, **model_kw):
    """msapr's training step; ``amp``: the autocast dtype (``None``: fp32), float16 stepping
    through a gradient scaler as ``train.amp=fp16``; ``compiled``: the model under
    ``torch.compile`` as ``train.compile=true``."""
    torch.manual_seed(0)
    mcfg = dataclasses.replace(run_cfg.model, backbone_weights="none", **model_kw)
    model = build_model(mcfg, num_scenes, load_backbone_weights=False).train()
    crit = PoseLoss(run_cfg.loss)
    opt = _adam([*model.parameters(), *crit.parameters()])
    images = batch["image"]  # NCHW as the stream delivers; the backbone is channels-last
    scaler = torch.amp.GradScaler("cpu") if amp == torch.float16 else None
    net = torch.compile(model) if compiled else model

    def step():
        with torch.autocast("cpu", dtype=amp or torch.float32, enabled=amp is not None):
            out = net(images, scene=batch["scene"])
        out = {k: v.float() if v.is_floating_point() else v for k, v in out.items()}
        loss = crit(out, batch["position"], batch["orientation"], batch["scene"])["loss"]
        opt.zero_grad(set_to_none=True)
        if scaler is None:
            loss.backward()
            opt.step()
        else:
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()

    return model, step


def make_batch(b, size, num_scenes, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"image": torch.rand(b, 3, size, size, generator=g),
            "position": torch.randn(b, 3, generator=g),
            "orientation": F.normalize(torch.randn(b, 4, generator=g), dim=-1),
            "scene": torch.randint(0, num_scenes, (b,), generator=g)}


def inference_configs(run_cfg, num_scenes, size, bf16):
    from msapr.model.inference import FusedConvActivation, for_inference

    x = torch.rand(1, 3, size, size)
    mcfg = run_cfg.model
    torch.manual_seed(0)
    ref = ReferenceMSTransformer(
        num_scenes, mcfg.d_model, mcfg.nhead, mcfg.enc_layers_position, mcfg.dec_layers_position,
        mcfg.enc_layers_orientation, mcfg.dec_layers_orientation, mcfg.dim_feedforward,
        mcfg.dropout).eval()
    mean = torch.tensor(mcfg.normalize_mean).view(1, 3, 1, 1)
    std = torch.tensor(mcfg.normalize_std).view(1, 3, 1, 1)
    ours = build_model(dataclasses.replace(mcfg, backbone_weights="none"), num_scenes,
                       load_backbone_weights=False).eval()

    def infer(model, fn, amp=False):
        def step():
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16,
                                                        enabled=amp):
                fn(model)
        return step

    def run(m):
        return m(x)

    def fused(model):
        return "fused" if any(isinstance(m, FusedConvActivation) for m in model.modules()) else "no"

    folded = for_inference(ours)
    configs = [
        Config("reference", ref, infer(ref, lambda m: m((x - mean) / std)), {}),
        Config("msapr", folded, infer(folded, run),
               {"dtype": "fp32", "batchnorm": "folded", "activations": fused(folded),
                "as": "msapr eval/predict"}),
        Config("msapr_unfolded", ours, infer(ours, run), {"dtype": "fp32"}),
    ]
    if bf16:
        half = for_inference(ours, torch.bfloat16)
        configs += [
            Config("msapr_bf16", half, infer(half, run),
                   {"dtype": "bf16 weights", "batchnorm": "folded", "activations": fused(half),
                    "as": "--precision bf16"}),
            Config("msapr_autocast", ours, infer(ours, run, amp=True),
                   {"dtype": "bf16 autocast"}),
        ]
    return configs


def time_inference(infer: list[Config], iters: int) -> None:
    for r in range(3 + iters):
        for c in (infer if r % 2 == 0 else infer[::-1]):
            c.run()
            if r < 3:
                c.times.clear()


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="reference-7scenes")
    ap.add_argument("--scenes", type=int, default=7)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds (median over them)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--infer-iters", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--infer-only", action="store_true", help="time single-image inference only")
    ap.add_argument("--fp16", action="store_true",
                    help="also time fp16 autocast with a gradient scaler (train.amp=fp16)")
    ap.add_argument("--compile", action="store_true",
                    help="also time the model under torch.compile (train.compile=true)")
    ap.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    run_cfg = preset(args.preset)
    bf16 = cpu_has_bf16()
    n = args.scenes
    batch = make_batch(args.batch, args.size, n)
    load_before = os.getloadavg()
    # Inference first, in the fresh process an `msapr eval` is: after the training runs the
    # C allocator keeps large blocks mapped (glibc raises its mmap threshold when big blocks
    # are freed), which spares the reference's explicit attention weights (8 x 784 x 784
    # floats per layer) their page faults, which shortens its batch-1 time.
    infer = inference_configs(run_cfg, n, args.size, bf16)
    time_inference(infer, args.infer_iters)
    if args.infer_only:
        for c in infer:
            print(f"  {c.name:<12} {c.median:8.4f} {min(c.times):8.4f}  {c.ratio(infer[0]):6.3f}x")
        return {c.name: c.ratio(infer[0]) for c in infer}
    for c in infer:
        c.model = c.step = None

    train = [
        Config("reference", *reference_train(n, run_cfg.model, batch),
               {"as": "the reference implementation"}),
        Config("exact", *msapr_train(run_cfg, n, batch),
               {"attn_dropout": run_cfg.model.attn_dropout, "dtype": "fp32"}),
        Config("attn0", *msapr_train(run_cfg, n, batch, attn_dropout=0.0),
               {"attn_dropout": 0.0, "dtype": "fp32"}),
    ]
    if bf16:
        train += [
            Config("attn0_bf16", *msapr_train(run_cfg, n, batch, amp=torch.bfloat16,
                                              attn_dropout=0.0),
                   {"attn_dropout": 0.0, "dtype": "bf16 autocast"}),
            Config("exact_bf16", *msapr_train(run_cfg, n, batch, amp=torch.bfloat16),
                   {"attn_dropout": run_cfg.model.attn_dropout, "dtype": "bf16 autocast"}),
        ]
    candidates = list(train[2:])  # the variants the fast configuration is chosen from
    if args.fp16:
        train.append(Config("attn0_fp16", *msapr_train(run_cfg, n, batch, amp=torch.float16,
                                                       attn_dropout=0.0),
                            {"attn_dropout": 0.0, "dtype": "fp16 autocast + GradScaler"}))
    if args.compile:
        train.append(Config("attn0_compile", *msapr_train(run_cfg, n, batch, compiled=True,
                                                          attn_dropout=0.0),
                            {"attn_dropout": 0.0, "dtype": "fp32", "as": "torch.compile"}))
    # Every other round in reverse order, so neither end of a round is favoured.
    for r in range(args.warmup + args.rounds):
        for c in (train if r % 2 == 0 else train[::-1]):
            c.run()
            if r < args.warmup:
                c.times.clear()
        print(f"round {r + 1}/{args.warmup + args.rounds}: "
              + ", ".join(f"{c.name} {c.times[-1]:.2f}s" if c.times else c.name for c in train),
              flush=True)
    ref = train[0].median
    fast = min(candidates, key=lambda c: c.ratio(train[0]))
    fast_kw = {"attn_dropout": fast.settings["attn_dropout"]}
    amp = torch.bfloat16 if fast.settings["dtype"] != "fp32" else None
    for c in train[2:]:
        if c is not fast:
            c.model = c.step = None  # free memory for the scene runs

    scenes = []
    for k in (4, 64):
        b = make_batch(args.batch, args.size, k, seed=1)
        scenes.append(Config(f"fast_{k}_scenes",
                             *msapr_train(run_cfg, k, b, amp=amp, **fast_kw),
                             {"scenes": k}))
    for r in range(args.warmup + args.rounds):
        for c in (scenes if r % 2 == 0 else scenes[::-1]):
            c.run()
            if r < args.warmup:
                c.times.clear()

    load_after = os.getloadavg()

    ours_infer = infer[1]
    fast_infer = min(infer[1:], key=lambda c: c.ratio(infer[0]))
    result = {
        "preset": args.preset, "batch": args.batch, "size": args.size, "scenes": n,
        "threads": torch.get_num_threads(), "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(), "cpu_bf16": bf16,
        "rounds": args.rounds, "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in load_after],
        "reference_train_step_s": round(ref, 4),
        "reference_infer_b1_s": round(infer[0].median, 5),
        "train_step_s": round(train[1].median, 4),
        "train_step_ratio": round(train[1].ratio(train[0]), 3),
        "train_step_fast_s": round(fast.median, 4),
        "train_step_fast_ratio": round(fast.ratio(train[0]), 3),
        "fast_settings": {k: v for k, v in fast.settings.items()},
        "infer_b1_s": round(ours_infer.median, 5),
        "infer_b1_ratio": round(ours_infer.ratio(infer[0]), 3),
        "infer_b1_fast_s": round(fast_infer.median, 5),
        "infer_b1_fast_ratio": round(fast_infer.ratio(infer[0]), 3),
        "infer_fast_settings": dict(fast_infer.settings),
        "train_variants_s": {c.name: round(c.median, 4) for c in train},
        "train_variants_min_s": {c.name: round(min(c.times), 4) for c in train},
        "train_variants_ratio": {c.name: round(c.ratio(train[0]), 3) for c in train},
        "infer_variants_s": {c.name: round(c.median, 5) for c in infer},
        "infer_variants_ratio": {c.name: round(c.ratio(infer[0]), 3) for c in infer},
        "scenes_4_step_s": round(scenes[0].median, 4),
        "scenes_64_step_s": round(scenes[1].median, 4),
        "scenes_64_vs_4": round(scenes[1].ratio(scenes[0]), 3),
    }
    width = max(len(c.name) for c in train + infer + scenes)
    print(f"\n{args.preset}, batch {args.batch}, {args.size}x{args.size}, {n} scenes, "
          f"{result['threads']} threads, load {load_before[0]:.1f} -> {load_after[0]:.1f}")
    print("training step (median s, min s, median per-round ratio to reference):")
    for c in train:
        print(f"  {c.name:<{width}} {c.median:8.3f} {min(c.times):8.3f}  "
              f"{c.ratio(train[0]):6.3f}x  {c.settings}")
    print("scenes (fast configuration):")
    for c in scenes:
        print(f"  {c.name:<{width}} {c.median:8.3f} {min(c.times):8.3f}  "
              f"{c.ratio(scenes[0]):6.3f}x")
    print("inference, batch 1 (median s, min s, ratio to reference):")
    for c in infer:
        print(f"  {c.name:<{width}} {c.median:8.4f} {min(c.times):8.4f}  "
              f"{c.ratio(infer[0]):6.3f}x  {c.settings}")
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
