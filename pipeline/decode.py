"""Reading the samples the stream schedules from their shards, safely, and decoding them.

A sample is fetched where its manifest row says its image lies (``offset``, ``size``:
one local read, or part of one range request), without parsing the tar from its start; its
label is the manifest row's (:class:`msapr.pipeline.selection.SampleIndex`).

Shards are untrusted input. The tar header before the image must name the sample's image
member with the row's size, and the members that follow it under the same key must be what
the sample format says (:mod:`msapr.manifests.sample`): one image and one label, nothing
else (webdataset's decoders are not used: their defaults unpickle ``.pyd``/``.pth``
members; nothing is ever unpickled here, other members are not even read). An image whose
signature is not its extension's format, that does not decode, or whose size differs from
the row's makes the sample malformed too; read from a remote store without a cache, its
bytes must also have the row's sha256. Under ``on_error="fail"`` (the default) the first
malformed sample raises :class:`ShardError` naming the shard, the key and what is wrong;
under ``"skip"`` the sample is dropped from its batch and counted, and the stream goes on.
A shard that cannot be read at all (a remote one that stays unreadable after its retries, a
missing one, one whose sha256 differs from the pack's record) fails the same way, or under
``"skip"`` turns each of its samples into a skipped one, so every later sample keeps its
place in the schedule. The first malformed sample of a remote shard has the shard looked
at again, so the error blames what is at fault: a cached copy that is not the pack's is
fetched again (and the stream goes on), an uncached object whose sha256 is not the shard
index's is said to have changed in the bucket (with the command that uploads it again).

Images decode with :func:`msapr.manifests.images.decode_image` (libjpeg-turbo for JPEGs,
reduced-size DCT decoding where the stream's resize allows); a JPEG of which the stream
keeps only a crop decodes just that window where a libjpeg-turbo 3 library is found
(:mod:`msapr.manifests.jpeg_region`, ``data.region_decode``), the same pixels.

With ``data.verify`` (:func:`decode_sample`'s ``verify``) each sample is also checked
against its manifest row as it is read: its label member must say the row's scene, pose and
size, and its image bytes' sha256 must be the row's, so flipped bytes, swapped images or an
edited pose cannot train or evaluate silently (``msapr verify`` checks a whole pack the same
way, ahead of time). Without it (``data.verify=never``, or after the first epoch) the label
is the manifest row's, unchecked, and only the image is read (``read_selected``'s
``members``); the tar header at the recorded offset is always checked, since the sample
could not be read otherwise.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from msapr.config.errors import MsaprError
from msapr.config.run import DataConfig
from msapr.manifests import sample
from msapr.manifests.images import ImageFault, decode_image, decode_jpeg_window, resized_size
from msapr.manifests.shards import ShardReadError, ShardTruncated, read_image_at, read_sample_at
from msapr.pipeline.selection import Shard
from msapr.storage.cache import CacheError, ShardCache
from msapr.storage.reader import ByteSource, open_source
from msapr.storage.remote import DEFAULT_RETRY, RemotePath, Retry

SKIP_HINT = ('re-pack the data with `msapr pack` (or check it with `msapr verify`), or set '
             'data.on_error="skip" to skip such samples')
# For streams that must not skip (evaluation: a report covers every test image).
NO_SKIP_HINT = ("re-pack the data with `msapr pack` (or check it with `msapr verify`); "
                "evaluation reads every sample, so it cannot skip this one")


class ShardError(MsaprError):
    """A shard that is not what ``msapr pack`` writes; names the shard and the sample key."""


@dataclass(frozen=True)
class ReadPolicy:
    """How a stream's loader workers read and decode samples (plain data: each worker gets a
    copy). ``on_error``, ``verify``, ``decode_scale``, ``region_decode``: the ``data``
    settings of those names;
    ``hint``: what an error about a malformed sample tells the user to do; ``cache``: where
    remote shards are kept (``data.cache_dir``; None: read directly); ``retry``: how remote
    reads are retried (``data.io_retries``)."""

    on_error: str = "fail"
    verify: str = "never"
    decode_scale: bool = True
    region_decode: bool = True
    hint: str = SKIP_HINT
    cache: ShardCache | None = None
    retry: Retry = field(default_factory=Retry)

    @classmethod
    def from_data(cls, cfg: DataConfig, hint: str = SKIP_HINT) -> ReadPolicy:
        cache = (ShardCache(cfg.cache_dir, int(cfg.cache_max_gb * 1e9)) if cfg.cache_dir
                 else None)
        return cls(on_error=cfg.on_error, verify=cfg.verify, decode_scale=cfg.decode_scale,
                   region_decode=cfg.region_decode, hint=hint, cache=cache,
                   retry=Retry(attempts=cfg.io_retries + 1))


@dataclass(slots=True)
class RawSample:
    """A sample as read from its shard, not decoded: ``fields`` maps extension to bytes;
    ``row`` is its place in the shard's :class:`~msapr.pipeline.selection.SampleIndex`
    (its label). ``error`` is set (and ``fields`` may be empty) for a malformed sample under
    the skip policy: it keeps its place in the schedule and is dropped when batches are
    made."""

    key: str
    shard: str
    scene: int
    fields: dict[str, bytes] = field(default_factory=dict)
    error: str | None = None
    index: object = None  # the shard's SampleIndex
    row: int = -1
    hashed: bool = False  # the image's sha256 was checked when it was read
    members: bool = True  # the members after the image were read and checked


def _malformed(shard: str, key: str, why: str) -> str:
    return f"shard {shard}: sample {key!r}: {why}"


def _about(shard: str, e: Exception) -> str:
    """A storage error's message, naming the shard once."""
    text = str(e)
    return f"shard {text}" if text.startswith(shard) else f"shard {shard}: {text}"


