"""Loader throughput at the paper's train recipe, against two baselines measured in the same run.

Images: ``--images`` synthetic 640x480 photos (smooth shading plus texture, so that PNG and
JPEG sizes are realistic), stored twice: as PNG files on disk (what the reference
implementation reads) and in a pack as 341x256 JPEGs (quality 95, ``msapr pack``'s default
``--resize-short 256``). Measured, one process each unless said:

* ``decode_only_images_per_s``: decoding the pack's JPEG bytes from memory to uint8 arrays
  with the stream's own decoder, nothing else, in the main process: the limit of one core;
* ``decode_only_worker_images_per_s``: the same decoding in one loader worker of the
  stream's own kind (msapr.pipeline.forked), where the stream's work runs, each measurement
  paired with a one-worker stream measurement right after it (``--pairs`` per round);
  ``ratio_w1_vs_decode_only_worker`` is the median of the pairs' ratios (``cpu_ratio_...``:
  per CPU second of the worker). The stream decodes only each image's crop where a
  libjpeg-turbo 3 library is found (``data.region_decode``; ``region_decoder`` names the
  library, null if none): ``stream_w1_whole_images_per_s`` and
  ``ratio_w1_whole_vs_decode_only_worker`` are the same stream decoding whole images, in
  the same pairs;
* ``per_file_images_per_s``: a reference-style per-file loader: open the PNG file, decode,
  resize the short side to 256, random crop 224, colour jitter (0.5, 0.5, 0.5, 0.2) and
  normalise, per sample, with PIL and numpy;
* ``stream_w{0,1,2}_images_per_s``: ``SceneStream`` (infinite mode, batch 8, the recipe's
  ``resize_short=256`` and 224 crop done in the worker, augmentation off since it runs on the
  GPU) with 0 / 1 / 2 loader workers, timed from the first batch on (worker start-up
  reported separately);
  ``images_per_s`` is the one-worker figure;
* ``s3_warm_images_per_s``, ``s3_cold_images_per_s``, ``s3_stream_images_per_s``: the same
  one-worker stream reading the pack from a loopback S3 server (moto's standalone server, in
  its own process, on 127.0.0.1): warm, with every shard already in ``data.cache_dir``;
  cold, with a cache capped below one shard, so that every shard visit downloads the shard
  (and checks its sha256) as a first epoch does; and without a cache (range requests,
  each image checked against its sha256). ``s3_*_vs_local``: each over a one-worker local
  stream measured right before it;
* with ``--peers`` (the ``bench-peers`` tools: webdataset, litdata, mosaicml-streaming):
  ``webdataset_images_per_s``, ``litdata_images_per_s``, ``mosaic_images_per_s``, what a user
  would pick instead, reading the same images with the same crop, batch and one worker
  (bench/loader_peers.py), each with its own usual decoder (PIL) and, as
  ``*_msapr_decoder_*``, with the stream's; ``ratio_w1_vs_fastest_peer``: the one-worker
  stream over the fastest of them, per worker CPU second;
* ``augment_cpu_images_per_s``: the train augmentation (ColorJiggle on the 224 crops) on the
  CPU, for machines without a GPU.

Besides images per wall-clock second, each loader is also measured per CPU second of the
process doing the work (``*_per_cpu_s``; for the stream, of its loader workers, read
from ``/proc``), which is what "per worker" means and is far less sensitive to other jobs
on a shared machine. ``--rounds`` interleaves all measurements and the medians are
reported. The last line of ``--json`` output is one JSON object. Compare ratios within one
run, not numbers across runs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageEnhance

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def synthetic_photo(rng: np.random.Generator, w: int = 640, h: int = 480) -> np.ndarray:
    """Smooth shading, edges and fine texture: compresses like a real indoor photo."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    base = rng.uniform(60, 200, 3)
    img = np.empty((h, w, 3), np.float32)
    for c in range(3):
        fx, fy, ph = rng.uniform(0.005, 0.03), rng.uniform(0.005, 0.03), rng.uniform(0, 6.3)
        img[..., c] = base[c] + 50 * np.sin(fx * x + ph) * np.cos(fy * y + 2 * ph)
    for _ in range(6):  # a few flat-shaded rectangles (furniture, posters)
        x0, y0 = rng.integers(0, w - 60), rng.integers(0, h - 60)
        img[y0:y0 + rng.integers(40, 200), x0:x0 + rng.integers(40, 250)] = rng.uniform(0, 255, 3)
    coarse = rng.normal(0, 10, (h // 8, w // 8, 3)).repeat(8, 0).repeat(8, 1)
    img += coarse + rng.normal(0, 6, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def make_data(root: Path, n: int, n_png: int) -> tuple[list[Path], list[bytes], Path]:
    """PNG files of the first ``n_png`` images (PNG encoding is what makes set-up slow), the
    stored JPEG bytes of all ``n``, and a one-scene pack holding those JPEGs (written with
    the packer's shard writer and schemas, shard index included)."""
    import hashlib

    from msapr.manifests.io import SHARD_INDEX_KEY, write_table
    from msapr.manifests.sample import label, label_bytes
    from msapr.manifests.schema import MANIFEST_SCHEMA, SCENES_SCHEMA
    from msapr.manifests.shards import ShardWriter

    rng = np.random.default_rng(0)
    pngs, jpgs, rows = [], [], []
    pack = root / "pack"
    shard_size = 100
    for i in range(n):
        img = Image.fromarray(synthetic_photo(rng))
        if i < n_png:
            png = root / "png" / f"frame-{i:06d}.color.png"
            png.parent.mkdir(parents=True, exist_ok=True)
            img.save(png)
            pngs.append(png)
        buf = io.BytesIO()
        img.resize((341, 256), Image.Resampling.BILINEAR).save(buf, "JPEG", quality=95)
        jpgs.append(buf.getvalue())
    index = {}
    for s in range(0, n, shard_size):
        rel = f"shards/bench/room/train-{s // shard_size:06d}.tar"
        with ShardWriter(pack / rel) as writer:
            for i in range(s, min(s + shard_size, n)):
                key = f"bench_room_seq-01_{i:06d}"
                lab = label(dataset="bench", scene="room", scene_id=0, split="train",
                            seq="seq-01", position=[0.01 * i, 0.0, 0.0],
                            orientation=[1.0, 0.0, 0.0, 0.0], width=341, height=256,
                            source=f"frame-{i:06d}.color.png")
                writer.add(key, [("jpg", jpgs[i]), ("json", label_bytes(lab))])
                offset, size = writer.last["jpg"]
                rows.append({"key": key, "shard": rel, "offset": offset, "size": size, **lab,
                             "sha256": hashlib.sha256(jpgs[i]).hexdigest()})
            sha, size = writer.commit()
        index[rel] = {"sha256": sha, "bytes": size, "fingerprint": "", "rejects": []}
    write_table(pack / "manifests" / "bench-train.parquet", rows, MANIFEST_SCHEMA,
                {SHARD_INDEX_KEY: json.dumps(index, sort_keys=True).encode()})
    write_table(pack / "scenes.parquet", [{
        "scene_id": 0, "dataset": "bench", "scene": "room", "n_train": n, "n_test": 0,
        "position_min": [0.0] * 3, "position_max": [0.01 * n, 0, 0], "position_mean": [0.0] * 3,
    }], SCENES_SCHEMA)
    return pngs, jpgs, pack


def rate(fn, items: list, seconds: float) -> tuple[float, float]:
    """(items per wall second, items per CPU second of this process) of ``fn`` over
    ``items``, cycling for at least ``seconds``."""
    fn(items[0])  # warm-up
    done, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        for it in items:
            fn(it)
        done += len(items)
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return done / dt, done / (time.process_time() - c0)


def children_cpu_s() -> float:
    """CPU seconds used so far by this process's live children (the loader workers)."""
    me, total = os.getpid(), 0
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[1]) == me:
            total += int(fields[11]) + int(fields[12])  # utime + stime, in clock ticks
    return total / os.sysconf("SC_CLK_TCK")


def per_file_sample(path: Path, rng: np.random.Generator) -> np.ndarray:
    """The reference's train transform, per file: Resize(256), RandomCrop(224),
    ColorJitter(0.5, 0.5, 0.5, 0.2) (torchvision's PIL formulas), ToTensor, Normalize."""
    img = Image.open(path).convert("RGB")
    w, h = img.size
    s = 256 / min(w, h)
    img = img.resize((round(w * s), round(h * s)), Image.Resampling.BILINEAR)
    x, y = rng.integers(0, img.width - 224 + 1), rng.integers(0, img.height - 224 + 1)
    img = img.crop((x, y, x + 224, y + 224))
    for op in rng.permutation(4):
        if op == 0:
            img = ImageEnhance.Brightness(img).enhance(rng.uniform(0.5, 1.5))
        elif op == 1:
            img = ImageEnhance.Contrast(img).enhance(rng.uniform(0.5, 1.5))
        elif op == 2:
            img = ImageEnhance.Color(img).enhance(rng.uniform(0.5, 1.5))
        else:
            hsv = np.asarray(img.convert("HSV")).copy()
            hsv[..., 0] = (hsv[..., 0].astype(np.int16) + int(rng.uniform(-0.2, 0.2) * 255)) % 256
            img = Image.fromarray(hsv, "HSV").convert("RGB")
    arr = np.asarray(img, np.float32) / 255.0
    return ((arr - MEAN) / STD).transpose(2, 0, 1)


def stream_rate(pack: Path | str, workers: int, batches: int, verify: str = "never",
                **data: object) -> dict[str, float]:
    """SceneStream's images per wall second after the first batch, per CPU second of its
    workers (of the main process when ``workers=0``), and the seconds to the first batch.
    ``verify``: ``data.verify`` (``always`` digests every sample against its manifest row);
    ``data``: more ``DataConfig`` settings (storage options, cache)."""
    from msapr.config.run import AugmentConfig, DataConfig
    from msapr.pipeline.stream import SceneStream, StreamSpec, StreamView

    cfg = DataConfig(workers=workers, val_fraction=0.0, shuffle_buffer=256, verify=verify,
                     **data)
    # The recipe's training view (its crop, and its resize: a no-op on these 341x256
    # images, as on a pack stored at the recipe's size), as `msapr train` streams it.
    view = StreamView.from_augment(AugmentConfig(), train=True)
    stream = SceneStream([pack], cfg, StreamSpec(batch_size=8, mode="infinite", view=view))
    t0 = time.perf_counter()
    it = iter(stream.loader())
    next(it)
    t1, c1, k1 = time.perf_counter(), time.process_time(), children_cpu_s()
    for _ in range(batches):
        batch = next(it)
    t2, c2, k2 = time.perf_counter(), time.process_time(), children_cpu_s()
    assert batch["image"].shape == (8, 3, 224, 224)
    del it
    n = batches * 8
    return {"wall": n / (t2 - t1), "startup": t1 - t0,
            "worker_cpu": n / ((k2 - k1) if workers else (c2 - c1)),
            "main_cpu_s_per_image": (c2 - c1) / n}


def _decode_only(jpgs: list[bytes], batch: int = 8):
    """Batches of ``batch`` of the stored JPEGs, decoded with the stream's decoder and
    dropped; each batch sends only its count (an int) back."""
    from msapr.manifests.images import decode_image

    i, n = 0, len(jpgs)
    while True:
        for _ in range(batch):
            decode_image(jpgs[i % n], "jpg")
            i += 1
        yield batch


def decode_worker_rate(jpgs: list[bytes], batches: int) -> dict[str, float]:
    """Decode-only batches in one loader worker of the stream's own kind (a forked process
    on one torch thread, msapr.pipeline.forked; the same prefetch): images per wall second
    after the first batch and per CPU second of the worker."""
    import torch
    from msapr.pipeline.forked import ForkedWorkers

    with ForkedWorkers(lambda w: _decode_only(jpgs), 1, ahead=2,
                       init=lambda w: torch.set_num_threads(1)) as pool:
        pool.get(0)
        pool.release(0)
        t1, k1 = time.perf_counter(), children_cpu_s()
        for _ in range(batches):
            pool.get(0)
            pool.release(0)
        t2, k2 = time.perf_counter(), children_cpu_s()
    n = batches * 8
    return {"wall": n / (t2 - t1), "worker_cpu": n / (k2 - k1)}


@contextlib.contextmanager
def loopback_s3(pack: Path):
    """``(url of the pack, storage options)`` on a moto S3 server started in its own process
    on 127.0.0.1 (its CPU is not this process's), stopped afterwards."""
    import s3fs

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    creds = {"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench",
             "AWS_DEFAULT_REGION": "us-east-1"}
    os.environ.update(creds)
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port)):
                break
            time.sleep(0.1)
        fs = s3fs.S3FileSystem(endpoint_url=endpoint)
        fs.mkdir("bench")
        fs.put(f"{pack}/", "bench/pack/", recursive=True)
        yield "s3://bench/pack", {"endpoint_url": endpoint}
    finally:
        proc.terminate()
        proc.wait()


