"""Safe reading and decoding of pack shards: only the fields msapr writes, nothing else.

Shards are untrusted input. A sample is exactly two tar members with the same key (DESIGN.md,
"Pack layout"): one image, ``<key>.jpg`` / ``.png`` / ``.webp``, and its label,
``<key>.json``. Members are read as bytes with webdataset's tar iterator and grouped here;
webdataset's decoders are not used because their defaults unpickle ``.pyd``/``.pth`` members.
Nothing is ever unpickled: any other member (``.pyd``, ``.pth``, ``.npy``, ...) makes its
sample malformed, as do a missing or duplicated member, a key outside ``[A-Za-z0-9_-]``,
image bytes whose signature is not their extension's format, an image PIL cannot decode, a
label that is not the JSON object msapr writes, or an image whose size differs from its
label's. Under ``on_error="fail"`` (the default) the first one raises :class:`ShardError`
naming the shard, the key and what is wrong; under ``"skip"`` the sample is dropped from its
batch and counted, and the stream goes on.

Images decode straight to ``uint8`` arrays ``(H, W, 3)``: JPEGs through libjpeg-turbo
(``kornia_rs``, kornia's own decoder, when installed; PIL otherwise, which gives the same
pixels), with reduced-size DCT decoding (PIL ``draft``) when the stream resizes the short
side to at most half the stored one.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from msapr.config.errors import MsaprError
from PIL import Image
from webdataset.tariterators import tar_file_iterator

try:  # kornia's libjpeg-turbo decoder, about 1.5x PIL's decode + copy on these images
    from kornia_rs.io import ImageDecoder as _RsDecoder
except ImportError:  # pragma: no cover - kornia_rs ships with kornia, but stay usable without
    _RsDecoder = None
_rs_decoder: dict[int, object] = {}  # one per process (a worker does not share its parent's)

IMAGE_FIELDS = {"jpg": "JPEG", "png": "PNG", "webp": "WEBP"}
LABEL_FIELD = "json"
_KEY = re.compile(r"[A-Za-z0-9_-]+")
_MAGIC = {"jpg": (b"\xff\xd8\xff",), "png": (b"\x89PNG\r\n\x1a\n",), "webp": (b"RIFF",)}
_HINT = ('re-pack the data with `msapr pack` (or check it with `msapr verify`), or set '
         'data.on_error="skip" to skip such samples')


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


def _check_members(shard: str, key: str, fields: dict[str, bytes]) -> str | None:
    if not _KEY.fullmatch(key):
        return _malformed(shard, key, "the key has characters outside [A-Za-z0-9_-]")
    unexpected = sorted(set(fields) - set(IMAGE_FIELDS) - {LABEL_FIELD})
    if unexpected:
        return _malformed(shard, key, f"member(s) {', '.join(f'{key}.{e}' for e in unexpected)} "
                          "are not fields msapr writes (one .jpg/.png/.webp image and one .json "
                          "label); they were not decoded")
    images = [e for e in fields if e in IMAGE_FIELDS]
    if len(images) != 1:
        return _malformed(shard, key, f"expected one image member, found {len(images)}")
    if LABEL_FIELD not in fields:
        return _malformed(shard, key, f"the label member {key}.json is missing")
    return None


def read_shard(path: str, scene: int, keep: Callable[[str], bool], expected: int, *,
               skip: int = 0, on_error: str = "fail") -> Iterator[RawSample]:
    """The samples of shard ``path`` for which ``keep(key)`` holds, in tar order, undecoded.

    Members are checked (see the module docstring), the first ``skip`` kept samples are
    passed over (read, not returned), and the number of kept samples must be ``expected``
    (the manifest's count): a shard that ends early, or holds more, is an error naming it.
    Under ``on_error="skip"`` a malformed sample is returned with ``error`` set, missing
    samples are returned as such placeholders and extra ones dropped, so the count (and every
    later sample's place in the schedule) stays as the manifest says.
    """
    kept = 0
    seen: set[str] = set()
    last = "(none yet)"

    def emit(sample: RawSample) -> Iterator[RawSample]:
        nonlocal kept
        if on_error == "fail" and sample.error:
            raise ShardError(f"{sample.error}; {_HINT}")
        kept += 1
        if kept > skip and kept <= expected:
            yield sample

    def finish(key: str, fields: dict[str, bytes], repeated: bool) -> Iterator[RawSample]:
        if not keep(key):
            return
        error = _check_members(path, key, fields)
        if repeated:
            error = _malformed(path, key, "a member is repeated, or the sample's members are "
                               "not adjacent in the tar")
        yield from emit(RawSample(key, path, scene, fields, error))

    key, fields, repeated = None, {}, False
    try:
        with open(path, "rb") as stream:
            for member in tar_file_iterator(stream):
                # "<key>.<ext>"; a name without a dot gets ext "" and a "/" fails the key
                # check: both make the sample malformed rather than silently dropped.
                base, _, ext = member["fname"].partition(".")
                if base != key:
                    if key is not None:
                        yield from finish(key, fields, repeated)
                    repeated = base in seen
                    seen.add(base)
                    key, fields, last = base, {}, base
                ext = ext.lower()
                if ext in fields:
                    repeated = True
                fields[ext] = member["data"]
            if key is not None:
                yield from finish(key, fields, repeated)
    except ShardError:
        raise
    except FileNotFoundError:
        raise ShardError(f"shard {path} does not exist; check the pack with `msapr verify`") \
            from None
    except Exception as e:  # tarfile's errors for a truncated or corrupt archive
        why = f"cannot be read past sample {last!r} ({type(e).__name__}: {e})"
        if on_error == "fail":
            raise ShardError(f"shard {path} {why}; {_HINT}") from None
        key = None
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


# ----------------------------------------------------------------------------- decoding


def _resized(width: int, height: int, short: int) -> tuple[int, int]:
    """Size after resizing the short side down to ``short`` (the rule of
    :func:`msapr.evaluate.preprocess.resized_size`: short side exact, long side rounded)."""
    s = min(width, height)
    if short <= 0 or s <= short:
        return width, height
    if width <= height:
        return short, max(short, round(height * short / s))
    return max(short, round(width * short / s)), short


def decode_image(data: bytes, ext: str, *, resize_short: int = 0,
                 draft: bool = True) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB from image bytes of format ``ext`` (``jpg``/``png``/``webp``).

    ``resize_short > 0`` shrinks the short side to that size (never enlarges), with bilinear
    filtering; for JPEGs, ``draft`` first lets the decoder skip DCT detail the resize would
    discard (1/2, 1/4, 1/8 scales). Raises ``ValueError`` for bytes that are not a decodable
    image of that format.
    """
    fmt = IMAGE_FIELDS[ext]
    if not data.startswith(_MAGIC[ext]) or (ext == "webp" and data[8:12] != b"WEBP"):
        raise ValueError(f"the bytes are not a {fmt} file (wrong signature)")
    if ext == "jpg" and resize_short <= 0 and _RsDecoder is not None:
        dec = _rs_decoder.get(os.getpid())
        if dec is None:
            dec = _rs_decoder[os.getpid()] = _RsDecoder()
        try:
            return dec.decode(data)
        except Exception as e:  # kornia_rs raises plain Exception (libjpeg-turbo's message)
            raise ValueError(f"cannot decode the {fmt} image ({e})") from None
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            im = Image.open(io.BytesIO(data), formats=[fmt])
            target = _resized(*im.size, resize_short)
            if ext == "jpg" and draft and target != im.size:
                im.draft("RGB", (min(target), min(target)))
            im = im.convert("RGB")
            if im.size != target:
                im = im.resize(target, Image.Resampling.BILINEAR, reducing_gap=None)
            return np.asarray(im)
        except (OSError, SyntaxError, ValueError, Image.DecompressionBombWarning,
                Image.DecompressionBombError) as e:
            raise ValueError(f"cannot decode the {fmt} image ({e})") from None


def decode_label(data: bytes) -> dict:
    """The label JSON as msapr writes it; raises ``ValueError`` naming the bad field."""
    try:
        label = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"the label is not UTF-8 JSON ({e})") from None
    if not isinstance(label, dict):
        raise ValueError("the label is not a JSON object")
    for name, n in (("position", 3), ("orientation", 4)):
        v = label.get(name)
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                           and math.isfinite(x) for x in v)):
            raise ValueError(f"label field {name!r} must be {n} finite numbers, got {v!r}")
    norm = math.sqrt(sum(x * x for x in label["orientation"]))
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"label orientation {label['orientation']} is not a unit quaternion")
    for name in ("dataset", "scene"):
        if not isinstance(label.get(name), str):
            raise ValueError(f"label field {name!r} must be a string, got {label.get(name)!r}")
    for name in ("width", "height"):
        if not isinstance(label.get(name), int) or isinstance(label.get(name), bool):
            raise ValueError(f"label field {name!r} must be an integer, got {label.get(name)!r}")
    return label


