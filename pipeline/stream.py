"""The training and evaluation data stream: uint8 batches from one or more packs.

```python
spec = StreamSpec(split="train", part="train", batch_size=8, seed=0, mode="infinite",
                  view=StreamView.from_augment(run_cfg.augment, train=True))
stream = SceneStream([Path("data/7scenes")], run_cfg.data, spec, rank=rank, world_size=world)
for batch in stream.loader():       # endless in "infinite" mode
    ...                             # batch["image"]: uint8 (B, 3, H, W), see SceneStream
    state = stream.state_dict()     # plain data, for the checkpoint
```

Stages, in order (each in its own module): what is asked (:mod:`~msapr.pipeline.stream_spec`),
select scenes and shards from the packs' manifests (:mod:`~msapr.pipeline.selection`), mix
scenes (:mod:`~msapr.pipeline.mixing`), schedule shards over ranks and loader workers and
shuffle (:mod:`~msapr.pipeline.schedule`), read the scheduled samples
(:mod:`~msapr.pipeline.cursors`), decode them safely (:mod:`~msapr.pipeline.decode`), crop
to a common size where image sizes differ (:mod:`~msapr.pipeline.crops`) and collate uint8
batches (:mod:`~msapr.pipeline.assembly`), carry them from the loader workers and pin them
(:mod:`~msapr.pipeline.transport`, :mod:`~msapr.pipeline.forked`). This module is the
public stream and its resume state. Augmentation and the conversion to float happen on the
training device (:mod:`msapr.pipeline.augment`).
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from msapr.config.run import DataConfig
from msapr.manifests import jpeg_region
from msapr.pipeline.assembly import BatchMaker
from msapr.pipeline.decode import ReadPolicy, ShardError
from msapr.pipeline.mixing import epoch_samples, scene_probabilities
from msapr.pipeline.schedule import Schedule, make_schedule
from msapr.pipeline.selection import Selection, select
from msapr.pipeline.stream_spec import StreamError, StreamSpec, StreamView
from msapr.pipeline.transport import ImageRing, Transport
from msapr.storage.remote import RemotePath, location

__all__ = ["SceneStream", "StreamError", "StreamSpec", "StreamView", "distributed_place"]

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


class SceneStream:
    """Batches of the selected scenes, deterministic, resumable, the same count on every rank.

    Args:
        packs: packs made by ``msapr pack`` (``--data``, repeatable): local folders or URLs
            (``s3://bucket/pack``, ``gs://``, ``az://``, ``https://``, ``pipe:...``; read
            with ``cfg.storage_options``, remote shards through ``cfg.cache_dir``), mixed
            freely. Where a pack lies changes nothing in the data or the state.
        cfg: what to select and how to mix (``DataConfig``; ``cfg.workers`` loader workers).
        spec: what to stream (:class:`~msapr.pipeline.stream_spec.StreamSpec`: split, part,
            mode, batch size, seed, the view that cuts each image, a precomputed selection);
            ``options`` replace its fields by name, the view's among them
            (``SceneStream(packs, cfg, batch_size=8, image_size=224)``).
        rank, world_size: this process's place among the data-parallel ranks; by default
            from ``torch.distributed`` when its process group is initialised (a plain
            PyTorch DDP script needs nothing more), else 0 and 1.
        pin_memory: pin batches for fast copies to the GPU (default: when CUDA is available).

    In ``epoch`` mode ``loader()`` yields the rest of the current epoch,
    :attr:`batches_per_epoch` batches on every rank. For a recipe, pass
    ``view=StreamView.from_augment(run_cfg.augment, train=...)``: its crop, cut here; JPEGs
    decode at a reduced DCT scale where ``resize_short`` allows (``data.decode_scale``).

    Batches are dicts: ``image`` uint8 ``(B, 3, H, W)`` RGB, ``position`` float32 ``(B, 3)``
    (camera centre, world), ``orientation`` float32 ``(B, 4)`` (w, x, y, z, camera-to-world),
    ``scene`` int64 ``(B,)`` (the index into :attr:`scenes`), ``key`` list[str]; with a
    view's ``crop_turn_fov`` also ``focal`` float32 ``(B,)`` (each image's focal length in
    pixels, from its field of view). Under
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

    def __init__(self, packs: Sequence[Path | RemotePath | str], cfg: DataConfig,
                 spec: StreamSpec | None = None, *, rank: int | None = None,
                 world_size: int | None = None, pin_memory: bool | None = None,
                 **options: Any):
        spec = (spec or StreamSpec()).with_options(**options)
        if rank is None or world_size is None:
            dist_rank, dist_world = distributed_place()
            rank = dist_rank if rank is None else rank
            world_size = dist_world if world_size is None else world_size
        if not 0 <= rank < world_size:
            raise StreamError(f"rank={rank} is not in 0..world_size-1 (world_size={world_size})")
        cfg.validate()
        self.cfg = cfg
        self.rank, self.world_size = rank, world_size
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        self.selection: Selection = _given_selection(spec, packs, cfg)
        self.spec = StreamSpec(spec.split, spec.part, spec.mode, spec.batch_size, spec.seed,
                               spec.view.for_mode(spec.mode), self.selection, spec.hint)
        sizes = [s.n for s in self.selection.scenes]
        if spec.mode == "once":
            self.probs = [n / sum(sizes) for n in sizes]
        else:
            self.probs = scene_probabilities(cfg, self.selection.identities, sizes)
        self.epoch_samples = epoch_samples(self.probs, sizes, cfg.epoch_samples)
        self.schedule: Schedule = make_schedule(self.spec, rank, world_size, cfg,
                                                self.selection, self.probs,
                                                self.epoch_samples)
        self.image_hw = self.spec.view.delivered_hw(self.selection)
        self._batches = 0  # batches handed out since the stream's start
        self.skipped: list[str] = []
        self.skipped_per_shard: Counter[str] = Counter()

    # ------------------------------------------------------------------ public API

    @property
    def mode(self) -> str:
        return self.spec.mode

    @property
    def batch_size(self) -> int:
        return self.spec.batch_size

    @property
    def seed(self) -> int:
        return int(self.spec.seed)

    @property
    def view(self) -> StreamView:
        """How each image is cut (its ``crop`` resolved for the mode)."""
        return self.spec.view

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
                "shuffle_buffer": self.schedule.block, "image_size": self.view.image_size,
                "crop": self.view.crop, "resize_short": self.view.resize_short,
                "split": sel.split,
                "part": sel.part, "selection": digest.hexdigest()}

    def _maker(self, start: int, end: int | None, ring: ImageRing | None) -> BatchMaker:
        policy = ReadPolicy.from_data(self.cfg, self.spec.hint)
        if policy.region_decode:
            jpeg_region.library()  # searched here, before the workers fork
        return BatchMaker(self.selection, self.schedule, self.view, policy, self.image_hw,
                          (start, end), ring)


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
        ring = ImageRing.make(workers, s.batch_size, s.image_hw)
        count = self._end - self._start if self._end is not None else None
        transport = Transport(s._maker(self._start, self._end, ring), workers, count,
                              pin_memory=s.pin_memory, seed=s.seed)
        # Consecutive batches whose every sample was skipped; an epoch's worth of them (a
        # whole `once` pass) means the data are unusable (see SceneStream).
        empty, delivered = 0, 0
        limit = max(1, s.schedule.epoch_batches)
        try:
            for i, wire in enumerate(transport):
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
                batch = transport.batch(wire)  # out of the ring
                transport.release(i)
                yield batch
            if s.mode == "once" and not delivered and s.skipped:
                s._all_skipped(self._end - self._start)
        finally:
            transport.close()


def _given_selection(spec: StreamSpec, packs: Sequence[Path | RemotePath | str],
                     cfg: DataConfig) -> Selection:
    """``spec``'s selection, made from the packs when it has none; a given one must come
    from these packs."""
    if spec.selection is None:
        return select(list(packs), cfg, spec.split, spec.part)
    given = {str(location(p, cfg.storage_options)) for p in packs}
    stray = sorted({info.pack for info in spec.selection.scenes} - given)
    if stray:
        raise StreamError(f"the given selection has scenes of {', '.join(stray)}, which is not "
                          f"among the stream's packs ({', '.join(sorted(given))})")
    return spec.selection
