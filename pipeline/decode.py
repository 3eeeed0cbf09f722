"""Reading the samples the stream schedules from their shards, safely, and decoding them.

Shards are untrusted input. A sample must be what the sample format says
(:mod:`msapr.manifests.sample`): one image and one label member under a valid key, nothing
else (webdataset's decoders are not used: their defaults unpickle ``.pyd``/``.pth``
members; nothing is ever unpickled here). A missing, duplicated or unknown member, an image
whose signature is not its extension's format or that does not decode, a label that is not
the JSON object msapr writes, or an image whose size differs from its label's makes the
sample malformed. Under ``on_error="fail"`` (the default) the first one raises
:class:`ShardError` naming the shard, the key and what is wrong; under ``"skip"`` the sample
is dropped from its batch and counted, and the stream goes on.

Images decode with :func:`msapr.manifests.images.decode_image` (libjpeg-turbo for JPEGs,
reduced-size DCT decoding where the stream's resize allows).

With ``data.verify`` (:func:`decode_sample`'s ``expected``) each sample is also checked
against its manifest row as it is read: the image bytes' sha256 and the label's pose must be
the manifest's, so flipped bytes, swapped images or an edited manifest pose cannot train or
evaluate silently (``msapr verify`` checks a whole pack the same way, ahead of time).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from msapr.config.errors import MsaprError
from msapr.manifests import sample
from msapr.manifests.images import ImageFault, decode_image, resized_size
from msapr.manifests.shards import ShardReadError, iter_samples

SKIP_HINT = ('re-pack the data with `msapr pack` (or check it with `msapr verify`), or set '
             'data.on_error="skip" to skip such samples')
# For streams that must not skip (evaluation: a report covers every test image).
NO_SKIP_HINT = ("re-pack the data with `msapr pack` (or check it with `msapr verify`); "
                "evaluation reads every sample, so it cannot skip this one")


@dataclass(frozen=True)
class Expected:
    """A sample as its manifest row describes it (for ``data.verify``)."""

    sha256: str  # of the stored image bytes
    position: tuple[float, ...]
    orientation: tuple[float, ...]


class ShardError(MsaprError):
    """A shard that is not what ``msapr pack`` writes; names the shard and the sample key."""


@dataclass
class RawSample:
    """A sample as read from its shard, not decoded: ``fields`` maps extension to bytes.
    ``error`` is set (and ``fields`` may be empty) for a malformed sample under the skip
    policy: it keeps its place in the schedule and is dropped when batches are made."""

    key: str
    shard: str
    scene: int
    fields: dict[str, bytes] = field(default_factory=dict)
    error: str | None = None


def _malformed(shard: str, key: str, why: str) -> str:
    return f"shard {shard}: sample {key!r}: {why}"


def read_selected(path: str, scene: int, keep: Callable[[str], bool], expected: int, *,
                  skip: int = 0, on_error: str = "fail", hint: str = SKIP_HINT
                  ) -> Iterator[RawSample]:
    """The samples of shard ``path`` for which ``keep(key)`` holds, in tar order, undecoded.

    Members are checked (see the module docstring), the first ``skip`` kept samples are
    passed over (read, not returned), and the number of kept samples must be ``expected``
    (the manifest's count): a shard that ends early, or holds more, is an error naming it.
    Under ``on_error="skip"`` a malformed sample is returned with ``error`` set, missing
    samples are returned as such placeholders and extra ones dropped, so the count (and every
    later sample's place in the schedule) stays as the manifest says.
    """
    kept = 0
    last = "(none yet)"

    def emit(raw: RawSample) -> Iterator[RawSample]:
        nonlocal kept
        if on_error == "fail" and raw.error:
            raise ShardError(f"{raw.error}; {hint}")
        kept += 1
        if kept > skip and kept <= expected:
            yield raw

    try:
        for found in iter_samples(path):
            last = found.key
            if not keep(found.key):
                continue
            why = sample.check_members(found.key, found.fields)
            if found.repeated:
                why = ("a member is repeated, or the sample's members are not adjacent in the "
                       "tar")
            error = _malformed(path, found.key, why) if why else None
            yield from emit(RawSample(found.key, path, scene, found.fields, error))
    except FileNotFoundError:
        raise ShardError(f"shard {path} does not exist; check the pack with `msapr verify`") \
            from None
    except ShardReadError as e:
        why = f"cannot be read past sample {last!r} ({e})"
        if on_error == "fail":
            raise ShardError(f"shard {path} {why}; {hint}") from None
        while kept < expected:
            yield from emit(RawSample(f"{last}+{kept}", path, scene, {}, f"shard {path} {why}"))
    if kept != expected:
        msg = (f"shard {path} holds {kept} samples of the selected part, its manifest lists "
               f"{expected}: the shard and the manifest disagree; re-pack the data or check it "
               "with `msapr verify`")
        if on_error == "fail":
            raise ShardError(msg)
        while kept < expected:
            yield from emit(RawSample(f"{last}+{kept}", path, scene, {}, msg))


@dataclass
class Decoded:
    image: np.ndarray  # (H, W, 3) uint8
    position: list[float]
    orientation: list[float]  # w, x, y, z, camera-to-world


def decode_sample(raw: RawSample, identity: tuple[str, str], *, resize_short: int = 0,
                  draft: bool = True, expected: Expected | None = None) -> Decoded:
    """Decode one checked sample of scene ``identity``; raises :class:`ShardError` naming
    the shard and key when its content is malformed, or (with ``expected``, its manifest
    row) when its image bytes or pose are not the manifest's."""
    try:
        label = sample.parse_label(raw.fields[sample.LABEL_EXT])
        if (label["dataset"], label["scene"]) != identity:
            raise ValueError(f"the label says scene {label['dataset']}/{label['scene']}, the "
                             f"shard belongs to {identity[0]}/{identity[1]}")
        ext = sample.image_ext(raw.fields)
        image = decode_image(raw.fields[ext], ext, resize_short=resize_short, draft=draft)
        w, h = resized_size(label["width"], label["height"], resize_short)
        if image.shape != (h, w, 3):
            raise ValueError(f"the image decodes to shape {image.shape}, the label's "
                             f"{label['width']}x{label['height']} RGB"
                             + (f" resized to {w}x{h}" if (w, h) != (label["width"],
                                                                 label["height"]) else ""))
        if expected is not None:  # after decoding: a broken image says how it is broken
            _check_expected(raw.fields[ext], label, expected)
    except (ValueError, ImageFault) as e:
        raise ShardError(_malformed(raw.shard, raw.key, str(e))) from None
    return Decoded(image=image, position=label["position"], orientation=label["orientation"])


def _check_expected(image: bytes, label: dict, expected: Expected) -> None:
    """``data.verify``: the bytes and pose are the manifest's, or a ``ValueError`` saying
    which differs."""
    if hashlib.sha256(image).hexdigest() != expected.sha256:
        raise ValueError("the image bytes' sha256 is not the manifest's (damaged or swapped "
                         "images; data.verify)")
    for name in ("position", "orientation"):
        if tuple(float(v) for v in label[name]) != getattr(expected, name):
            raise ValueError(f"the label's {name} {label[name]} is not the manifest's "
                             f"{list(getattr(expected, name))} (an edited label or manifest; "
                             "data.verify)")
