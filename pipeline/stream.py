"""The training and evaluation data stream: uint8 batches from one or more packs.

```python
stream = SceneStream([Path("data/7scenes")], run_cfg.data, split="train", part="train",
                     batch_size=8, seed=0, rank=rank, world_size=world, mode="infinite",
                     image_size=run_cfg.augment.crop)
for batch in stream.loader():       # endless in "infinite" mode
    ...                             # batch["image"]: uint8 (B, 3, H, W), see SceneStream
    state = stream.state_dict()     # plain data, for the checkpoint
```

Stages, in order (each in its own module): select scenes and shards from the packs'
manifests (:mod:`~msapr.pipeline.selection`), mix scenes (:mod:`~msapr.pipeline.mixing`),
schedule shards over ranks and loader workers and shuffle
(:mod:`~msapr.pipeline.schedule`), read and decode safely (:mod:`~msapr.pipeline.decode`),
crop to a common size where image sizes differ, collate uint8 batches, pin them. Loader
workers are forked processes on Linux (:mod:`~msapr.pipeline.forked`: a pipe each way, the
images in shared memory), torch DataLoader workers where processes are spawned. Augmentation
and the conversion to float happen on the training device
(:mod:`msapr.pipeline.augment`).
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import mmap
import os
import signal
import sys
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from msapr.config.errors import MsaprError
from msapr.config.run import DataConfig
from msapr.geometry.pose import turn_to_ray
from msapr.manifests.images import resized_size
from msapr.manifests.workers import die_with_parent
from msapr.pipeline.crops import centre_offset, crop_ray, focal_px, random_offset
from msapr.pipeline.decode import (
    SKIP_HINT,
    RawSample,
    ShardError,
    decode_sample,
    read_selected,
)
from msapr.pipeline.forked import ForkedWorkers
from msapr.pipeline.mixing import SceneDraws, epoch_samples, scene_probabilities
from msapr.pipeline.schedule import MODES, OnceIndex, Schedule, make_schedule
from msapr.pipeline.selection import Selection, select
from msapr.storage.cache import ShardCache
from msapr.storage.remote import RemotePath, Retry
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

STATE_FORMAT = 1
_STATE_CHECKED = ("mode", "seed", "batch_size", "world_size", "workers", "shuffle_buffer",
                  "image_size", "crop", "resize_short", "split", "part", "selection")


def distributed_place() -> tuple[int, int]:
    """``(rank, world_size)`` of an initialised ``torch.distributed`` process group, else
    ``(0, 1)``."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class StreamError(MsaprError):
    """A stream that cannot be built or resumed as asked; the message says which option."""


