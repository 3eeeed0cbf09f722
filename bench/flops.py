"""How much of the machine's dense-GEMM rate msapr's MS-Transformer reaches, and where the
rest of the time goes; one process, on demand (not a test).

    python bench/flops.py [--threads N] [--rounds R] [--warmup W] [--quick] [--json]

Method:

* GEMM rate: ``torch.mm`` of square float32 matrices (``--gemm-sizes``) on the same threads,
  the best of ``--gemm-reps`` timed products after warm-up, ``2 n^3`` FLOPs each; measured
  before and after the workloads and the higher rate is the reference (a shared machine's
  load lowers one of them, never raises it).
* Workloads (the paper architecture, ``preset("paper").model``, random weights,
  ``--scenes`` scenes): the training step ``exact`` (every setting as the paper) and the
  recommended CPU configuration ``attn0`` (attention dropout 0, fp32; docs/model.md), both
  built by ``bench/model_speed.py``'s ``msapr_train`` (forward + PoseLoss + backward + Adam
  step), batch ``--batch``; inference at each ``--infer-batches`` in eval mode under
  ``torch.inference_mode`` with the model as ``msapr eval`` runs it
  (``msapr.model.inference.for_inference``, fp32). Inference runs first, in the fresh process
  an ``msapr eval`` is (model_speed explains why the order matters).
* FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` over one extra step. Its registry has
  no formula for three kernels these workloads run on a CPU, so the same formulas are added
  through ``custom_mapping``: PyTorch's fused CPU attention
  (``_scaled_dot_product_flash_attention_for_cpu`` and its backward) and oneDNN's fused
  convolution + activation (``mkldnn._convolution_pointwise``, ``for_inference``'s kernel).
  Each convolution's count is also split into depthwise (weight ``[C, 1, k, k]`` on a
  ``C``-channel input: groups == channels) and dense (everything else: stem, 1x1 expand,
  project and squeeze-excitation convolutions). A convolution's backward counts the
  forward's FLOPs once for the input gradient and once for the weight gradient, each where
  computed (``flop_counter``'s own formula drops the groups of the weight gradient, counting
  a depthwise one ``C`` times over). Counts are multiply-adds times 2 of the
  convolutions, matrix products and attention only; elementwise work, normalisation,
  activations and the optimiser count as 0 (the flop counter's convention), so a class's
  rate is defined for the four FLOP classes only.
* Time: the median of ``--rounds`` steps after ``--warmup`` (model_speed's ``Config``).
* Profile: ``torch.profiler`` (CPU activities, ``record_shapes``) over ``--profile-steps``
  steps, each event's *self* CPU time (its time less its children's), so the classes add up
  to the time the profiler saw in operators; the rest of the profiled wall time (Python,
  the autograd engine's glue outside its nodes, the profiler's own cost) is the row
  ``unattributed``. An event takes the class of its outermost enclosing compute operator
  (convolution, GEMM, attention, normalisation, activation), so a copy or reorder inside
  ``aten::conv2d`` or ``aten::linear`` counts as that operator's time; otherwise its own
  name's class; everything under the ``Optimizer.step``/``Optimizer.zero_grad`` labels (and
  any ``_foreach_*`` op) is ``optimizer``; autograd nodes' own bookkeeping is ``autograd``.
  Convolutions are split by the weight shape the profiler recorded for the outermost
  convolution event (``conv_unsplit`` where it recorded none).

What the profile cannot attribute: the profiler sees operators, not modules, so
msapr's sliced dropout attention (``exact``) shows as its ``bmm`` (class ``gemm``), softmax
(``attention``) and mask arithmetic (``elementwise``/``other``), while the fused kernel of
``attn0`` is one ``attention`` operator; a class's FLOPs and time then match by the same
operator names, which keeps each class's rate consistent. Self times are measured on the
calling thread (intra-op worker threads record no events; CPU backward runs on the calling
thread), include the profiler's per-event overhead, and come from other steps than the timed
ones, so the shares are of the profiled step, and a class's rate is its FLOPs over its
profiled time. ``--json`` prints one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch
import torch.utils.flop_counter as fc
from msapr.config.run import preset
from msapr.model import build_model
from msapr.model.inference import for_inference

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import Config, make_batch, msapr_train

CLASSES = ("conv_dense", "conv_depthwise", "conv_unsplit", "gemm", "attention", "norm",
           "activation", "elementwise", "data_movement", "optimizer", "autograd", "other")
FLOP_CLASSES = ("conv_dense", "conv_depthwise", "gemm", "attention")
COMPUTE = {"conv", "gemm", "attention", "norm", "activation"}  # classes that claim children

GEMM_OPS = {"mm", "addmm", "bmm", "baddbmm", "matmul", "linear", "addbmm", "_addmm_activation",
            "mv", "addmv", "dot", "einsum", "mkldnn_linear"}
ACTIVATION = re.compile(r"^(silu|gelu|sigmoid|relu|relu6|hardtanh|hardswish|hardsigmoid|tanh|"
                        r"threshold|elu|leaky_relu|softplus|mish)_?(backward)?$")
DATA_OPS = {"copy_", "cat", "permute", "contiguous", "clone", "to", "_to_copy", "transpose",
            "t", "view", "reshape", "expand", "flatten", "unsqueeze", "squeeze", "select",
            "slice", "narrow", "as_strided", "index_select", "stack", "split", "chunk",
            "empty_like", "empty", "empty_strided", "zeros", "zeros_like", "zero_", "fill_",
            "new_zeros", "new_empty", "unbind", "pad", "constant_pad_nd", "repeat", "resize_",
            "detach", "alias", "_unsafe_view", "unfold", "index", "gather", "scatter",
            "expand_as", "view_as", "split_with_sizes", "lift_fresh", "ones", "ones_like",
            "full", "arange", "_reshape_alias", "set_", "index_put_", "slice_backward",
            "select_backward", "contiguous_", "movedim", "unflatten", "roll", "flip"}
ELEMENTWISE_OPS = {"add", "add_", "mul", "mul_", "div", "div_", "sub", "sub_", "rsub", "neg",
                   "exp", "exp_", "pow", "sqrt", "rsqrt", "addcmul_", "addcdiv_", "lerp_",
                   "where", "clamp", "clamp_", "clamp_min", "sum", "mean", "norm",
                   "linalg_vector_norm", "abs", "sign", "bernoulli_", "dropout",
                   "native_dropout", "native_dropout_backward", "masked_fill", "masked_fill_",
                   "eq", "lt", "gt", "ge", "le", "ne", "mse_loss", "nll_loss_forward",
                   "nll_loss_backward", "nll_loss", "nll_loss_nd", "log_softmax",
                   "_log_softmax", "_log_softmax_backward_data", "reciprocal", "square",
                   "bitwise_and", "bitwise_right_shift", "__rshift__", "__and__", "remainder",
                   "floor_divide", "log", "logsumexp", "amax", "max", "min", "argmax",
                   "mul_out", "fmod", "random_", "uniform_", "normal_", "randint", "rand",
                   "sigmoid_", "sum_out", "addcmul", "lt_", "ge_", "cumsum", "expm1"}


def machine_info() -> dict:
    """Platform, CPU model (``/proc/cpuinfo``), torch version and threads."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"platform": platform.platform(), "cpu": model, "cpus": os.cpu_count(),
            "torch": torch.__version__, "threads": torch.get_num_threads()}


