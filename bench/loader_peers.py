"""What a user would pick instead of msapr's stream, reading the same images: stock
webdataset's own pipeline over the same shards, litdata and mosaic-streaming over the same
JPEG bytes converted to their formats. Used by ``bench/loader_speed.py --peers``.

Every peer does the same work per sample as the stream's training view on these images:
decode the stored 341x256 JPEG, take a random 224x224 crop, return it as a uint8 CHW tensor
with the sample's position and orientation, in batches of 8 from a torch ``DataLoader`` with
the given number of workers. Each peer runs twice: with its own usual decoder (PIL, which
webdataset's ``decode("rgb8")`` uses and which the other two document), and with the stream's
decoder (``msapr.manifests.images.decode_image``), so that the loaders are compared apart from
the decoder. litdata and mosaic-streaming read a local copy in their own format (no cache is
involved for local data, so there is no cold row).
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

CROP = 224
BATCH = 8


def pil_decode(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def msapr_decode(data: bytes) -> np.ndarray:
    from msapr.manifests.images import decode_image

    return decode_image(data, "jpg")


DECODERS: dict[str, Callable[[bytes], np.ndarray]] = {"pil": pil_decode, "msapr": msapr_decode}


def crop_sample(image: np.ndarray, pose: dict, rng: np.random.Generator) -> dict:
    h, w = image.shape[:2]
    y, x = rng.integers(0, h - CROP + 1), rng.integers(0, w - CROP + 1)
    cut = np.ascontiguousarray(image[y:y + CROP, x:x + CROP].transpose(2, 0, 1))
    return {"image": torch.from_numpy(cut),
            "position": torch.tensor(pose["position"], dtype=torch.float32),
            "orientation": torch.tensor(pose["orientation"], dtype=torch.float32)}


# ----------------------------------------------------------------------------- webdataset


def _wds_sample(decode, rng):
    def make(sample: dict) -> dict:
        return crop_sample(decode(sample["jpg"]), json.loads(sample["json"]), rng)
    return make


def webdataset_loader(pack: Path, decoder: str, workers: int):
    """Stock webdataset: ``WebDataset`` over the pack's shards (resampled: an endless stream,
    as the stream's infinite mode), the JPEG bytes decoded per sample, the crop, batches."""
    import webdataset as wds

    shards = sorted(str(p) for p in (pack / "shards").rglob("*.tar"))
    rng = np.random.default_rng(0)
    if decoder == "pil":  # webdataset's own decoding (PIL), then the crop
        ds = (wds.WebDataset(shards, resampled=True, shardshuffle=False)
              .shuffle(256).decode("rgb8")
              .map(lambda s: crop_sample(s["jpg"], s["json"], rng)))
    else:
        ds = (wds.WebDataset(shards, resampled=True, shardshuffle=False)
              .shuffle(256).map(_wds_sample(DECODERS[decoder], rng)))
    return torch.utils.data.DataLoader(ds, batch_size=BATCH, num_workers=workers)


# ----------------------------------------------------------------------------- litdata


def write_litdata(jpgs: list[bytes], poses: list[dict], out: Path) -> Path:
    """The same JPEG bytes and poses in litdata's chunked format, written in this process by
    the writer ``litdata.optimize`` runs in its workers."""
    from litdata.streaming.writer import BinaryWriter

    out.mkdir(parents=True)
    writer = BinaryWriter(str(out), chunk_bytes="64MB")
    for i, (jpg, pose) in enumerate(zip(jpgs, poses, strict=True)):
        writer.add_item(i, {"jpg": jpg,
                            "position": np.asarray(pose["position"], np.float64),
                            "orientation": np.asarray(pose["orientation"], np.float64)})
    writer.done()
    writer.merge()
    return out


class Endless(torch.utils.data.IterableDataset):
    """A streaming dataset's epochs one after the other, without end (the stream's infinite
    mode); each worker iterates its own part, as the dataset splits itself by worker."""

    def __init__(self, ds):
        self.ds = ds

    def __iter__(self):
        while True:
            yield from self.ds


def _decoding(base: type, decoder: str) -> type:
    """A subclass of a streaming dataset class whose items are decoded and cropped."""
    decode, rng = DECODERS[decoder], np.random.default_rng(0)

    class Dataset(base):
        def __getitem__(self, index):
            s = super().__getitem__(index)
            return crop_sample(decode(bytes(s["jpg"])), s, rng)

    return Dataset


def litdata_loader(root: Path, decoder: str, workers: int):
    from litdata import StreamingDataset

    ds = _decoding(StreamingDataset, decoder)(str(root), shuffle=True)
    return torch.utils.data.DataLoader(Endless(ds), batch_size=BATCH, num_workers=workers)


# ----------------------------------------------------------------------------- mosaic


def write_mosaic(jpgs: list[bytes], poses: list[dict], out: Path) -> Path:
    """The same JPEG bytes and poses in mosaic-streaming's MDS format (``MDSWriter``)."""
    from streaming import MDSWriter

    columns = {"jpg": "bytes", "position": "ndarray:float64", "orientation": "ndarray:float64"}
    with MDSWriter(out=str(out), columns=columns, size_limit="64mb") as writer:
        for jpg, pose in zip(jpgs, poses, strict=True):
            writer.write({"jpg": jpg, "position": np.asarray(pose["position"], np.float64),
                          "orientation": np.asarray(pose["orientation"], np.float64)})
    return out


def mosaic_loader(root: Path, decoder: str, workers: int):
    from streaming import StreamingDataset

    ds = _decoding(StreamingDataset, decoder)(local=str(root), shuffle=True, batch_size=BATCH)
    return torch.utils.data.DataLoader(Endless(ds), batch_size=BATCH, num_workers=workers)


# ----------------------------------------------------------------------------- timing


def loader_rate(loader, batches: int, children_cpu_s: Callable[[], float],
                workers: int) -> dict[str, float]:
    """Images per wall second after the first batch and per CPU second of the workers (of
    this process with no workers), and the seconds to the first batch."""
    t0 = time.perf_counter()
    it = iter(loader)
    next(it)
    t1, c1, k1 = time.perf_counter(), time.process_time(), children_cpu_s()
    for _ in range(batches):
        batch = next(it)
    t2, c2, k2 = time.perf_counter(), time.process_time(), children_cpu_s()
    assert tuple(batch["image"].shape) == (BATCH, 3, CROP, CROP)
    del it
    n = batches * BATCH
    return {"wall": n / (t2 - t1), "startup": t1 - t0,
            "worker_cpu": n / ((k2 - k1) if workers else (c2 - c1))}


def prepare(tmp: Path, pack: Path, jpgs: list[bytes]) -> dict[str, Path]:
    """The peers' copies of the pack's images (what each needs before it can read them)."""
    import pyarrow.parquet as pq

    rows = pq.read_table(pack / "manifests" / "bench-train.parquet",
                         columns=["position", "orientation"]).to_pylist()
    return {"litdata": write_litdata(jpgs, rows, tmp / "litdata"),
            "mosaic": write_mosaic(jpgs, rows, tmp / "mosaic")}


def peer_loaders(pack: Path, copies: dict[str, Path]) -> dict[str, Callable]:
    """name -> (decoder, workers) -> DataLoader."""
    return {"webdataset": lambda d, w: webdataset_loader(pack, d, w),
            "litdata": lambda d, w: litdata_loader(copies["litdata"], d, w),
            "mosaic": lambda d, w: mosaic_loader(copies["mosaic"], d, w)}
