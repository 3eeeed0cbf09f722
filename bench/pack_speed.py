"""How fast `msapr pack` is against the per-image work it cannot avoid.

Builds a synthetic 7Scenes-layout dataset of 640x480 PNGs (``--unique`` frames rendered by
`msapr synth`, reused across scenes, sequences and frames so that rendering does not
dominate the run; decoding cost is per file, whatever its content), then in one process:

1. raw: read + decode + resize (short side 256) + JPEG-encode every image, one after another
   (:func:`msapr.pipeline.encode.encode_file`, the exact work a pack worker does);
2. pack: the whole ``pack()`` (read the dataset, plan, encode in the pool, hash, write tars,
   manifests, registry, commit) with 1 and with 2 workers, into a fresh directory each time.

Reports images/s and the ratio ``pack time / (images x raw time per image / workers)``; the
target is <= 1.25 (tar, hashing, manifests and process overheads within 25%). Each number is
the best of ``--repeats`` runs, measured alternately, since shared machines are noisy.

    python bench/pack_speed.py --frames 40 --repeats 3
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path


def build_source(root: Path, scenes: int, frames: int, unique: int,
                 size: tuple[int, int] = (640, 480),
                 counts: tuple[int, int, int] | None = None) -> Path:
    """A 7Scenes-layout dataset: ``scenes`` scenes x 3 sequences (2 train, 1 test) of
    ``counts`` frames (default ``frames`` each) of ``size`` PNG, images and poses reused from
    ``unique`` rendered frames (hard links for the images)."""
    from msapr.synth import write_dataset

    counts = counts or (frames, frames, frames)
    default = size == (640, 480) and counts == (frames, frames, frames)
    rendered = root / ("rendered" if size == (640, 480) else f"rendered-{size[0]}x{size[1]}")
    if not rendered.exists():
        write_dataset(rendered, layout="7scenes", scenes=1, train_seqs=1, test_seqs=1,
                      frames=unique, size=size, seed=0)
    scene0 = sorted(p for p in rendered.iterdir() if p.is_dir())[0]
    pngs = sorted((scene0 / "seq-01").glob("*.color.png"))
    poses = sorted((scene0 / "seq-01").glob("*.pose.txt"))
    src = root / (f"7scenes-{scenes}x3x{frames}" if default else
                  f"7scenes-{scenes}x{'-'.join(map(str, counts))}-{size[0]}x{size[1]}")
    if src.exists():
        return src
    tmp = root / f".{src.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    for s in range(scenes):
        scene = tmp / f"room{s:02d}"
        for q in range(1, 4):
            seq = scene / f"seq-{q:02d}"
            seq.mkdir(parents=True)
            for f in range(counts[q - 1]):
                i = (s * sum(counts) + sum(counts[:q]) + f) % len(pngs)
                os.link(pngs[i], seq / f"frame-{f:06d}.color.png")
                shutil.copy(poses[i], seq / f"frame-{f:06d}.pose.txt")
        (scene / "TrainSplit.txt").write_text("sequence1\nsequence2\n")
        (scene / "TestSplit.txt").write_text("sequence3\n")
    tmp.rename(src)
    return src


def _cpu() -> tuple[float, float]:
    """CPU seconds of this process and of its finished (reaped) children."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def raw_seconds(paths: list[Path], spec) -> tuple[float, float, float]:
    """(wall, CPU of this process, 0) for encoding every image here, one after another."""
    from msapr.pipeline.encode import Encoded, encode_file

    c0, t0 = _cpu(), time.perf_counter()
    for p in paths:
        assert isinstance(encode_file(str(p), None, spec), Encoded)
    c1 = _cpu()
    return time.perf_counter() - t0, c1[0] - c0[0], 0.0


def pack_seconds(src: Path, work: Path, workers: int) -> tuple[float, float, float]:
    """(wall, CPU of this process, CPU of the pool's workers) of one whole pack()."""
    from msapr.pipeline.pack import PackOptions, pack

    out = work / f"pack-w{workers}"
    shutil.rmtree(out, ignore_errors=True)
    c0, t0 = _cpu(), time.perf_counter()
    pack(out, [str(src)], PackOptions(workers=workers))
    wall, c1 = time.perf_counter() - t0, _cpu()
    shutil.rmtree(out)
    return wall, c1[0] - c0[0], c1[1] - c0[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=40, help="frames per sequence (3 sequences)")
    ap.add_argument("--unique", type=int, default=12, help="distinct rendered frames")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "msapr-bench")
    args = ap.parse_args()

    from msapr.pipeline.encode import EncodeSpec
    from msapr.pipeline.pack import PackOptions

    args.work.mkdir(parents=True, exist_ok=True)
    src = build_source(args.work, args.scenes, args.frames, args.unique)
    paths = sorted(src.rglob("*.color.png"))
    n = len(paths)
    spec = PackOptions().spec  # the defaults: short side 256, JPEG quality 95
    assert spec == EncodeSpec(256, "jpg", 95)
    raw_seconds(paths[:8], spec)  # warm the page cache and Pillow

    best: dict[str, tuple[float, float, float]] = {}
    for _ in range(args.repeats):
        for name, run in (("raw", lambda: raw_seconds(paths, spec)),
                          ("w1", lambda: pack_seconds(src, args.work, 1)),
                          ("w2", lambda: pack_seconds(src, args.work, 2))):
            got = run()
            if name not in best or got[0] < best[name][0]:
                best[name] = got
    per_image = best["raw"][0] / n
    cpu_per_image = best["raw"][1] / n
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}; {n} images 640x480 PNG -> 341x256 JPEG q95; "
          f"best of {args.repeats}")
    print(f"raw read+decode+resize+encode: {per_image * 1e3:.2f} ms/image wall, "
          f"{cpu_per_image * 1e3:.2f} ms/image CPU ({1 / per_image:.0f} images/s on one core)")
    print(f"{'workers':>7} {'seconds':>8} {'images/s':>9} {'raw bound':>10} {'ratio':>6} "
          f"{'parent CPU/img':>15} {'worker CPU/img':>15} {'CPU ratio':>10}")
    for w in (1, 2):
        t, parent, kids = best[f"w{w}"]
        bound = n * per_image / w
        print(f"{w:>7} {t:>8.2f} {n / t:>9.1f} {n / bound:>10.1f} {t / bound:>6.2f} "
              f"{parent / n * 1e3:>12.2f} ms {kids / n * 1e3:>12.2f} ms "
              f"{(parent + kids) / best['raw'][1]:>10.2f}")
    print("ratio = pack seconds / (images x raw seconds per image / workers); target <= 1.25")
    print("parent CPU: reading the dataset, planning, hashing, tar writing, manifests, commit; "
          "worker CPU: decode/resize/encode; CPU ratio = (parent + workers) / raw CPU, which "
          "other jobs on the machine disturb far less than wall time")

if __name__ == "__main__":
    main()