def gemm_rate(sizes: list[int], reps: int) -> dict[int, float]:
    """FLOP/s of ``torch.mm`` per square float32 size: best of ``reps`` after two warm-ups."""
    rates = {}
    g = torch.Generator().manual_seed(0)
    for n in sizes:
        a, b = torch.rand(n, n, generator=g), torch.rand(n, n, generator=g)
        c = torch.empty(n, n)
        for _ in range(2):
            torch.mm(a, b, out=c)
        best = float("inf")
        for _ in range(reps):
            t = time.perf_counter()
            torch.mm(a, b, out=c)
            best = min(best, time.perf_counter() - t)
        rates[n] = 2 * n ** 3 / best
    return rates


# ---- FLOP counting ----------------------------------------------------------------------

def _depthwise(x_shape, w_shape) -> bool:
    """Groups == channels: a ``[C, 1, k, k]`` weight on a ``C``-channel input."""
    return len(w_shape) == 4 and w_shape[1] == 1 and len(x_shape) == 4 and x_shape[1] == w_shape[0]


class ConvSplit:
    """Convolution FLOP formulas for ``FlopCounterMode(custom_mapping=...)`` that also add
    each call's count to ``flops["conv_depthwise"]`` or ``flops["conv_dense"]``."""

    def __init__(self):
        self.flops: dict[str, int] = defaultdict(int)

    def _formula(self, count, x_index: int, w_index: int):
        def raw(*args, out_val=None, **kwargs):
            flops = count(*args, out_val=out_val, **kwargs)
            x, w = args[x_index].shape, args[w_index].shape
            self.flops["conv_depthwise" if _depthwise(x, w) else "conv_dense"] += flops
            return flops
        raw._get_raw = True  # FlopCounterMode passes the tensors themselves
        return raw

    def mapping(self) -> dict:
        aten, registry = torch.ops.aten, fc.flop_registry
        out = {op: self._formula(registry[op], 0, 1)
               for op in (aten.convolution, aten._convolution, aten._slow_conv2d_forward)}
        out[aten.convolution_backward] = self._formula(_conv_backward_flop, 1, 2)
        pointwise = getattr(torch.ops.mkldnn, "_convolution_pointwise", None)
        if pointwise is not None:
            out[pointwise] = self._formula(_pointwise_conv_flop, 0, 1)
        return out


