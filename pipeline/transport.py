"""How a stream's batches travel from the loader workers that make them to the process that
takes them: the batch on the wire (:class:`WireBatch`), the shared image ring
(:class:`ImageRing`), and the workers' start-up (:class:`Transport`).

Loader workers are forked processes on Linux (:mod:`~msapr.pipeline.forked`: a pipe each way,
the images in the ring), torch DataLoader workers where processes are spawned, or none
(``data.workers=0``: batches are made in the process that takes them).
"""

from __future__ import annotations

import functools
import itertools
import mmap
import os
import signal
import sys
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np
import torch
from msapr.pipeline.forked import ForkedWorkers
from msapr.pipeline.stream_spec import StreamError
from msapr.storage.processes import die_with_parent
from torch.utils.data import DataLoader

PREFETCH = 2  # batches each loader worker makes ahead
_RINGS: dict[int, ImageRing] = {}  # the rings of this process's running loaders, by id
_RING_IDS = itertools.count()


class WireBatch:
    """A batch on its way from a worker: numpy arrays, sent by value through the worker's
    pipe, which costs the worker less than torch's shared-memory tensors would (a new
    shared-memory file, its page faults and a file-descriptor transfer for every tensor of
    every batch; bench/RESULTS.md, "Loader": "Why the transport is as it is").
    :meth:`tensors` makes the tensors in the main process, :meth:`pin_memory` pinned ones
    (also called by a DataLoader's pin-memory thread)."""

    def __init__(self, arrays: dict[str, Any] | None = None, keys: list[str] | None = None,
                 skipped: list[tuple[str, str]] | None = None, error: str | None = None,
                 ring: tuple[int, int, int, int] | None = None):
        self.arrays, self.keys = arrays or {}, keys or []
        self.skipped, self.error = skipped or [], error
        self.ring = ring  # (ring id, slot, batch number, images): the image is in a ring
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

    def pin_memory(self, device: str | None = None) -> WireBatch:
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


class ImageRing:
    """Shared memory for the images of the batches in flight from the loader workers:
    an anonymous shared mapping made before the workers fork, ``slots`` batch images per
    worker. A worker collates its ``c``-th batch straight into its slot ``c % slots`` and
    sends the rest of the batch (small) through its pipe; the main process copies the image
    out when the batch arrives. A worker is never more than ``PREFETCH`` batches ahead of
    the batches the main process has copied out (:mod:`~msapr.pipeline.forked`'s tokens), so
    with ``slots = PREFETCH + 3`` a slot is never rewritten before it is read; each slot's
    header holds the batch number written into it, checked before and after the copy.
    It saves the worker the pickling and the pipe transfer of the images (bench/RESULTS.md,
    "Loader": "Why the transport is as it is").
    Only with forked workers (Linux' default), where the mapping is inherited."""

    def __init__(self, workers: int, slots: int, shape: tuple[int, ...]):
        self.id = next(_RING_IDS)
        self.workers, self.slots, self.shape = workers, slots, shape
        self.slot_bytes = int(np.prod(shape))
        self.head = 64 * (-(-8 * workers * slots // 64))
        self.buf = mmap.mmap(-1, self.head + workers * slots * self.slot_bytes)
        self._headers: np.ndarray | None = None
        _RINGS[self.id] = self

    @classmethod
    def make(cls, workers: int, batch: int, hw: tuple[int, int]) -> ImageRing | None:
        """The ring of ``workers`` forked workers' batches of ``batch`` images ``hw``; None
        where the workers will not be forked."""
        method = torch.multiprocessing.get_start_method(allow_none=True)
        if workers < 1 or not sys.platform.startswith("linux") or method not in (None,
                                                                                  "fork"):
            return None
        return cls(workers, PREFETCH + 3, (batch, *hw, 3))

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

    def close(self) -> None:
        """Forget the ring: a batch of it that arrives later is an error."""
        _RINGS.pop(self.id, None)


class BatchSource(Protocol):
    """What a transport runs in its workers (:class:`~msapr.pipeline.assembly.BatchMaker`)."""

    ring: ImageRing | None

    def batches(self, worker: int) -> Iterator[WireBatch]: ...


def worker_init(parent: int, worker_id: int) -> None:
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


def _as_made(batch: WireBatch) -> WireBatch:
    """The DataLoader's collate: the batch maker makes whole batches."""
    return batch


def _in_turn(pool: ForkedWorkers, n: int | None) -> Iterator[WireBatch]:
    """The loader's ``n`` batches (``None``: endless), batch ``i`` from worker ``i % W``:
    the rank's batch order (:meth:`Schedule.worker_batches`)."""
    workers = len(pool.pids)
    for i in itertools.count() if n is None else range(n):
        yield pool.get(i % workers)


class Transport:
    """A loader's ``count`` batches (None: endless) from ``source``, made by ``workers``
    loader workers: forked ones where ``source`` has a ring (Linux), torch DataLoader ones
    otherwise, none with ``workers=0``. Iterate it once; :meth:`batch` makes each its
    tensors, :meth:`release` tells its worker it may make one more, :meth:`close` ends
    the workers."""

    def __init__(self, source: BatchSource, workers: int, count: int | None, *,
                 pin_memory: bool, seed: int):
        self.source, self.workers = source, workers
        self.pool: ForkedWorkers | None = None
        init = functools.partial(worker_init, os.getpid())
        if count == 0:
            self.wires: Iterator[WireBatch] = iter(())
        elif workers == 0:  # in this process
            self.wires = source.batches(0)
        elif source.ring is not None:  # forked workers (Linux): msapr.pipeline.forked
            self.pool = ForkedWorkers(source.batches, workers, ahead=PREFETCH, init=init)
            self.wires = _in_turn(self.pool, count)
        else:  # spawned workers: torch's DataLoader, which pickles the source for each
            self.wires = iter(DataLoader(
                source, batch_size=None, collate_fn=_as_made, num_workers=workers,
                pin_memory=pin_memory, prefetch_factor=PREFETCH, worker_init_fn=init,
                # Its own generator: iterating never draws from (and shifts) the global RNG.
                generator=torch.Generator().manual_seed(seed)))
        # A DataLoader pins in its own thread; the other two pin here.
        self.pin = pin_memory and (workers == 0 or self.pool is not None)

    def __iter__(self) -> Iterator[WireBatch]:
        return self.wires

    def batch(self, wire: WireBatch) -> dict[str, Any]:
        """The tensors of ``wire`` (out of the ring, pinned as asked)."""
        return (wire.pin_memory() if self.pin else wire).tensors()

    def release(self, i: int) -> None:
        """The ``i``-th batch has been taken (out of the ring): its worker may make another."""
        if self.pool is not None:
            self.pool.release(i % self.workers)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        if self.source.ring is not None:
            self.source.ring.close()