def read_selected(shard: Shard, *, skip: int = 0, on_error: str = "fail",
                  cache: object | None = None, retry: Retry = DEFAULT_RETRY,
                  hint: str = SKIP_HINT, members: Callable[[], bool] = lambda: True
                  ) -> Iterator[RawSample]:
    """The selected samples of ``shard`` (its ``samples`` index) from the ``skip``-th on,
    in tar order, undecoded, each fetched at its recorded offset (see the module docstring).

    ``cache``: a :class:`~msapr.storage.cache.ShardCache` for remote shards (a sample that
    reads as malformed from a cached copy has the copy checked and, when it is not the
    pack's, fetched again once: :meth:`~msapr.storage.cache.ShardCache.repair`); ``hint``:
    what an error tells the user to do; ``members()``, asked as each sample is read: whether
    to read and check the members after its image (the label member, nothing else: needed
    to verify the sample, ``data.verify``), else only its image is read. Under
    ``on_error="skip"`` a malformed or unreadable sample is returned with ``error`` set, so
    the count (and every later sample's place in the schedule) stays as the manifest says.
    """
    index = shard.samples
    path = shard.path
    src: ByteSource | None = None
    try:
        try:
            src = open_source(shard.loc, sha256=shard.sha256, size=shard.bytes, cache=cache,
                              retry=retry)
        except FileNotFoundError:
            raise ShardError(f"shard {path} does not exist; check the pack with `msapr "
                             "verify`") from None
        except CacheError:  # the local cache's fault: skipping samples would not help
            raise
        except MsaprError as e:  # a remote shard that cannot be had (after retries)
            raise ShardError(_about(path, e)) from None
        # A remote shard is looked at again once, at its first malformed sample: a cached
        # copy is checked (and fetched again), an uncached object hashed.
        again = isinstance(shard.loc, RemotePath) and bool(shard.sha256)
        digest = again and cache is not None  # a verified sample of a copy is hashed here
        changed = ""  # said of every malformed sample of an object changed after packing
        dead: str | None = None  # a remote read failed for good: the rest is not tried
        for i in range(skip, shard.n):
            if dead is not None:
                yield RawSample(index.keys[i], path, shard.scene, {}, dead)
                continue
            checked = members()
            try:
                raw = _read_one(src, shard, i, checked, digest and checked)
                if raw.error and again:
                    again = False
                    fresh, changed = _look_again(shard, cache, retry)
                    if fresh is not None:
                        src.close()
                        src = fresh
                        raw = _read_one(src, shard, i, checked, digest and checked)
            except CacheError:
                raise
            except MsaprError as e:  # a remote read that failed for good mid-shard
                dead = _about(path, e)
                raw = RawSample(index.keys[i], path, shard.scene, {}, dead)
            if raw.error and changed:
                raw.error += changed
            if raw.error and on_error == "fail":
                raise ShardError(raw.error if changed else f"{raw.error}; {hint}")
            yield raw
    except ShardError as e:
        if on_error == "fail":
            raise
        for i in range(skip, shard.n):  # nothing of it yielded yet: open_source failed
            yield RawSample(index.keys[i], path, shard.scene, {}, str(e))
    finally:
        if src is not None:
            src.close()


def _look_again(shard: Shard, cache: ShardCache | None, retry: Retry
                ) -> tuple[ByteSource | None, str]:
    """After the first malformed sample of a remote shard: with a cache, a source over a
    fresh copy if the cached one is not the pack's; without one, what to say of an object
    whose sha256 is not the shard index's ("" when the object is the pack's)."""
    if cache is not None:
        return cache.repair(shard.loc, shard.sha256, shard.bytes, retry), ""
    found = hashlib.sha256(shard.loc.read_bytes(retry)).hexdigest()
    if found == shard.sha256:
        return None, ""
    return None, (f" (the object's sha256 is {found}, the pack's shard index says "
                  f"{shard.sha256}: it was changed after packing; upload it again with "
                  "`msapr pack SOURCE --out URL --check-remote`)")