def _conv_backward_flop(grad_out, x, w, *args, out_val=None, **kwargs) -> int:
    """The input and the weight gradient each cost the forward's multiply-adds.
    ``flop_counter``'s own formula counts a grouped convolution's weight gradient ``groups``
    times over (it drops the groups), which would inflate the depthwise count."""
    mask = args[7] if len(args) >= 8 else kwargs.get("output_mask", [True, True, True])
    transposed = args[4] if len(args) >= 5 else False
    forward = fc.conv_flop_count(x.shape, w.shape, grad_out.shape, transposed=transposed)
    return forward * (int(bool(mask[0])) + int(bool(mask[1])))


def _pointwise_conv_flop(x, w, *args, out_val=None, **kwargs) -> int:
    return fc.conv_flop_count(x.shape, w.shape, out_val.shape)


def _sdpa_cpu_flop(q, k, v, *args, out_shape=None, **kwargs) -> int:
    return fc.sdpa_flop_count(q, k, v)


def _sdpa_cpu_backward_flop(grad_out, q, k, v, *args, out_shape=None, **kwargs) -> int:
    return fc.sdpa_backward_flop_count(grad_out, q, k, v)


def flop_mapping(split: ConvSplit) -> dict:
    """The formulas FlopCounterMode lacks for these CPU kernels, plus the convolution split."""
    aten = torch.ops.aten
    mapping = split.mapping()
    for name, formula in (("_scaled_dot_product_flash_attention_for_cpu", _sdpa_cpu_flop),
                          ("_scaled_dot_product_flash_attention_for_cpu_backward",
                           _sdpa_cpu_backward_flop)):
        if hasattr(aten, name):
            mapping[getattr(aten, name)] = formula
    return mapping


def flop_class(op_name: str) -> str:
    """The class of a flop counter operator (``aten.mm`` ...); convolutions are split apart."""
    name = op_name.split(".")[-1]
    if "scaled_dot_product" in name or "attention" in name:
        return "attention"
    if name in GEMM_OPS:
        return "gemm"
    return "conv" if "conv" in name else "other"


