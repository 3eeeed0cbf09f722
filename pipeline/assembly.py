"""Batch assembly: one loader worker's batches, from the samples its cursors read
(:mod:`~msapr.pipeline.cursors`) to a :class:`~msapr.pipeline.transport.WireBatch`: each
sample decoded (:mod:`~msapr.pipeline.decode`), cut to the stream's view
(:mod:`~msapr.pipeline.crops`), its label turned with the crop where the view says so, and
collated into uint8 images (straight into a ring slot with forked workers) and float32
labels.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from msapr.config.errors import MsaprError
from msapr.manifests.images import resized_size
from msapr.pipeline.crops import crop_window, focal_px, turned_orientations
from msapr.pipeline.cursors import BlockShuffle, OnceCursor
from msapr.pipeline.decode import (
    Decoded,
    RawSample,
    ReadPolicy,
    ShardError,
    decode_sample,
    read_selected,
)
from msapr.pipeline.schedule import Schedule
from msapr.pipeline.selection import Selection
from msapr.pipeline.stream_spec import StreamView
from msapr.pipeline.transport import ImageRing, WireBatch
from torch.utils.data import IterableDataset, get_worker_info

Window = tuple[int, int, int, int]  # a crop's (top, left) and its image's (height, width)


class BatchMaker(IterableDataset):
    """The batches ``g`` in ``span = (start, end)`` (``end`` None: endless) of a stream whose
    schedule is ``schedule``, each image cut to ``view`` (its crop resolved) and ``hw`` pixels
    in the end, read as ``policy`` says, the images into ``ring``'s slots when forked workers
    make them. Plain data, so loader workers get a copy."""

    def __init__(self, selection: Selection, schedule: Schedule, view: StreamView,
                 policy: ReadPolicy, hw: tuple[int, int], span: tuple[int, int | None],
                 ring: ImageRing | None = None):
        super().__init__()
        self.sel, self.sched, self.view, self.policy = selection, schedule, view, policy
        self.hw = hw  # the delivered (H, W) of every image
        self.start, self.end = span
        self.ring = ring
        self.identities = selection.identities
        self._made = 0  # batches this worker has made (its ring slot is _made % slots)
        self._worker = 0
        # Whether the batch being made verifies (data.verify): its samples are then read with
        # the members after their images. Verifying batches come first (_verifies), so a
        # sample read ahead for a later batch is read at least as carefully as it needs.
        self._checking = True

    def __iter__(self) -> Iterator[WireBatch]:
        """A torch DataLoader worker's batches (platforms that do not fork)."""
        info = get_worker_info()
        if info is None:
            self.ring = None  # in the main process: no copy to save
        return self.batches(info.id if info is not None else 0)

    def batches(self, worker: int) -> Iterator[WireBatch]:
        """Worker ``worker``'s batches, in order (see :meth:`Schedule.worker_batches`)."""
        self._worker = worker
        try:
            if self.sched.mode == "once":
                yield from self._once(worker)
            else:
                yield from self._shuffled(worker)
        except MsaprError as e:
            # Raised again in the main process, as itself, without a worker traceback.
            yield WireBatch(error=str(e))

    def _reader(self, shard: int, skip: int) -> Iterator[RawSample]:
        p = self.policy
        return read_selected(self.sel.shards[shard], skip=skip, on_error=p.on_error,
                             cache=p.cache, retry=p.retry, hint=p.hint,
                             members=lambda: self._checking)

    def _shuffled(self, worker: int) -> Iterator[WireBatch]:
        sched = self.sched
        batches = sched.worker_batches(self.start, self.end, worker)
        if not batches:
            return
        consumer = sched.consumer(batches.start % sched.workers)
        first = (batches.start // sched.workers) * sched.batch_size
        emitter = BlockShuffle(sched, self._reader, consumer, first)
        crops = sched.crop_draws(consumer)
        for g in batches:
            j = g // sched.workers
            self._checking = self._verifies(g)
            samples = emitter.take(sched.batch_size)
            yield self._batch(samples, crops.batch(j, len(samples)), g, verify=self._checking)

    def _once(self, worker: int) -> Iterator[WireBatch]:
        sched = self.sched
        a, b = sched.once_range()
        cursor = OnceCursor(sched, self._reader)
        crops = sched.crop_draws(sched.rank)
        for g in sched.worker_batches(self.start, self.end, worker):
            lo, hi = a + g * sched.batch_size, min(a + (g + 1) * sched.batch_size, b)
            self._checking = self._verifies(g)
            samples = cursor.take(lo, hi)
            yield self._batch(samples, crops.batch(g, len(samples)), g, verify=self._checking)

    def _verifies(self, g: int) -> bool:
        """Whether batch ``g`` is checked against the manifests (``data.verify``): always,
        never, or in the stream's first epoch of batches (every ``once`` pass is one)."""
        verify = self.policy.verify
        if verify == "never":
            return False
        return verify == "always" or g < max(1, self.sched.epoch_batches)

    def _batch(self, samples: list[RawSample], u: list[list[float]], g: int, *,
               verify: bool = False) -> WireBatch:
        """Decode, crop and collate; ``u``: the crop draws of the batch's slots (a skipped
        sample does not move the others'). Each image is copied into the batch (a ring slot
        with workers) right after it is decoded, while it is still in the CPU's cache."""
        if self.ring is not None:
            k, out = self.ring.slot(self._worker, self._made)
        else:
            k, out = -1, np.empty((len(samples), *self.hw, 3), np.uint8)
        labels = _Labels(self.view)
        skipped: list[tuple[str, str]] = []
        for draws, raw in zip(u, samples, strict=True):
            window = self._window(raw, draws)
            d = self._decoded(raw, verify, window)
            if d is None:
                skipped.append((raw.shard, raw.error))
                continue
            out[len(labels.keys)] = d.image
            labels.add(raw, d, window)
            del d  # the decoder's next output reuses this memory, still in cache
        return self._wire(out, k, g, labels, skipped)

    def _decoded(self, raw: RawSample, verify: bool, window: Window) -> Decoded | None:
        """The decoded sample cut to ``window``, or None for a malformed one (``raw.error``
        then says why)."""
        if raw.error is None:
            size = self.view.image_size
            try:
                return decode_sample(raw, self.identities[raw.scene],
                                     resize_short=self.view.resize_short,
                                     decode_scale=self.policy.decode_scale, verify=verify,
                                     window=None if size is None else (*window[:2], size),
                                     region_decode=self.policy.region_decode)
            except ShardError as e:
                if self.policy.on_error == "fail":
                    raise ShardError(f"{e}; {self.policy.hint}") from None
                raw.error = str(e)
        return None

    def _window(self, raw: RawSample, draws: list[float]) -> Window:
        """Where the view's window of ``raw``'s image lies (all of it without a crop), from
        the manifest's size of the image (which decoding checks)."""
        if raw.error is not None:
            return (0, 0, 0, 0)
        i = raw.row
        w, h = resized_size(int(raw.index.width[i]), int(raw.index.height[i]),
                            self.view.resize_short)
        size = self.view.image_size
        if size is None:
            return (0, 0, h, w)
        y, x = crop_window(h, w, size, self.view.crop == "centre", draws, self.view.crop_shift)
        return (y, x, h, w)

    def _wire(self, out: np.ndarray, k: int, g: int, labels: _Labels,
              skipped: list[tuple[str, str]]) -> WireBatch:
        """Batch ``g``'s wire: its labels, its ``n`` images in ``out`` (ring slot ``k``)."""
        n = len(labels.keys)
        arrays = labels.arrays()
        ring = None
        if self.ring is not None and n:
            self._made += 1
            self.ring.headers()[k] = g
            ring = (self.ring.id, k, g, n)
        else:
            arrays["image"] = out[:n] if self.ring is None else out[:0].copy()
        return WireBatch(arrays, labels.keys, skipped, ring=ring)


class _Labels:
    """The labels of a batch being assembled, as the batch format has them, and what turning
    them with their crops needs (each image's width, field of view and window)."""

    def __init__(self, view: StreamView):
        self.view = view
        self.positions: list[np.ndarray] = []
        self.orientations: list[np.ndarray] = []
        self.scenes: list[int] = []
        self.keys: list[str] = []
        self.widths: list[int] = []  # with crop_turn_fov: each image's width and field of view
        self.fovs: list[float] = []
        self.windows: list[Window] = []  # each random crop's, with crop_turn_fov

    def add(self, raw: RawSample, d: Decoded, window: Window) -> None:
        fov_default = self.view.crop_turn_fov
        if fov_default > 0:  # the manifest's field of view, else the option's
            fov = float(raw.index.hfov[raw.row])
            self.widths.append(window[3])
            self.fovs.append(fov if fov == fov else fov_default)
        if self.view.turns_labels:
            self.windows.append(window)
        self.positions.append(d.position)
        self.orientations.append(d.orientation)
        self.scenes.append(raw.scene)
        self.keys.append(raw.key)

    def arrays(self) -> dict[str, np.ndarray]:
        orientations = self.orientations
        if self.view.crop_turn_fov > 0:
            focals = focal_px(np.asarray(self.widths, np.float64),
                              np.asarray(self.fovs, np.float64))
        if self.windows:
            orientations = turned_orientations(orientations, self.windows,
                                               self.view.image_size, focals)
        arrays = {"position": np.asarray(self.positions, np.float32).reshape(-1, 3),
                  "orientation": np.asarray(orientations, np.float32).reshape(-1, 4),
                  "scene": np.asarray(self.scenes, np.int64)}
        if self.view.crop_turn_fov > 0:
            arrays["focal"] = focals.astype(np.float32)
        return arrays
