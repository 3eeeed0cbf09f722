"""The sampling cursors: which samples a loader worker reads next, in the schedule's order
(:mod:`msapr.pipeline.schedule`), from any batch on.

A cursor reads through ``read(shard, skip)``, the batch maker's reader of shard ``shard``'s
samples from its ``skip``-th on (:func:`msapr.pipeline.decode.read_selected`), undecoded, so
starting at a later batch (a resume) passes over samples without decoding them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

from msapr.pipeline.decode import RawSample
from msapr.pipeline.mixing import SceneDraws
from msapr.pipeline.schedule import OnceIndex, Schedule

Reader = Callable[[int, int], Iterator[RawSample]]  # (shard index, samples to skip)


class BlockShuffle:
    """One consumer's emitted samples (shuffled modes): its scene-mixed samples, each block of
    ``schedule.block`` emitted in the block's own permutation, from sample ``first`` on."""

    def __init__(self, schedule: Schedule, read: Reader, consumer: int, first: int):
        self.schedule, self.consumer = schedule, consumer
        k = schedule.block
        self.pos = first
        self.block = -1
        self.buf: list[RawSample] = []
        self.source = MixedSource(schedule, read, consumer, (first // k) * k)

    def take(self, n: int) -> list[RawSample]:
        k = self.schedule.block
        out = []
        for _ in range(n):
            b, r = divmod(self.pos, k)
            if b != self.block:
                raw = self.source.take(k)
                self.buf = [raw[i] for i in self.schedule.block_order(self.consumer, b)]
                self.block = b
            out.append(self.buf[r])
            self.pos += 1
        return out


class MixedSource:
    """One consumer's scene-mixed samples in draw order, starting at draw ``first``: each
    draw's scene from :class:`~msapr.pipeline.mixing.SceneDraws`, the scene's next sample
    from its shard visits."""

    def __init__(self, schedule: Schedule, read: Reader, consumer: int, first: int):
        self.schedule, self.read, self.consumer = schedule, read, consumer
        self.draws = SceneDraws(schedule.probs, schedule.seed, consumer)
        n = len(schedule.probs)
        self.visit = [0] * n  # the next visit index per scene
        self.offset = [0] * n  # samples to pass over in that visit
        self.readers: list[Iterator[RawSample] | None] = [None] * n
        for s, drawn in enumerate(self.draws.skip(first).tolist()):
            if drawn:
                self.visit[s], self.offset[s] = schedule.locate(s, consumer, drawn)

    def take(self, n: int) -> list[RawSample]:
        return [self._next(s) for s in self.draws.take(n).tolist()]

    def _next(self, s: int) -> RawSample:
        while True:
            reader = self.readers[s]
            if reader is None:
                shard = self.schedule.consumer_visit(s, self.consumer, self.visit[s])
                reader = self.readers[s] = self.read(shard, self.offset[s])
                self.visit[s] += 1
                self.offset[s] = 0
            sample = next(reader, None)
            if sample is not None:
                return sample
            self.readers[s] = None


class OnceCursor:
    """Reads the ``once`` order forward, jumping over whole shards it does not need."""

    def __init__(self, schedule: Schedule, read: Reader):
        self.read = read
        self.index = OnceIndex(schedule)
        self.k = -1  # position in the once order of the open shard
        self.reader: Iterator[RawSample] | None = None
        self.pos = 0  # global position of the reader's next sample

    def take(self, lo: int, hi: int) -> list[RawSample]:
        """Samples ``[lo, hi)`` of the ``once`` order."""
        k, offset = self.index.find(lo)
        if self.reader is None or k != self.k or lo < self.pos:
            self.k, self.pos = k, lo
            self.reader = self.read(self.index.order[k], offset)
        while self.pos < lo:
            next(self.reader)
            self.pos += 1
        out = []
        while self.pos < hi:
            sample = next(self.reader, None)
            if sample is None:
                self.k += 1
                self.reader = self.read(self.index.order[self.k], 0)
                continue
            out.append(sample)
            self.pos += 1
        return out
