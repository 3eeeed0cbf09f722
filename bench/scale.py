"""How msapr's costs grow with the number of scenes and frames, and the one that need not.

    python bench/scale.py --work DIR [--scenes 10,100,1000] [--frames 100] [--json]
                          [--model-scenes 7,11,100,1000] [--shortlist 8] [--rounds 3]

Data side, for each scene count S (a 7Scenes-layout dataset of S rooms x ``--frames`` frames:
two training sequences of 40% each and one test sequence of 20%, 160x120 PNGs hard-linked
from a few rendered frames, so the disk holds little and every command reads real files):

* ``pack``: ``msapr.pack`` in this process, wall seconds and milliseconds per frame;
* ``inspect``, ``verify``, ``train --dry-run`` (``tiny``): each a fresh ``msapr`` process,
  wall seconds including the interpreter's start-up, which the light-commands section of
  bench/RESULTS.md measures alone;
* ``stream``: a training stream over the pack (``tiny``'s view and batch of 16, the
  preset's loader workers): seconds to the first batch, then milliseconds per batch over the
  next ``--batches`` (the per-batch overhead at this scale: tiny images, so the pipeline's
  own cost shows, not decoding);
* ``eval``: ``msapr eval`` of a one-step ``tiny`` checkpoint of all S scenes (with
  ``model.scene_shortlist`` so the model's share stays small) on the test split: the
  command's wall seconds less the model's forward time (the report's
  ``runtime.ms_per_image_batch`` times the test images), the time eval spends on
  everything else (manifests, matching, baselines, nearest training poses, the report),
  also per test image.

Model side, for each scene count N of ``--model-scenes``: the paper's architecture
(``preset("paper").model``, random weights, attention dropout 0, fp32), the training step at
batch 8 and 224 px (forward, loss, backward, Adam) and batch-1 inference (eval mode,
``msapr.model.inference.for_inference``), exact (``model.scene_shortlist=0``) and with a
shortlist of ``--shortlist`` K scenes. Medians over ``--rounds`` after one warm-up round,
configurations interleaved within each round; every time is also given as a ratio to the
same configuration's time at the smallest N.

The last line of ``--json`` output is one JSON object; ``--plot FILE`` (default
``bench/scale.png`` beside this script when ``--json`` is given) draws both sides.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pack_speed
from flops import machine_info
from model_speed import Config, make_batch, msapr_train

HERE = Path(__file__).resolve().parent


def build_source(root: Path, scenes: int, frames: int) -> Path:
    """A 7Scenes-layout dataset of ``scenes`` rooms x ``frames`` frames of 160x120 PNG (seq-01,
    seq-02 training, 40% each; seq-03 test, 20%) from 24 rendered frames of one scene."""
    train = frames * 2 // 5
    return pack_speed.build_source(root, scenes, frames, 24, size=(160, 120),
                                   counts=(train, train, frames - 2 * train))


def msapr_cli(*args: str) -> tuple[float, str]:
    """Wall seconds and stdout of one ``msapr`` process (an error is fatal: a bench of a
    failing command measures nothing)."""
    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "msapr.cli", *args], capture_output=True,
                          text=True)
    wall = time.perf_counter() - t
    if done.returncode:
        sys.exit(f"msapr {' '.join(args)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return wall, done.stdout


def stream_cost(pack_dir: Path, batches: int) -> dict[str, float]:
    """Seconds to a training stream's first batch, then ms per batch over ``batches`` more."""
    from msapr.config.run import preset
    from msapr.pipeline.stream import SceneStream
    from msapr.pipeline.stream_spec import StreamSpec, StreamView

    run = preset("tiny")
    t = time.perf_counter()
    stream = SceneStream([pack_dir], run.data, StreamSpec(
        batch_size=run.train.batch_size, mode="infinite",
        view=StreamView.from_augment(run.augment, train=True)), rank=0, world_size=1,
        pin_memory=False)
    it = iter(stream.loader())
    next(it)
    first = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(batches):
        next(it)
    per_batch = (time.perf_counter() - t) / batches
    del it
    return {"stream_first_batch_s": first, "stream_ms_per_batch": 1000 * per_batch}


def eval_cost(work: Path, pack_dir: Path, shortlist: int) -> dict[str, float]:
    """``msapr eval``'s time outside the model, from a one-step ``tiny`` run of all scenes."""
    run = work / "run"
    shutil.rmtree(run, ignore_errors=True)
    msapr_cli("train", "--preset", "tiny", "--data", str(pack_dir), "--out", str(run),
              "--quiet", "--set", "train.steps=1", "--set", "train.val_every=0",
              "--set", "data.val_fraction=0", "--set", "train.fit_temperature=false",
              "--set", "model.backbone_weights=none",
              "--set", f"model.scene_shortlist={shortlist}")
    report = work / "report"
    shutil.rmtree(report, ignore_errors=True)
    wall, _ = msapr_cli("eval", str(run / "last.pt"), "--data", str(pack_dir), "--out",
                        str(report), "--no-plots", "--timing-images", "0", "--quiet")
    data = json.loads((report / "report.json").read_text())
    runtime, n = data["runtime"], data["overall"]["n"]
    # The report times every batch but the first (warm-up); that rate covers all images.
    model_s = runtime["ms_per_image_batch"] * n / 1000
    return {"eval_s": wall, "eval_model_s": model_s, "eval_other_s": wall - model_s,
            "eval_other_ms_per_image": 1000 * (wall - model_s) / n, "eval_images": n}