class SceneStream:
    """Batches of the selected scenes, deterministic, resumable, the same count on every rank.

    Args:
        packs: packs made by ``msapr pack`` (``--data``, repeatable): local folders or URLs
            (``s3://bucket/pack``, ``gs://``, ``az://``, ``https://``, ``pipe:...``; read
            with ``cfg.storage_options``, remote shards through ``cfg.cache_dir``), mixed
            freely. Where a pack lies changes nothing in the data or the state.
        cfg: what to select and how to mix (``DataConfig``; ``cfg.workers`` loader workers).
        split: ``"train"`` or ``"test"``.
        part: ``"train"`` / ``"val"`` (the held-out part of the train split) / ``"all"``;
            default ``"train"`` for the train split, ``"all"`` for test.
        batch_size: samples per batch on this rank.
        seed: the data order's seed (shard passes, mixing, shuffle, crops).
        rank, world_size: this process's place among the data-parallel ranks; by default
            from ``torch.distributed`` when its process group is initialised (a plain
            PyTorch DDP script needs nothing more), else 0 and 1.
        mode: ``"infinite"`` (endless, step-based training), ``"epoch"`` (``loader()`` yields
            the rest of the current epoch, ``batches_per_epoch`` batches on every rank) or
            ``"once"`` (every selected sample exactly once over all ranks, in a fixed order,
            no mixing or shuffling; the last batch may be smaller; for evaluation).
        image_size: when set, every image is cropped to ``image_size x image_size`` in the
            worker (after ``resize_short``): at a random place in the shuffled modes, in the
            centre in ``once`` mode (``crop`` overrides). Needed when the selected images do
            not all have one size; pass the augmentation's crop (``augment.crop``) for the
            paper's recipe, whose random crop is then done here. ``None``: images come at
            their stored size, which must then be the same for all selected samples, and
            the augmenter crops them on the device.
        crop: ``"auto"``, ``"random"`` or ``"centre"``: where the ``image_size`` crop lies
            (:func:`msapr.pipeline.augment.stream_crop` says which for a recipe).
        crop_shift: how far a random crop may lie from the centre, as a fraction of the room
            the image leaves either way (``augment.crop_shift``; 1: anywhere, 0: centred;
            :func:`msapr.pipeline.augment.random_offset`).
        crop_turn_fov: when > 0 (``augment.crop_turn_fov``), a random crop's
            ``orientation`` is that of the camera turned to look at the crop's centre
            (:func:`msapr.pipeline.augment.crop_ray`), for each image's horizontal field of
            view: its manifest's ``hfov_deg`` where the pack records one, else this value
            (degrees); 0: the crop keeps the label.
        resize_short: shrink each image's short side to this size first (``0``: as stored;
            never enlarges). Pass ``augment.resize_short`` when the pack keeps larger images
            than training should see; JPEGs then decode at a reduced DCT scale where the
            ratio allows (``data.decode_scale``).
        pin_memory: pin batches for fast copies to the GPU (default: when CUDA is available).
        hint: what an error about a malformed sample tells the user to do (default: re-pack,
            or set ``data.on_error="skip"``; evaluation, which cannot skip, passes its own).

    Batches are dicts: ``image`` uint8 ``(B, 3, H, W)`` RGB, ``position`` float32 ``(B, 3)``
    (camera centre, world), ``orientation`` float32 ``(B, 4)`` (w, x, y, z, camera-to-world),
    ``scene`` int64 ``(B,)`` (the index into :attr:`scenes`), ``key`` list[str]. Under
    ``data.on_error="skip"`` a batch loses its malformed samples (it may be smaller, even
    empty); :attr:`skipped` lists them and :attr:`skipped_per_shard` counts them. When
    every sample of an epoch's worth of consecutive batches (of a whole ``once`` pass) is
    skipped the loader raises :class:`StreamError`: the data are unusable, not a little
    damaged. ``data.verify`` checks samples against their manifest rows as they are read.

    Resuming: :meth:`state_dict` after ``k`` batches, then :meth:`load_state_dict` on a new
    stream built with the same arguments, and its loader yields exactly the batches the first
    would have yielded next. The state is the same on every rank (rank 0's can be loaded by
    all) and needs the same packs, seed, world size, workers, batch size and shuffle buffer.
    """

    def __init__(self, packs: Sequence[Path | RemotePath | str], cfg: DataConfig, *,
                 split: str = "train", part: str | None = None, batch_size: int = 8, seed: int = 0,
                 rank: int | None = None, world_size: int | None = None,
                 mode: str = "infinite", image_size: int | None = None,
                 crop: str = "auto", resize_short: int = 0, pin_memory: bool | None = None,
                 crop_shift: float = 1.0, crop_turn_fov: float = 0.0,
                 hint: str = SKIP_HINT):
        if rank is None or world_size is None:
            dist_rank, dist_world = distributed_place()
            rank = dist_rank if rank is None else rank
            world_size = dist_world if world_size is None else world_size
        if mode not in MODES:
            raise StreamError(f"mode={mode!r} is not one of {', '.join(MODES)}")
        if batch_size < 1:
            raise StreamError(f"batch_size={batch_size} must be at least 1")
        if not 0 <= rank < world_size:
            raise StreamError(f"rank={rank} is not in 0..world_size-1 (world_size={world_size})")
        cfg.validate()
        if crop not in ("auto", "random", "centre"):
            raise StreamError(f"crop={crop!r} must be 'auto', 'random' or 'centre'")
        self.cfg = cfg
        self.mode = mode
        self.batch_size = batch_size
        self.seed = int(seed)
        self.rank, self.world_size = rank, world_size
        self.image_size = image_size
        self.crop = ("centre" if mode == "once" else "random") if crop == "auto" else crop
        if not 0.0 <= crop_shift <= 1.0:
            raise StreamError(f"crop_shift={crop_shift!r} must be in [0, 1]")
        self.crop_shift = float(crop_shift)
        if not 0.0 <= crop_turn_fov < 180.0:
            raise StreamError(f"crop_turn_fov={crop_turn_fov!r} must be in [0, 180) degrees")
        self.crop_turn_fov = float(crop_turn_fov)
        self.resize_short = int(resize_short)
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        self.hint = hint
        self.selection: Selection = select(list(packs), cfg, split, part)
        sizes = [s.n for s in self.selection.scenes]
        if mode == "once":
            self.probs = [n / sum(sizes) for n in sizes]
        else:
            self.probs = scene_probabilities(cfg, self.selection.identities, sizes)
        self.epoch_samples = epoch_samples(self.probs, sizes, cfg.epoch_samples)
        self.schedule: Schedule = make_schedule(
            mode=mode, seed=self.seed, batch_size=batch_size, rank=rank, world_size=world_size,
            workers=cfg.workers, block=cfg.shuffle_buffer, probs=self.probs,
            scenes=self.selection.identities,
            scene_shards=[s.shards for s in self.selection.scenes],
            shard_sizes=[sh.n for sh in self.selection.shards],
            epoch_samples=self.epoch_samples)
        self.image_hw = self._check_geometry()
        self._batches = 0  # batches handed out since the stream's start
        self.skipped: list[str] = []
        self.skipped_per_shard: Counter[str] = Counter()

    # ------------------------------------------------------------------ public API

    @property
    def scenes(self) -> list[tuple[str, str]]:
        """The ``(dataset, scene)`` identities; position = the ``scene`` index in batches."""
        return self.selection.identities

    def num_samples(self) -> int:
        """Samples in the selected part (all ranks together)."""
        return self.selection.num_samples

    @property
    def batches_per_epoch(self) -> int:
        """Batches per rank in an epoch (shuffled modes) or in the whole pass (``once``)."""
        return self.schedule.epoch_batches

    @property
    def epoch(self) -> int:
        """The current epoch (0-based): completed epochs, in ``epoch`` and ``infinite`` mode."""
        return self._batches // max(1, self.schedule.epoch_batches)

    def loader(self) -> _Loader:
        """An iterable over the next batches, made by ``data.workers`` loader workers:
        endless (``infinite``), to the end of the current epoch (``epoch``), or the rest of
        the pass, a new pass once one is complete (``once``). ``len()`` of it: the batches
        it will yield (``infinite``: a very large number)."""
        start, n = self._batches, self.schedule.epoch_batches
        if self.mode == "infinite":
            return _Loader(self, start, None)
        if self.mode == "once":  # n may be 0: a rank with no share of a tiny selection
            if start >= n:
                start = self._batches = 0
            return _Loader(self, start, n)
        return _Loader(self, start, (start // n + 1) * n)

    def state_dict(self) -> dict[str, Any]:
        """Where the stream is, as plain data (``torch.load(weights_only=True)`` accepts it)."""
        return {"format": STATE_FORMAT, "batches": self._batches, "epoch": self.epoch,
                **self._identity()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`state_dict`; refuses one made by a different stream."""
        got = state.get("format") if isinstance(state, dict) else state
        if got != STATE_FORMAT:
            raise StreamError(f"the saved stream state (format {got!r}) is not one this msapr "
                              f"version writes (format {STATE_FORMAT})")
        mine = self._identity()
        diff = [f"{k}: saved {state.get(k)!r}, now {mine[k]!r}" for k in _STATE_CHECKED
                if state.get(k) != mine[k]]
        if diff:
            raise StreamError(
                "cannot resume the data stream exactly, it differs from the saved one ("
                + "; ".join(diff) + "). Resume with the same packs, data settings, seed, "
                "world size and batch size, or start the data order afresh")
        self._batches = int(state["batches"])

    # ------------------------------------------------------------------ internals

    def _all_skipped(self, batches: int) -> None:
        shown = ", ".join(f"{sh} ({n})" for sh, n in self.skipped_per_shard.most_common(3))
        raise StreamError(
            f"every sample of the last {batches} batch(es) was malformed and skipped "
            f"(data.on_error=\"skip\"; {sum(self.skipped_per_shard.values())} skipped in all, "
            f"most in {shown}); the first: {self.skipped[0]}. These data cannot train or "
            "evaluate: check the packs with `msapr verify` and re-pack them with `msapr pack`")

    def _identity(self) -> dict[str, Any]:
        sel = self.selection
        digest = hashlib.blake2b(digest_size=16)
        for info in sel.scenes:
            digest.update(f"{info.dataset}/{info.scene}\n".encode())
            for i in info.shards:
                sh = sel.shards[i]
                digest.update(f"{sh.rel} {sh.n}\n".encode())
        digest.update(json.dumps([round(p, 12) for p in self.probs]).encode())
        digest.update(str(self.epoch_samples).encode())
        return {"mode": self.mode, "seed": self.seed, "batch_size": self.batch_size,
                "world_size": self.world_size, "workers": self.schedule.workers,
                "shuffle_buffer": self.schedule.block, "image_size": self.image_size,
                "crop": self.crop, "resize_short": self.resize_short, "split": sel.split,
                "part": sel.part, "selection": digest.hexdigest()}

    def _check_geometry(self) -> tuple[int, int]:
        """The delivered ``(H, W)``; a clear error now rather than a bad batch later."""
        delivered: dict[tuple[int, int], str] = {}
        for info in self.selection.scenes:
            if info.n == 0:
                continue
            for w, h in info.sizes:
                delivered.setdefault(resized_size(w, h, self.resize_short),
                                     f"{info.dataset}/{info.scene}")
        if self.image_size is not None:
            (w, h), where = min(delivered.items(), key=lambda kv: min(kv[0]))
            if self.image_size > min(w, h) or self.image_size < 1:
                raise StreamError(
                    f"image_size={self.image_size} does not fit the selected images: the "
                    f"smallest is {w}x{h} (scene {where}" + (
                        f", after resize_short={self.resize_short}" if self.resize_short else "")
                    + "). Use a crop no larger than the images' short side, or re-pack with a "
                    "larger --resize-short")
            return self.image_size, self.image_size
        if len(delivered) > 1:
            shown = ", ".join(f"{w}x{h} ({where})" for (w, h), where in sorted(delivered.items()))
            raise StreamError(
                f"the selected images do not all have one size ({shown}); pass image_size "
                "(the crop, e.g. augment.crop) so that each image is cropped to a square in "
                "the loader")
        (w, h), = delivered
        return h, w

    def _dataset(self, start: int, end: int | None, ring: _Ring | None = None
                 ) -> _StreamDataset:
        cfg = self.cfg
        cache = (ShardCache(cfg.cache_dir, int(cfg.cache_max_gb * 1e9)) if cfg.cache_dir
                 else None)
        return _StreamDataset(self.selection, self.schedule, start, end, self.image_size,
                              self.crop, self.resize_short, cfg.decode_scale, cfg.on_error,
                              cache, Retry(attempts=cfg.io_retries + 1), ring, self.image_hw,
                              self.hint, cfg.verify, self.crop_shift, self.crop_turn_fov)


class _Loader:
    """What :meth:`SceneStream.loader` returns: iterating it starts the loader workers
    (``data.workers``; 0: batches are made in this process) and ends them when the iteration
    ends, is closed, or is dropped."""

    def __init__(self, stream: SceneStream, start: int, end: int | None):
        self._stream, self._start, self._end = stream, start, end

    def __len__(self) -> int:
        return (self._end - self._start) if self._end is not None else (1 << 62)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        s = self._stream
        if s._batches != self._start:
            raise StreamError("this loader was already used; call stream.loader() again")
        workers = s.cfg.workers
        ring = _Ring.make(workers, _PREFETCH, s.batch_size, s.image_hw)
        dataset = s._dataset(self._start, self._end, ring)
        pool: ForkedWorkers | None = None
        count = self._end - self._start if self._end is not None else None
        if count == 0:
            wires: Iterator[_Wire] = iter(())
        elif workers == 0:  # in this process
            wires = dataset.batches(0)
        elif ring is not None:  # forked workers (Linux): msapr.pipeline.forked
            pool = ForkedWorkers(dataset.batches, workers, ahead=_PREFETCH,
                                 init=functools.partial(_worker_init, os.getpid()))
            wires = _in_turn(pool, count)
        else:  # spawned workers: torch's DataLoader, which pickles the dataset for each
            wires = iter(DataLoader(
                dataset, batch_size=None, collate_fn=_as_made, num_workers=workers,
                pin_memory=s.pin_memory, prefetch_factor=_PREFETCH,
                worker_init_fn=functools.partial(_worker_init, os.getpid()),
                # Its own generator: iterating never draws from (and shifts) the global RNG.
                generator=torch.Generator().manual_seed(s.seed)))
        pin = s.pin_memory and (workers == 0 or pool is not None)
        # Consecutive batches whose every sample was skipped; an epoch's worth of them (a
        # whole `once` pass) means the data are unusable (see SceneStream).
        empty, delivered = 0, 0
        limit = max(1, s.schedule.epoch_batches)
        try:
            for i, wire in enumerate(wires):
                if wire.error is not None:
                    raise ShardError(wire.error)
                for shard, message in wire.skipped:
                    s.skipped.append(message)
                    s.skipped_per_shard[shard] += 1
                s._batches += 1
                n = len(wire.keys)
                delivered += n
                empty = 0 if n or not wire.skipped else empty + 1
                if empty >= limit:
                    s._all_skipped(empty)
                batch = (wire.pin_memory() if pin else wire).tensors()  # out of the ring
                if pool is not None:
                    pool.release(i % workers)
                yield batch
            if s.mode == "once" and not delivered and s.skipped:
                s._all_skipped(self._end - self._start)
        finally:
            if pool is not None:
                pool.close()
            if ring is not None:
                _RINGS.pop(ring.id, None)


def _in_turn(pool: ForkedWorkers, n: int | None) -> Iterator[_Wire]:
    """The loader's ``n`` batches (``None``: endless), batch ``i`` from worker ``i % W``:
    the rank's batch order (:meth:`Schedule.worker_batches`)."""
    workers = len(pool.pids)
    for i in itertools.count() if n is None else range(n):
        yield pool.get(i % workers)


_PREFETCH = 2  # batches each loader worker makes ahead
_RINGS: dict[int, _Ring] = {}  # the rings of this process's running loaders, by id
_RING_IDS = itertools.count()


class _Ring:
    """Shared memory for the images of the batches in flight from the loader workers:
    an anonymous shared mapping made before the workers fork, ``slots`` batch images per
    worker. A worker collates its ``c``-th batch straight into its slot ``c % slots`` and
    sends the rest of the batch (small) through its pipe; the main process copies the image
    out when the batch arrives. A worker is never more than ``prefetch`` batches ahead of
    the batches the main process has copied out (:mod:`~msapr.pipeline.forked`'s tokens), so
    with ``slots = prefetch + 3`` a slot is never rewritten before it is read; each slot's
    header holds the batch number written into it, checked before and after the copy.
    Measured here this saves the worker the pickling and the pipe transfer of the images (a
    tenth of its time). Only with forked workers (Linux' default), where the mapping is
    inherited."""

    def __init__(self, workers: int, slots: int, shape: tuple[int, ...]):
        self.id = next(_RING_IDS)
        self.workers, self.slots, self.shape = workers, slots, shape
        self.slot_bytes = int(np.prod(shape))
        self.head = 64 * (-(-8 * workers * slots // 64))
        self.buf = mmap.mmap(-1, self.head + workers * slots * self.slot_bytes)
        self._headers: np.ndarray | None = None
        _RINGS[self.id] = self

    @classmethod
    def make(cls, workers: int, prefetch: int, batch: int, hw: tuple[int, int]
             ) -> _Ring | None:
        method = torch.multiprocessing.get_start_method(allow_none=True)
        if workers < 1 or not sys.platform.startswith("linux") or method not in (None,
                                                                                  "fork"):
            return None
        return cls(workers, prefetch + 3, (batch, *hw, 3))

    def __getstate__(self):
        raise TypeError("the loader's shared ring reaches workers by fork only")

    def headers(self) -> np.ndarray:
        if self._headers is None:
            self._headers = np.frombuffer(self.buf, np.int64, self.workers * self.slots)
        return self._headers

    def slot(self, worker: int, index: int) -> tuple[int, np.ndarray]:
        """``(header index, the slot's (B, H, W, 3) array)``."""
        k = worker * self.slots + index % self.slots
        data = np.frombuffer(self.buf, np.uint8, self.slot_bytes,
                             self.head + k * self.slot_bytes).reshape(self.shape)
        return k, data


def _worker_init(parent: int, worker_id: int) -> None:
    """A loader worker ends with the process ``parent`` that iterates the loader, however it
    ends (kill -9 included: :func:`die_with_parent`), computes on one thread (the cores
    belong to the process that trains or evaluates: msapr.model.threads) and ignores
    SIGTERM/SIGUSR1: a scheduler signals every process of a job, the trainer then finishes
    its step and ends its workers itself (msapr.train.signals); a worker killed first would
    fail the step instead."""
    die_with_parent(parent)
    torch.set_num_threads(1)
    for name in ("SIGTERM", "SIGUSR1"):
        sig = getattr(signal, name, None)
        if sig is not None:
            signal.signal(sig, signal.SIG_IGN)


def _as_made(batch: _Wire) -> _Wire:
    """The DataLoader's collate: the dataset makes whole batches."""
    return batch


class _Wire:
    """A batch on its way from a worker: numpy arrays, sent by value through the worker's
    pipe. Measured here, that costs the worker less than torch's shared-memory tensors (a new
    shared-memory file, its page faults and a file-descriptor transfer for every tensor of
    every batch). :meth:`tensors` makes the tensors in the main process, :meth:`pin_memory`
    pinned ones (also called by a DataLoader's pin-memory thread)."""

    def __init__(self, arrays: dict[str, Any] | None = None, keys: list[str] | None = None,
                 skipped: list[tuple[str, str]] | None = None, error: str | None = None,
                 ring: tuple[int, int, int, int] | None = None):
        self.arrays, self.keys = arrays or {}, keys or []
        self.skipped, self.error = skipped or [], error
        self.ring = ring  # (ring id, slot, batch number, images): the image is in a _Ring
        self._tensors: dict[str, Any] | None = None

    def _image_from_ring(self, pin: bool = False) -> None:
        """Copy the image out of its ring slot: into pinned memory with ``pin`` (one copy)."""
        ring_id, k, number, n = self.ring
        ring = _RINGS.get(ring_id)
        if ring is None:
            raise StreamError("a batch arrived after its loader was closed")
        headers = ring.headers()
        _, data = ring.slot(k // ring.slots, k % ring.slots)
        image = None
        if headers[k] == number:
            image = torch.from_numpy(data[:n]).pin_memory() if pin else np.array(data[:n])
        if image is None or headers[k] != number:
            raise StreamError(f"batch {number}'s image was overwritten before it was read "
                              "(a loader bug); set data.workers=0 and report it")
        self.arrays["image"] = image
        self.ring = None

    def tensors(self) -> dict[str, Any]:
        """The batch in the documented format; the image is channels-last in memory."""
        if self._tensors is None:
            if self.ring is not None:
                self._image_from_ring()
            t = {k: v if isinstance(v, torch.Tensor) else torch.from_numpy(v)
                 for k, v in self.arrays.items()}
            t["image"] = t["image"].permute(0, 3, 1, 2)  # (B, H, W, 3) -> (B, 3, H, W)
            t["key"] = self.keys
            self._tensors = t
        return self._tensors

    def pin_memory(self, device: str | None = None) -> _Wire:
        """The batch with its tensors in pinned memory (the image copied once, from its ring
        slot when it is in one)."""
        from_ring = self.ring is not None and self._tensors is None
        if from_ring:
            self._image_from_ring(pin=True)
        t = self.tensors()
        for k, v in t.items():
            if isinstance(v, torch.Tensor) and not (from_ring and k == "image"):
                t[k] = v.pin_memory()
        return self


class _StreamDataset(IterableDataset):
    """The per-worker batch maker; plain data, so loader workers get a copy."""

    def __init__(self, selection: Selection, schedule: Schedule, start: int, end: int | None,
                 image_size: int | None, crop: str, resize_short: int, decode_scale: bool,
                 on_error: str, cache: ShardCache | None = None, retry: Retry | None = None,
                 ring: _Ring | None = None, hw: tuple[int, int] = (0, 0),
                 hint: str = SKIP_HINT, verify: str = "never", crop_shift: float = 1.0,
                 crop_turn_fov: float = 0.0):
        super().__init__()
        self.ring, self.hw = ring, hw  # hw: the delivered (H, W) of every image
        self.identities = selection.identities
        self._made = 0  # batches this worker has made (its ring slot is _made % slots)
        self._worker = 0
        self.sel, self.sched = selection, schedule
        self.start, self.end = start, end
        self.image_size, self.crop = image_size, crop
        self.resize_short, self.decode_scale, self.on_error = resize_short, decode_scale, on_error
        self.cache, self.retry = cache, retry or Retry()
        self.hint, self.verify = hint, verify
        self.crop_shift = crop_shift
        self.crop_turn_fov = crop_turn_fov
        # Whether the batch being made verifies (data.verify): its samples are then read with
        # the members after their images. Verifying batches come first (_verifies), so a
        # sample read ahead for a later batch is read at least as carefully as it needs.
        self._checking = True

    def __iter__(self) -> Iterator[_Wire]:
        """A torch DataLoader worker's batches (platforms that do not fork)."""
        info = get_worker_info()
        if info is None:
            self.ring = None  # in the main process: no copy to save
        return self.batches(info.id if info is not None else 0)

    def batches(self, worker: int) -> Iterator[_Wire]:
        """Worker ``worker``'s batches, in order (see :meth:`Schedule.worker_batches`)."""
        self._worker = worker
        try:
            if self.sched.mode == "once":
                yield from self._once(worker)
            else:
                yield from self._shuffled(worker)
        except MsaprError as e:
            # Raised again in the main process, as itself, without a worker traceback.
            yield _Wire(error=str(e))

    def _reader(self, shard: int, skip: int) -> Iterator[RawSample]:
        return read_selected(self.sel.shards[shard], skip=skip, on_error=self.on_error,
                             cache=self.cache, retry=self.retry, hint=self.hint,
                             members=lambda: self._checking)

    def _shuffled(self, worker: int) -> Iterator[_Wire]:
        sched = self.sched
        batches = sched.worker_batches(self.start, self.end, worker)
        if not batches:
            return
        consumer = sched.consumer(batches.start % sched.workers)
        emitter = _Emitter(self, consumer, (batches.start // sched.workers) * sched.batch_size)
        crops = sched.crop_draws(consumer)
        for g in batches:
            j = g // sched.workers
            self._checking = self._verifies(g)
            samples = emitter.take(sched.batch_size)
            yield self._batch(samples, crops.batch(j, len(samples)), g, verify=self._checking)

    def _once(self, worker: int) -> Iterator[_Wire]:
        sched = self.sched
        a, b = sched.once_range()
        cursor = _OnceCursor(self)
        crops = sched.crop_draws(sched.rank)
        for g in sched.worker_batches(self.start, self.end, worker):
            lo, hi = a + g * sched.batch_size, min(a + (g + 1) * sched.batch_size, b)
            self._checking = self._verifies(g)
            samples = cursor.read(lo, hi)
            yield self._batch(samples, crops.batch(g, len(samples)), g, verify=self._checking)

    def _verifies(self, g: int) -> bool:
        """Whether batch ``g`` is checked against the manifests (``data.verify``): always,
        never, or in the stream's first epoch of batches (every ``once`` pass is one)."""
        if self.verify == "never":
            return False
        return self.verify == "always" or g < max(1, self.sched.epoch_batches)

    def _batch(self, samples: list[RawSample], u: list[list[float]], g: int, *,
               verify: bool = False) -> _Wire:
        """Decode, crop and collate; ``u``: the crop draws of the batch's slots (a skipped
        sample does not move the others'). Each image is copied into the batch (a ring slot
        with workers) right after it is decoded, while it is still in the CPU's cache."""
        positions, orientations, scenes, keys, skipped = [], [], [], [], []
        widths, fovs = [], []  # with crop_turn_fov: each image's width and field of view
        turns = []  # (top, left, height, width) of each random crop, with crop_turn_fov
        size, crop, shift, fov_default = (self.image_size, self.crop, self.crop_shift,
                                          self.crop_turn_fov)
        turn = fov_default > 0 and crop != "centre" and size is not None
        if self.ring is not None:
            k, out = self.ring.slot(self._worker, self._made)
        else:
            out = np.empty((len(samples), *self.hw, 3), np.uint8)
        n = 0
        identities, resize_short, scale = self.identities, self.resize_short, self.decode_scale
        for (ux, uy), raw in zip(u, samples, strict=True):
            if raw.error is None:
                try:
                    d = decode_sample(raw, identities[raw.scene], resize_short=resize_short,
                                      decode_scale=scale, verify=verify)
                except ShardError as e:
                    if self.on_error == "fail":
                        raise ShardError(f"{e}; {self.hint}") from None
                    raw.error = str(e)
            if raw.error is not None:
                skipped.append((raw.shard, raw.error))
                continue
            img = d.image
            h, w = img.shape[:2]
            if fov_default > 0:  # the manifest's field of view, else the option's
                fov = float(raw.index.hfov[raw.row])
                widths.append(w)
                fovs.append(fov if fov == fov else fov_default)
            if size is not None:
                if crop == "centre":
                    y, x = centre_offset(h, size), centre_offset(w, size)
                else:
                    y = int(random_offset(h, size, uy, shift))
                    x = int(random_offset(w, size, ux, shift))
                img = img[y:y + size, x:x + size]
                if turn:
                    turns.append((y, x, h, w))
            out[n] = img
            n += 1
            positions.append(d.position)
            orientations.append(d.orientation)
            scenes.append(raw.scene)
            keys.append(raw.key)
            del d, img  # the decoder's next output reuses this memory, still in cache
        if fov_default > 0:
            focals = focal_px(np.asarray(widths, np.float64), np.asarray(fovs, np.float64))
        if turns:
            top, left, height, width = np.asarray(turns, np.float64).T
            orientations = turn_to_ray(np.asarray(orientations), crop_ray(
                top, left, size, height, width, focals))
        arrays = {"position": np.asarray(positions, np.float32).reshape(-1, 3),
                  "orientation": np.asarray(orientations, np.float32).reshape(-1, 4),
                  "scene": np.asarray(scenes, np.int64)}
        if fov_default > 0:
            arrays["focal"] = focals.astype(np.float32)
        ring = None
        if self.ring is not None and n:
            self._made += 1
            self.ring.headers()[k] = g
            ring = (self.ring.id, k, g, n)
        else:
            arrays["image"] = out[:n] if self.ring is None else out[:0].copy()
        return _Wire(arrays, keys, skipped, ring=ring)


class _Emitter:
    """One consumer's emitted samples: the scene-mixed source, block-shuffled."""

    def __init__(self, ds: _StreamDataset, consumer: int, first: int):
        self.ds, self.consumer = ds, consumer
        k = ds.sched.block
        self.pos = first
        self.block = -1
        self.buf: list[RawSample] = []
        self.source = _Source(ds, consumer, (first // k) * k)

    def take(self, n: int) -> list[RawSample]:
        k = self.ds.sched.block
        out = []
        for _ in range(n):
            b, r = divmod(self.pos, k)
            if b != self.block:
                raw = self.source.take(k)
                self.buf = [raw[i] for i in self.ds.sched.block_order(self.consumer, b)]
                self.block = b
            out.append(self.buf[r])
            self.pos += 1
        return out


class _Source:
    """One consumer's scene-mixed samples in draw order, starting at draw ``first``."""

    def __init__(self, ds: _StreamDataset, consumer: int, first: int):
        sched = ds.sched
        self.ds, self.consumer = ds, consumer
        self.draws = SceneDraws(sched.probs, sched.seed, consumer)
        n = len(sched.probs)
        self.visit = [0] * n  # the next visit index per scene
        self.offset = [0] * n  # samples to pass over in that visit
        self.readers: list[Iterator[RawSample] | None] = [None] * n
        for s, drawn in enumerate(self.draws.skip(first).tolist()):
            if drawn:
                self.visit[s], self.offset[s] = sched.locate(s, consumer, drawn)

    def take(self, n: int) -> list[RawSample]:
        return [self._next(s) for s in self.draws.take(n).tolist()]

    def _next(self, s: int) -> RawSample:
        while True:
            reader = self.readers[s]
            if reader is None:
                shard = self.ds.sched.consumer_visit(s, self.consumer, self.visit[s])
                reader = self.readers[s] = self.ds._reader(shard, self.offset[s])
                self.visit[s] += 1
                self.offset[s] = 0
            sample = next(reader, None)
            if sample is not None:
                return sample
            self.readers[s] = None


class _OnceCursor:
    """Reads the ``once`` order forward, jumping over whole shards it does not need."""

    def __init__(self, ds: _StreamDataset):
        self.ds = ds
        self.index = OnceIndex(ds.sched)
        self.k = -1  # position in the once order of the open shard
        self.reader: Iterator[RawSample] | None = None
        self.pos = 0  # global position of the reader's next sample

    def read(self, lo: int, hi: int) -> list[RawSample]:
        k, offset = self.index.find(lo)
        if self.reader is None or k != self.k or lo < self.pos:
            self.k, self.pos = k, lo
            self.reader = self.ds._reader(self.index.order[k], offset)
        while self.pos < lo:
            next(self.reader)
            self.pos += 1
        out = []
        while self.pos < hi:
            sample = next(self.reader, None)
            if sample is None:
                self.k += 1
                self.reader = self.ds._reader(self.index.order[self.k], 0)
                continue
            out.append(sample)
            self.pos += 1
        return out
