"""The stream's schedule: which batch each rank and loader worker makes, from which shards.

Everything here is arithmetic on indices and seeds (no I/O), so a resumed stream recomputes
exactly where an uninterrupted one would be. Terms:

* a **rank** makes the batches ``g = 0, 1, 2, ...`` of its stream (every rank the same
  number: DDP never waits on a rank that ran out). Its ``W = max(1, workers)`` loader
  workers take turns: batch ``g`` is made by worker role ``g % W`` as that role's batch
  ``j = g // W``; the stream takes worker batches in that same round-robin order (so does
  torch's DataLoader, used where processes are spawned).
* a **consumer** is one (rank, role) pair, ``c = rank * W + role``, of ``C = world_size * W``.
  Each consumer has its own infinite sample stream; its batch ``j`` is samples
  ``[j B, (j + 1) B)`` of it.

Shuffled modes (``infinite`` and ``epoch``). A consumer's stream is built in three steps:

1. scene draws: sample ``m`` comes from scene ``s`` with probability ``p_s``
   (:class:`msapr.pipeline.mixing.SceneDraws`, seeded with ``(seed, c)``);
2. scene streams: scene ``s``'s shards are visited in passes, each pass a fresh permutation
   seeded with ``(seed, scene, pass)``; the ``t``-th shard visit of that endless sequence
   belongs to consumer ``t % C``. Every consumer thus gets shards of every scene however few
   shards a scene has (a one-shard scene is read whole by each consumer), each pass hands
   each shard to exactly one consumer, and the samples of a visit come in tar order;
3. a block shuffle: the stream is cut into blocks of ``shuffle_buffer`` samples, and each
   block is emitted in a permutation seeded with ``(seed, c, block)``. Unlike a sliding
   shuffle buffer, a block's content is known from its position, so resuming costs at most
   one block of reading (no decoding) per worker.

A batch's random crops take two doubles per slot from the consumer's own stream of them
(:class:`CropDraws`, seeded with ``(seed, c)``), batch ``j`` from double ``2 B j`` on.

``epoch`` mode cuts the same endless stream into epochs of ``epoch_batches`` batches per rank
(an epoch's size in samples is defined in :mod:`msapr.pipeline.mixing`); ``infinite`` does
not cut it. ``once`` mode (evaluation): the selected samples in a fixed order (scene index,
shard path, tar order), rank ``r`` taking the contiguous range
``[r N / world_size, (r + 1) N / world_size)`` and cutting it into batches (the last may be
smaller; ranks differ by at most one sample, so gather results at the end rather than in a
collective per batch). The data of every mode depend on ``(seed, world_size, workers,
batch_size, shuffle_buffer)`` and the selection; resuming needs the same values.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from msapr.config.run import DataConfig
from msapr.pipeline.selection import Selection, key_hash
from msapr.pipeline.stream_spec import StreamSpec

_U64 = 0xFFFFFFFFFFFFFFFF
_SHARD_TAG, _BLOCK_TAG, _CROP_TAG = 0x5A4D, 0xB10C, 0xC409


def _bits(*words: int) -> np.random.PCG64:
    """The bit generator seeded with ``words`` (each taken mod 2**64)."""
    return np.random.PCG64(np.random.SeedSequence([int(w) & _U64 for w in words]))


def _rng(*words: int) -> np.random.Generator:
    return np.random.Generator(_bits(*words))


@lru_cache(maxsize=4096)
def _pass_order(seed: int, scene_tag: int, n: int, visit_pass: int) -> tuple[int, ...]:
    return tuple(_rng(seed, _SHARD_TAG, scene_tag, visit_pass).permutation(n).tolist())


@dataclass(frozen=True)
class Schedule:
    """The schedule of one rank's stream (plain data; a copy goes to every worker)."""

    mode: str
    seed: int
    batch_size: int
    rank: int
    world_size: int
    workers: int  # logical roles per rank, max(1, loader workers)
    block: int  # shuffle block size (samples)
    probs: tuple[float, ...]  # p_s per scene index
    scene_tags: tuple[int, ...]  # per scene: a stable number from (dataset, scene)
    scene_shards: tuple[tuple[int, ...], ...]  # per scene: its shard indices
    shard_sizes: tuple[int, ...]  # per shard: samples of the selected part
    epoch_batches: int  # per rank: an epoch (shuffled modes), all batches (once)

    @property
    def consumers(self) -> int:
        return self.world_size * self.workers

    def consumer(self, role: int) -> int:
        return self.rank * self.workers + role

    def worker_batches(self, start: int, end: int | None, worker: int) -> range:
        """The rank batches ``g`` in ``[start, end)`` that loader worker ``worker`` makes
        when a loader starts at batch ``start``: every ``W``-th from ``start + worker``, so
        that the round-robin order over workers is the order of ``g``. ``end=None``:
        endless (a range too long to ever finish)."""
        stop = end if end is not None else start + (1 << 62)
        return range(start + worker, stop, self.workers)

    # -------------------------------------------------------------- shuffled modes

    def visit(self, scene: int, t: int) -> int:
        """The shard of the ``t``-th visit of ``scene``'s endless sequence of passes."""
        members = self.scene_shards[scene]
        p, j = divmod(t, len(members))
        return members[_pass_order(self.seed, self.scene_tags[scene], len(members), p)[j]]

    def consumer_visit(self, scene: int, consumer: int, i: int) -> int:
        """The shard of ``consumer``'s ``i``-th visit of ``scene``."""
        return self.visit(scene, consumer + i * self.consumers)

    def locate(self, scene: int, consumer: int, drawn: int) -> tuple[int, int]:
        """``(i, offset)``: after ``drawn`` samples of ``scene``, ``consumer`` is ``offset``
        samples into its ``i``-th visit of the scene."""
        i = 0
        while True:
            n = self.shard_sizes[self.consumer_visit(scene, consumer, i)]
            if drawn < n:
                return i, drawn
            drawn -= n
            i += 1

    def block_order(self, consumer: int, block: int) -> list[int]:
        """The emission order (a permutation of ``range(self.block)``) of a block."""
        return _rng(self.seed, _BLOCK_TAG, consumer, block).permutation(self.block).tolist()

    def crop_draws(self, consumer: int) -> CropDraws:
        """The per-sample crop draws of ``consumer``'s batches (in ``once`` mode: of the
        rank's batches, ``consumer`` the rank)."""
        return CropDraws(self.seed, consumer, self.batch_size)

    # -------------------------------------------------------------- once mode

    def once_order(self) -> list[int]:
        """The shard indices in ``once`` order: by scene index, then by path."""
        return [i for members in self.scene_shards for i in members]

    def once_range(self) -> tuple[int, int]:
        """This rank's samples ``[a, b)`` of the ``once`` order."""
        n = sum(self.shard_sizes[i] for i in self.once_order())
        return self.rank * n // self.world_size, (self.rank + 1) * n // self.world_size