def data_side(work: Path, scenes: int, frames: int, batches: int, shortlist: int) -> dict:
    from msapr.pipeline.pack import PackOptions, pack

    src = build_source(work, scenes, frames)
    pack_dir = work / f"pack-{scenes}x{frames}"
    shutil.rmtree(pack_dir, ignore_errors=True)
    t = time.perf_counter()
    pack(pack_dir, [str(src)], PackOptions())
    pack_s = time.perf_counter() - t
    row = {"scenes": scenes, "frames": scenes * frames, "pack_s": pack_s,
           "pack_ms_per_frame": 1000 * pack_s / (scenes * frames)}
    row["inspect_s"], _ = msapr_cli("inspect", str(pack_dir))
    row["verify_s"], _ = msapr_cli("verify", str(pack_dir))
    row["dry_run_s"], _ = msapr_cli("train", "--preset", "tiny", "--data", str(pack_dir),
                                    "--out", str(work / "dry"), "--dry-run")
    row |= stream_cost(pack_dir, batches)
    row |= eval_cost(work / f"eval-{scenes}", pack_dir, shortlist)
    shutil.rmtree(pack_dir)
    return row


def model_configs(counts: list[int], shortlist: int, batch: int, size: int) -> list[Config]:
    """model_speed's timed configurations, a training step and batch-1 inference per scene
    count, exact and with the shortlist (``settings["scenes"]``: the count)."""
    from msapr.config.run import preset
    from msapr.model import build_model
    from msapr.model.inference import for_inference

    run = preset("paper")
    configs = []
    for n in counts:
        for name, k in (("exact", 0), (f"shortlist{shortlist}", shortlist)):
            data = make_batch(batch, size, n)
            net, step = msapr_train(run, n, data, attn_dropout=0.0, scene_shortlist=k)
            configs.append(Config(f"train_{name}", net, step, {"scenes": n}))
            torch.manual_seed(0)
            mcfg = dataclasses.replace(run.model, backbone_weights="none", attn_dropout=0.0,
                                       scene_shortlist=k)
            model = for_inference(build_model(mcfg, n, load_backbone_weights=False).eval())
            x = torch.rand(1, 3, size, size)

            def infer(model=model, x=x):
                with torch.inference_mode():
                    model(x)

            configs.append(Config(f"infer_b1_{name}", model, infer, {"scenes": n}))
    return configs


def model_side(counts: list[int], shortlist: int, rounds: int, batch: int, size: int
               ) -> list[dict]:
    configs = model_configs(counts, shortlist, batch, size)
    for r in range(1 + rounds):
        for c in (configs if r % 2 else configs[::-1]):
            c.run()
            if r == 0:
                c.times.clear()
    base = {c.name: c for c in configs if c.settings["scenes"] == min(counts)}
    return [{"config": c.name, "scenes": c.settings["scenes"], "seconds": c.median,
             "ratio_to_fewest": c.ratio(base[c.name])} for c in configs]


def plot(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    data = result["data"]
    s = [r["scenes"] for r in data]
    for key, label in (("pack_s", "pack"), ("inspect_s", "inspect"), ("verify_s", "verify"),
                       ("dry_run_s", "train --dry-run"), ("stream_first_batch_s",
                                                          "stream: first batch"),
                       ("eval_other_s", "eval outside the model")):
        a.plot(s, [r[key] for r in data], marker="o", label=label)
    a.set(xscale="log", yscale="log", xlabel=f"scenes ({data[0]['frames'] // s[0]} frames each)",
          ylabel="seconds", title="data commands")
    a.legend(fontsize=8)
    for name in sorted({r["config"] for r in result["model"]}):
        rows = [r for r in result["model"] if r["config"] == name]
        b.plot([r["scenes"] for r in rows], [r["seconds"] for r in rows], marker="o",
               linestyle="-" if "exact" in name else "--", label=name)
    b.set(xscale="log", yscale="log", xlabel="scenes", ylabel="seconds",
          title="paper model at 224 px: train step, batch-1 inference")
    b.legend(fontsize=8)
    fig.suptitle(result["machine"], fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def machine() -> str:
    """One line for the plot and the JSON, from :func:`flops.machine_info`."""
    m = machine_info()
    return f"{m['cpu']}, {m['cpus']} CPUs, torch {m['torch']}, {m['threads']} threads"


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--scenes", type=_ints, default=[10, 100, 1000])
    ap.add_argument("--frames", type=int, default=100, help="frames per scene")
    ap.add_argument("--batches", type=int, default=50, help="stream batches timed")
    ap.add_argument("--model-scenes", type=_ints, default=[7, 11, 100, 1000])
    ap.add_argument("--shortlist", type=int, default=8, help="K of model.scene_shortlist")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--skip-data", action="store_true")
    ap.add_argument("--skip-model", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--plot", type=Path, default=None)
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine(), "shortlist": a.shortlist, "data": [], "model": []}
    if not a.skip_data:
        for s in a.scenes:
            row = data_side(a.work, s, a.frames, a.batches, a.shortlist)
            result["data"].append(row)
            print(" ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                           for k, v in row.items()), flush=True)
    if not a.skip_model:
        result["model"] = model_side(a.model_scenes, a.shortlist, a.rounds, a.batch, a.size)
        for r in result["model"]:
            print(f"{r['config']:>20} {r['scenes']:>5} scenes  {r['seconds']:.3f} s  "
                  f"x{r['ratio_to_fewest']:.2f}", flush=True)
    out = a.plot or (HERE / "scale.png" if a.json else None)
    if out is not None and result["data"] and result["model"]:
        plot(result, out)
    if a.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