def count_flops(step) -> dict:
    """Total, per-operator and per-class FLOPs of one call of ``step``."""
    split = ConvSplit()
    with fc.FlopCounterMode(display=False, custom_mapping=flop_mapping(split)) as counter:
        step()
    per_op = {str(k): v for k, v in counter.get_flop_counts().get("Global", {}).items()}
    classes: dict[str, int] = defaultdict(int)
    for op, v in per_op.items():
        c = flop_class(op)
        if c != "conv":
            classes[c] += v
    classes.update(split.flops)
    return {"total": counter.get_total_flops(), "per_op": per_op, "classes": dict(classes)}


# ---- profile ----------------------------------------------------------------------------

def own_class(name: str) -> str:
    """The class an operator's name alone gives (``conv`` unsplit)."""
    if name.startswith(("Optimizer.step#", "Optimizer.zero_grad#")):
        return "optimizer"
    if name.startswith("autograd::") or name.endswith("Backward0") or "Backward" in name:
        return "autograd"
    op = name.split("::", 1)[-1]
    if op.startswith(("_foreach_", "_fused_adam")):
        return "optimizer"
    if re.search(r"conv(?!ert)", op):
        return "conv"
    if op in GEMM_OPS:
        return "gemm"
    if "scaled_dot_product" in op or "attention" in op or op in (
            "softmax", "_softmax", "_softmax_backward_data", "_safe_softmax"):
        return "attention"
    if any(k in op for k in ("batch_norm", "layer_norm", "group_norm")):
        return "norm"
    if ACTIVATION.match(op):
        return "activation"
    if op in DATA_OPS:
        return "data_movement"
    if op in ELEMENTWISE_OPS:
        return "elementwise"
    return "other"


def _conv_kind(event) -> str:
    shapes = event.input_shapes or []
    x_i, w_i = (1, 2) if "backward" in event.name else (0, 1)
    if len(shapes) <= w_i or len(shapes[w_i]) != 4:
        return "conv_unsplit"
    return "conv_depthwise" if _depthwise(shapes[x_i], shapes[w_i]) else "conv_dense"


def event_class(event) -> str:
    """Optimiser labels win; then the outermost enclosing compute operator; then the event's
    own name (see the module docstring)."""
    chain = []
    e = event
    while e is not None:
        chain.append(e)
        e = e.cpu_parent
    if any(own_class(a.name) == "optimizer" for a in chain):
        return "optimizer"
    for a in reversed(chain):
        c = own_class(a.name)
        if c in COMPUTE:
            return _conv_kind(a) if c == "conv" else c
    return own_class(event.name)