@dataclass
class Decoded:
    image: np.ndarray  # (H, W, 3) uint8
    position: list[float]
    orientation: list[float]  # w, x, y, z, camera-to-world


def decode_sample(raw: RawSample, identity: tuple[str, str], *, resize_short: int = 0,
                  draft: bool = True) -> Decoded:
    """Decode one checked sample of scene ``identity``; raises :class:`ShardError` naming
    the shard and key when its content is malformed."""
    try:
        label = decode_label(raw.fields[LABEL_FIELD])
        if (label["dataset"], label["scene"]) != identity:
            raise ValueError(f"the label says scene {label['dataset']}/{label['scene']}, the "
                             f"shard belongs to {identity[0]}/{identity[1]}")
        ext = next(e for e in raw.fields if e in IMAGE_FIELDS)
        image = decode_image(raw.fields[ext], ext, resize_short=resize_short, draft=draft)
        w, h = _resized(label["width"], label["height"], resize_short)
        if image.shape != (h, w, 3):
            raise ValueError(f"the image decodes to shape {image.shape}, the label's "
                             f"{label['width']}x{label['height']} RGB"
                             + (f" resized to {w}x{h}" if (w, h) != (label["width"],
                                                                 label["height"]) else ""))
    except ValueError as e:
        raise ShardError(_malformed(raw.shard, raw.key, str(e))) from None
    return Decoded(image=image, position=label["position"], orientation=label["orientation"])