def _read_one(src: ByteSource, shard: Shard, i: int, checked: bool,
              digest: bool = False) -> RawSample:
    """The ``i``-th sample of ``shard`` read from ``src`` at its recorded offset and checked
    (``checked``: with the members after its image; ``digest``: its image's sha256 too, as
    for every uncached remote read), ``error`` set when it is malformed; a remote read that
    fails for good raises (a :class:`MsaprError`)."""
    digest = digest or src.remote
    index, path, scene = shard.samples, shard.path, shard.scene
    key = index.keys[i]
    try:
        found = (read_sample_at if checked else read_image_at)(
            src, key, int(index.offset[i]), int(index.size[i]))
    except ShardTruncated as e:
        last = index.keys[i - 1] if i else "(none yet)"
        return RawSample(key, path, scene, {},
                         f"shard {path} cannot be read past sample {last!r} ({e})")
    except ShardReadError as e:
        return RawSample(key, path, scene, {}, _malformed(path, key, str(e)))
    why = (sample.check_members if checked else sample.check_image_member)(key, found.fields)
    if found.repeated:
        why = "a member is repeated, or the sample's members are not adjacent in the tar"
    if why is None and digest:
        image = found.fields[sample.image_ext(found.fields)]
        if hashlib.sha256(image).hexdigest() != index.sha256[i]:
            why = ("the image bytes differ from the manifest's sha256 (the object was changed "
                   "or corrupted after packing)")
    return RawSample(key, path, scene, found.fields,
                     _malformed(path, key, why) if why else None, index, i,
                     hashed=digest, members=checked)


@dataclass(slots=True)
class Decoded:
    image: np.ndarray  # (H, W, 3) uint8
    position: np.ndarray  # (3,) float64
    orientation: np.ndarray  # (4,) float64, w, x, y, z, camera-to-world


def decode_sample(raw: RawSample, identity: tuple[str, str], *, resize_short: int = 0,
                  decode_scale: bool = True, verify: bool = False,
                  window: tuple[int, int, int] | None = None,
                  region_decode: bool = True) -> Decoded:
    """Decode one checked sample of scene ``identity``, its label from the manifest row;
    raises :class:`ShardError` naming the shard and key when its content is malformed, or
    (``verify``: ``data.verify``) when its label member or image bytes are not the
    manifest's. ``window = (top, left, size)``: only that square of the (resized) image is
    returned, decoded alone where ``region_decode`` and the image allow."""
    index, i = raw.index, raw.row
    width, height = int(index.width[i]), int(index.height[i])
    position, orientation = index.position[i], index.orientation[i]
    try:
        if verify:  # the label is the manifest row's; the shard's copy must say the same
            if not raw.members:
                raise ShardError(_malformed(raw.shard, raw.key, "read without its label "
                                            "member, so it cannot be verified (a loader bug); "
                                            "set data.verify=never and report it"))
            why = sample.label_disagrees(raw.fields[sample.LABEL_EXT], identity, position,
                                         orientation, width, height)
            if why:
                raise ValueError(why)
        ext = sample.image_ext(raw.fields)
        image = None
        if window is not None and region_decode and ext == "jpg":
            image = decode_jpeg_window(raw.fields[ext], (height, width), window, resize_short)
        if image is None:
            image = _decoded_whole(raw.fields[ext], ext, (height, width), resize_short,
                                   decode_scale)
            if window is not None:
                top, left, size = window
                image = image[top:top + size, left:left + size]
        # After decoding: a broken image says how it is broken. A remote image read without
        # a cache was hashed already (read_selected).
        if verify and not raw.hashed and (
                hashlib.sha256(raw.fields[ext]).hexdigest() != index.sha256[i]):
            raise ValueError("the image bytes' sha256 is not the manifest's (damaged or "
                             "swapped images; data.verify)")
    except (ValueError, ImageFault) as e:
        raise ShardError(_malformed(raw.shard, raw.key, str(e))) from None
    return Decoded(image, position, orientation)


def _decoded_whole(data: bytes, ext: str, size: tuple[int, int], resize_short: int,
                   decode_scale: bool) -> np.ndarray:
    """The whole image, checked to be the manifest's ``size = (height, width)`` (resized by
    ``resize_short``); raises ValueError or ImageFault."""
    height, width = size
    image = decode_image(data, ext, resize_short=resize_short, decode_scale=decode_scale)
    if image.shape != (height, width, 3):  # resized, or not the manifest's image
        w, h = resized_size(width, height, resize_short)
        if image.shape != (h, w, 3):
            raise ValueError(f"the image decodes to shape {image.shape}, the manifest's "
                             f"{width}x{height} RGB"
                             + (f" resized to {w}x{h}" if (w, h) != (width, height) else ""))
    return image