class CropDraws:
    """The crop draws of one consumer's batches: two uniforms in ``[0, 1)`` per sample.

    Batch ``j``'s draws are doubles ``[2 B j, 2 B j + 2 n)`` of one PCG64 stream seeded with
    ``(seed, consumer)`` (``B`` the batch size, ``n`` the batch's samples). Each double is
    one 64-bit output, so the generator jumps to any batch (``PCG64.advance``) and a resumed
    stream draws what an uninterrupted one does, without seeding a generator per batch
    (which costs a loader worker more; bench/RESULTS.md, "Loader").
    """

    def __init__(self, seed: int, consumer: int, batch_size: int):
        self._bits = _bits(seed, _CROP_TAG, consumer)
        self._gen = np.random.Generator(self._bits)
        self._per_batch = 2 * batch_size
        self._at = 0  # doubles drawn so far

    def batch(self, j: int, n: int) -> list[list[float]]:
        """The ``n`` ``[u_x, u_y]`` pairs of batch ``j`` (Python floats)."""
        start = j * self._per_batch
        if start != self._at:  # mod 2**128, the state's period: backwards too
            self._bits.advance((start - self._at) % (1 << 128))
        self._at = start + 2 * n
        return self._gen.random((n, 2)).tolist()


def epoch_batches(epoch_samples: int, batch_size: int, world_size: int) -> int:
    """Batches per rank in an epoch of ``epoch_samples`` draws (rounded up, at least one)."""
    return max(1, math.ceil(epoch_samples / (batch_size * world_size)))


class OnceIndex:
    """Cumulative sample offsets of the ``once`` order, to find where a position lies."""

    def __init__(self, schedule: Schedule):
        self.order = schedule.once_order()
        self.starts = [0]
        for i in self.order:
            self.starts.append(self.starts[-1] + schedule.shard_sizes[i])

    def find(self, pos: int) -> tuple[int, int]:
        """``(k, offset)``: position ``pos`` is sample ``offset`` of shard ``order[k]``."""
        k = bisect.bisect_right(self.starts, pos) - 1
        return k, pos - self.starts[k]


def scene_tag(dataset: str, scene: str) -> int:
    """A stable 63-bit number for a scene identity (seeds its shard passes)."""
    return key_hash(f"{dataset}/{scene}") >> 1


def make_schedule(spec: StreamSpec, rank: int, world_size: int, data: DataConfig,
                  selection: Selection, probs: Sequence[float], epoch_samples: int) -> Schedule:
    """The schedule of rank ``rank`` of ``world_size`` streaming ``spec`` over ``selection``
    (its scenes drawn with ``probs``, ``epoch_samples`` draws an epoch) with ``data.workers``
    loader workers and blocks of ``data.shuffle_buffer``."""
    scene_shards = [s.shards for s in selection.scenes]
    shard_sizes = [sh.n for sh in selection.shards]
    batch_size = spec.batch_size
    if spec.mode == "once":
        n = sum(shard_sizes[i] for members in scene_shards for i in members)
        a, b = rank * n // world_size, (rank + 1) * n // world_size
        batches = math.ceil((b - a) / batch_size)
    else:
        batches = epoch_batches(epoch_samples, batch_size, world_size)
    return Schedule(mode=spec.mode, seed=int(spec.seed), batch_size=batch_size, rank=rank,
                    world_size=world_size, workers=max(1, data.workers),
                    block=max(1, data.shuffle_buffer), probs=tuple(probs),
                    scene_tags=tuple(scene_tag(d, s) for d, s in selection.identities),
                    scene_shards=tuple(tuple(m) for m in scene_shards),
                    shard_sizes=tuple(shard_sizes), epoch_batches=batches)