def profile(step, steps: int) -> dict:
    """Self CPU seconds per class and per operator over ``steps`` calls, per step."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        t = time.perf_counter()
        for _ in range(steps):
            step()
        wall = time.perf_counter() - t
    classes: dict[str, float] = defaultdict(float)
    ops: dict[str, list] = {}
    for e in prof.events():
        c = event_class(e)
        s = e.self_cpu_time_total / 1e6 / steps
        classes[c] += s
        entry = ops.setdefault(e.name, [c, 0.0])
        entry[1] += s
    top = sorted(((n, c, s) for n, (c, s) in ops.items()), key=lambda r: -r[2])
    return {"wall_s": wall / steps, "classes": dict(classes), "top_ops": top[:15]}


def class_table(prof: dict, flops: dict, gemm: float) -> dict:
    """Per class: self seconds, share of the profiled wall time, FLOPs, FLOP/s, fraction."""
    wall = prof["wall_s"]
    seen = sum(prof["classes"].values())
    rows = {}
    for c in (*CLASSES, "unattributed"):
        s = prof["classes"].get(c, 0.0) if c != "unattributed" else wall - seen
        f = flops["classes"].get(c, 0) if c in FLOP_CLASSES else 0
        if s == 0.0 and f == 0:
            continue
        rate = f / s if f and s > 0 else None
        rows[c] = {"self_s": round(s, 6), "share": round(s / wall, 4), "flops": f,
                   "flops_per_s": rate and round(rate),
                   "fraction_of_gemm": rate and round(rate / gemm, 4)}
    return rows


# ---- workloads --------------------------------------------------------------------------

def inference_workloads(run_cfg, scenes: int, size: int, batches: list[int]) -> list[Config]:
    """Eval-mode inference as ``msapr eval`` runs the model, one per batch size."""
    torch.manual_seed(0)
    mcfg = dataclasses.replace(run_cfg.model, backbone_weights="none")
    model = for_inference(build_model(mcfg, scenes, load_backbone_weights=False).eval())
    out = []
    for b in batches:
        x = torch.rand(b, 3, size, size, generator=torch.Generator().manual_seed(b))

        def step(x=x, grad_off=torch.inference_mode):
            with grad_off():
                model(x)
        c = Config(f"infer_b{b}", model, step,
                   {"batch": b, "as": "msapr eval (for_inference, fp32)"})
        # FlopCounterMode's module tracker fails under inference_mode; no_grad runs the
        # same kernels.
        c.count_step = lambda step=step: step(grad_off=torch.no_grad)
        out.append(c)
    return out


def train_workloads(run_cfg, scenes: int, batch: int, size: int) -> list[Config]:
    """model_speed's ``exact`` and ``attn0`` (the recommended CPU configuration) steps."""
    b = make_batch(batch, size, scenes)
    return [
        Config("train_exact", *msapr_train(run_cfg, scenes, b),
               {"attn_dropout": run_cfg.model.attn_dropout, "dtype": "fp32", "batch": batch}),
        Config("train_attn0", *msapr_train(run_cfg, scenes, b, attn_dropout=0.0),
               {"attn_dropout": 0.0, "dtype": "fp32", "batch": batch,
                "as": "recommended CPU configuration"}),
    ]


def measure(c: Config, args) -> dict:
    """FLOPs (one step), median time (after warm-up) and profile of one workload."""
    flops = count_flops(getattr(c, "count_step", c.step))
    for r in range(args.warmup + args.rounds):
        c.run()
        if r < args.warmup:
            c.times.clear()
    return {"flops": flops, "s": c.median, "profile": profile(c.step, args.profile_steps)}


def summarise(name: str, m: dict, gemm: float) -> dict:
    rate = m["flops"]["total"] / m["s"]
    return {f"{name}_flops": m["flops"]["total"], f"{name}_s": round(m["s"], 5),
            f"{name}_flops_per_s": round(rate), f"{name}_fraction_of_gemm": round(rate / gemm, 4)}


# ---- output -----------------------------------------------------------------------------