def augment_rate(seconds: float) -> float:
    import torch
    from msapr.config.run import AugmentConfig
    from msapr.pipeline.augment import Augmenter

    aug = Augmenter(AugmentConfig(), train=True)
    batch = {"image": torch.randint(0, 256, (8, 3, 224, 224), dtype=torch.uint8),
             "orientation": torch.tensor([[1.0, 0, 0, 0]] * 8)}
    step = [0]

    def one(_):
        step[0] += 1
        aug(batch, step=step[0], seed=0)

    return 8 * rate(one, [None], seconds)[0]


def _peer_loaders(tmp: Path, pack: Path, jpgs: list[bytes]) -> dict:
    sys.path.insert(0, str(Path(__file__).parent))
    import loader_peers

    return loader_peers.peer_loaders(pack, loader_peers.prepare(tmp, pack, jpgs))


def peer_rates(peers: dict, pack: Path, batches: int) -> dict[str, float]:
    """Each peer with one worker, with its own decoder and with the stream's, each right
    after a one-worker stream measurement; the stream over the fastest peer per worker CPU
    second (the median of the pairs' ratios)."""
    import loader_peers

    r: dict[str, float] = {}
    ratios = []
    for name, make in peers.items():
        for decoder in ("pil", "msapr"):
            local = stream_rate(pack, 1, batches)
            m = loader_peers.loader_rate(make(decoder, 1), batches, children_cpu_s, 1)
            key = name if decoder == "pil" else f"{name}_msapr_decoder"
            r[f"{key}_images_per_s"] = m["wall"]
            r[f"{key}_images_per_worker_cpu_s"] = m["worker_cpu"]
            r[f"{key}_startup_s"] = m["startup"]
            ratios.append((m["worker_cpu"], local["worker_cpu"] / m["worker_cpu"]))
    r["ratio_w1_vs_fastest_peer"] = max(ratios)[1]
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=300, help="distinct images (default 300)")
    ap.add_argument("--seconds", type=float, default=4.0, help="per baseline (default 4)")
    ap.add_argument("--batches", type=int, default=120, help="stream batches per worker count")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--pairs", type=int, default=5, help="decode-only / stream pairs in a "
                    "worker per round (default 5)")
    ap.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    ap.add_argument("--no-s3", action="store_true", help="leave out the loopback S3 rows")
    ap.add_argument("--peers", action="store_true", help="also webdataset's, litdata's and "
                    "mosaic-streaming's loaders over the same images (bench/loader_peers.py)")
    ap.add_argument("--verify-cost", action="store_true", help="only the stream (0 and 1 "
                    "worker) with data.verify=never against always, interleaved rounds")
    args = ap.parse_args()

    import torch
    from msapr.manifests.images import decode_image
    from msapr.manifests.jpeg_region import library

    torch.set_num_threads(1)  # one core per measured loader, as a loader worker has
    out: dict = {"images": args.images, "recipe": "stored 341x256 JPEG q95 -> 224 crop",
                 "cpu_count": os.cpu_count(), "python": platform.python_version(),
                 "torch": torch.__version__}
    found = library()
    out["region_decoder"] = found[1] if found is not None else None
    rounds: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        t = time.perf_counter()
        pngs, jpgs, pack = make_data(Path(tmp), args.images, max(20, args.images // 6))
        remote = None if args.no_s3 else stack.enter_context(loopback_s3(pack))
        if remote is not None:
            url, options = remote
            warm = {"storage_options": options, "cache_dir": f"{tmp}/cache-warm"}
            stream_rate(url, 0, args.images // 8 * 3, **warm)  # fills the cache
        peers = _peer_loaders(Path(tmp), pack, jpgs) if args.peers else {}
        out["setup_s"] = round(time.perf_counter() - t, 1)
        out["png_kib"] = round(sum(p.stat().st_size for p in pngs) / len(pngs) / 1024, 1)
        out["jpg_kib"] = round(sum(map(len, jpgs)) / len(jpgs) / 1024, 1)
        rng = np.random.default_rng(0)
        if args.verify_cost:
            for _ in range(args.rounds):
                r = {}
                for w in (0, 1):
                    for verify in ("never", "always"):
                        m = stream_rate(pack, w, args.batches, verify)
                        r[f"stream_w{w}_{verify}_images_per_s"] = m["wall"]
                        r[f"stream_w{w}_{verify}_images_per_worker_cpu_s"] = m["worker_cpu"]
                    r[f"verify_w{w}_cpu_cost"] = 1 - (
                        r[f"stream_w{w}_always_images_per_worker_cpu_s"]
                        / r[f"stream_w{w}_never_images_per_worker_cpu_s"])
                rounds.append(r)
            args.seconds = 0.0
        # Rounds interleave the loaders so that a change in the machine's load hits them all;
        # the medians over rounds are reported.
        for _ in range(0 if args.verify_cost else args.rounds):
            r: dict[str, float] = {}
            r["decode_only_pil_images_per_s"], _ = rate(
                lambda b: np.asarray(Image.open(io.BytesIO(b)).convert("RGB")), jpgs,
                args.seconds / 2)
            r["per_file_images_per_s"], r["per_file_images_per_cpu_s"] = rate(
                lambda p: per_file_sample(p, rng), pngs, args.seconds)
            # The bar's ratio: decode-only in the main process and in a loader worker, then
            # the one-worker stream, back to back, ``--pairs`` times; medians of the rates and
            # of each triple's ratios. The two vCPUs of a shared VM change speed from one
            # second to the next (bench/RESULTS.md, "Figures behind the code's comments"); a
            # triple sees one machine.
            triples = []
            for _ in range(args.pairs):
                main_rate = rate(lambda b: decode_image(b, "jpg"), jpgs, args.batches * 8 / 1e3)
                d = decode_worker_rate(jpgs, args.batches)
                m = stream_rate(pack, 1, args.batches)
                whole = stream_rate(pack, 1, args.batches, region_decode=False)
                triples.append((*main_rate, d["wall"], d["worker_cpu"], m["wall"],
                                m["worker_cpu"], whole["wall"], whole["worker_cpu"]))
            a = np.array(triples)
            for j, key in enumerate(("decode_only_images_per_s", "decode_only_images_per_cpu_s",
                                     "decode_only_worker_images_per_s",
                                     "decode_only_worker_images_per_cpu_s",
                                     "stream_w1_images_per_s",
                                     "stream_w1_images_per_worker_cpu_s",
                                     "stream_w1_whole_images_per_s",
                                     "stream_w1_whole_images_per_worker_cpu_s")):
                r[key] = float(np.median(a[:, j]))
            r["ratio_w1_vs_decode_only"] = float(np.median(a[:, 4] / a[:, 0]))
            r["cpu_ratio_w1_vs_decode_only"] = float(np.median(a[:, 5] / a[:, 1]))
            r["ratio_w1_vs_decode_only_worker"] = float(np.median(a[:, 4] / a[:, 2]))
            r["cpu_ratio_w1_vs_decode_only_worker"] = float(np.median(a[:, 5] / a[:, 3]))
            r["ratio_w1_whole_vs_decode_only_worker"] = float(np.median(a[:, 6] / a[:, 2]))
            r["cpu_ratio_w1_whole_vs_decode_only_worker"] = float(np.median(a[:, 7] / a[:, 3]))
            for w in (0, 2):
                m = stream_rate(pack, w, args.batches)
                r[f"stream_w{w}_images_per_s"] = m["wall"]
                r[f"stream_w{w}_images_per_worker_cpu_s"] = m["worker_cpu"]
                r[f"stream_w{w}_startup_s"] = m["startup"]
                r[f"stream_w{w}_main_cpu_ms_per_image"] = 1e3 * m["main_cpu_s_per_image"]
            if remote is not None:
                kinds = {"warm": warm,
                         "cold": {"storage_options": options, "cache_max_gb": 1e-9,
                                  "cache_dir": f"{tmp}/cache-cold-{len(rounds)}"},
                         "stream": {"storage_options": options}}
                for name, data in kinds.items():  # each right after a local measurement
                    local = stream_rate(pack, 1, args.batches)
                    m = stream_rate(url, 1, args.batches, **data)
                    r[f"s3_{name}_images_per_s"] = m["wall"]
                    r[f"s3_{name}_images_per_worker_cpu_s"] = m["worker_cpu"]
                    r[f"s3_{name}_vs_local"] = m["wall"] / local["wall"]
            if peers:
                r.update(peer_rates(peers, pack, args.batches))
            r["ratio_w1_vs_per_file"] = r["stream_w1_images_per_s"] / r["per_file_images_per_s"]
            r["cpu_ratio_w2_vs_decode_only"] = (r["stream_w2_images_per_worker_cpu_s"]
                                                / r["decode_only_images_per_cpu_s"])
            rounds.append(r)
        if not args.verify_cost:
            out["augment_cpu_images_per_s"] = augment_rate(args.seconds)
    for k in rounds[0]:
        out[k] = float(np.median([r[k] for r in rounds]))
    if not args.verify_cost:
        out["images_per_s"] = out["stream_w1_images_per_s"]
        # The bar as written: the ratio of the two medians (the paired ratio's
        # median, ratio_w1_vs_decode_only, is the steadier estimate of the same thing).
        out["images_per_s_vs_decode_only"] = (out["images_per_s"]
                                              / out["decode_only_images_per_s"])
    out["rounds"] = args.rounds
    out = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in out.items()}
    width = max(map(len, out))
    for k, v in out.items():
        print(f"{k:<{width}}  {v}")
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