def print_report(info: dict, gemm: dict, results: dict, summary: dict, tables: dict) -> None:
    print(f"\n{info['cpu']}, {info['threads']} threads, torch {info['torch']}, "
          f"load {info['loadavg_before'][0]:.1f} -> {info['loadavg_after'][0]:.1f}")
    print("GEMM (torch.mm fp32, best rep):  " + ",  ".join(
        f"n={n}: {r / 1e9:.1f} GFLOP/s" for n, r in gemm.items())
        + f"   reference {summary['gemm_flops_per_s'] / 1e9:.1f} GFLOP/s")
    print(f"\n{'workload':<13} {'GFLOP':>9} {'median s':>10} {'GFLOP/s':>9} {'of GEMM':>8}")
    for name in results:
        print(f"{name:<13} {summary[f'{name}_flops'] / 1e9:9.2f} {summary[f'{name}_s']:10.4f} "
              f"{summary[f'{name}_flops_per_s'] / 1e9:9.1f} "
              f"{summary[f'{name}_fraction_of_gemm']:8.1%}")
    for name, rows in tables.items():
        p = results[name]["profile"]
        print(f"\n{name}: profiled step {p['wall_s']:.4f} s (self CPU time by class)")
        print(f"  {'class':<15} {'self s':>9} {'share':>7} {'GFLOP':>9} {'GFLOP/s':>9} "
              f"{'of GEMM':>8}")
        for c, r in sorted(rows.items(), key=lambda kv: -kv[1]["self_s"]):
            rate = f"{r['flops_per_s'] / 1e9:9.1f}" if r["flops_per_s"] else f"{'-':>9}"
            frac = f"{r['fraction_of_gemm']:8.1%}" if r["fraction_of_gemm"] else f"{'-':>8}"
            print(f"  {c:<15} {r['self_s']:9.4f} {r['share']:7.1%} {r['flops'] / 1e9:9.2f} "
                  f"{rate} {frac}")
        print("  top operators (self s, class): " + "; ".join(
            f"{n} {s:.4f} {c}" for n, c, s in p["top_ops"][:6]))


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--rounds", type=int, default=5, help="timed steps (median over them)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--profile-steps", type=int, default=2)
    ap.add_argument("--scenes", type=int, default=7)
    ap.add_argument("--batch", type=int, default=8, help="training batch")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--infer-batches", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--gemm-sizes", type=int, nargs="+", default=[1024, 2048])
    ap.add_argument("--gemm-reps", type=int, default=5)
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: batch 2, 112 px, inference batches 1 and 4, one round")
    ap.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    args = ap.parse_args(argv)
    if args.quick:
        args.batch, args.size, args.infer_batches = 2, 112, [1, 4]
        args.rounds, args.warmup, args.profile_steps = 1, 1, 1
        args.gemm_sizes, args.gemm_reps = [256, 512], 3
    return args


def main(argv=None) -> dict:
    args = parse(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    info = machine_info() | {"loadavg_before": [round(x, 2) for x in os.getloadavg()]}
    run_cfg = preset("paper")
    gemm_before = gemm_rate(args.gemm_sizes, args.gemm_reps)
    results = {}
    for c in inference_workloads(run_cfg, args.scenes, args.size, args.infer_batches):
        results[c.name] = measure(c, args) | {"settings": c.settings}
    for c in train_workloads(run_cfg, args.scenes, args.batch, args.size):
        results[c.name] = measure(c, args) | {"settings": c.settings}
        c.model = c.step = None  # free the model and optimiser before the next one
    gemm_after = gemm_rate(args.gemm_sizes, args.gemm_reps)
    info["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    gemm = {n: max(gemm_before[n], gemm_after[n]) for n in args.gemm_sizes}
    ref = max(gemm.values())
    summary = {"gemm_flops_per_s": round(ref),
               "gemm_by_size": {str(n): round(r) for n, r in gemm.items()},
               "gemm_before": {str(n): round(r) for n, r in gemm_before.items()},
               "gemm_after": {str(n): round(r) for n, r in gemm_after.items()}}
    tables = {}
    for name, m in results.items():
        summary |= summarise(name, m, ref)
        tables[name] = class_table(m["profile"], m["flops"], ref)
    result = {**info, "preset": "paper", "scenes": args.scenes, "batch": args.batch,
              "size": args.size, "infer_batches": args.infer_batches, "rounds": args.rounds,
              "warmup": args.warmup, "profile_steps": args.profile_steps, "quick": args.quick,
              **summary,
              "settings": {n: m["settings"] for n, m in results.items()},
              "profile": {n: {"profiled_step_s": round(results[n]["profile"]["wall_s"], 5),
                              "classes": rows,
                              "top_ops": [[o, c, round(s, 6)]
                                          for o, c, s in results[n]["profile"]["top_ops"]]}
                          for n, rows in tables.items()},
              "flops_by_op": {n: m["flops"]["per_op"] for n, m in results.items()}}
    print_report(info, gemm, results, summary, tables)
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
