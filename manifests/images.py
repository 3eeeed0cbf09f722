"""The image rules of a pack, written once: stored formats, the short-side resize, the
conversion of any image mode to 8-bit RGB, the pixel limit, and decoding to arrays.

Used by `pack` (encode), the stream and `verify` (decode stored samples) and `predict`
(users' own files), so every path sees the same pixels for the same file.

Only Pillow, numpy, kornia_rs (when installed) and libjpeg-turbo 3 through ctypes (when
found, for windows: :mod:`msapr.manifests.jpeg_region`): no torch, so `pack` and `verify`
workers start in a fraction of a second.
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path
from typing import BinaryIO

import numpy as np
from msapr.config.errors import MsaprError
from msapr.manifests.jpeg_region import region_decoder
from msapr.storage.regular import NotARegularFile, open_regular_file
from PIL import Image, UnidentifiedImageError

try:  # kornia's libjpeg-turbo decoder, faster than PIL's decode + copy (bench/RESULTS.md)
    from kornia_rs.io import ImageDecoder as _RsDecoder
except ImportError:  # pragma: no cover - kornia_rs ships with kornia, but stay usable without
    _RsDecoder = None
_rs_decoder: dict[int, object] = {}  # one per process (a worker does not share its parent's)

# Stored image member extension -> Pillow format name (`msapr pack --image-format`).
IMAGE_FORMATS = {"jpg": "JPEG", "png": "PNG", "webp": "WEBP"}
_MAGIC = {"jpg": (b"\xff\xd8\xff",), "png": (b"\x89PNG\r\n\x1a\n",), "webp": (b"RIFF",)}

# Images with more pixels than the limit are refused everywhere (pack, stream, verify,
# predict, attention): a tiny file may claim a huge size and take gigabytes to decode. The
# default is Pillow's own decompression-bomb bound (about 89 megapixels; a 12-megapixel
# photo is far below it). One setting moves it for every command and every worker process:
# the environment variable MSAPR_MAX_PIXELS, which `msapr --max-pixels N` sets.
MAX_PIXELS = 89_478_485
MAX_PIXELS_ENV = "MSAPR_MAX_PIXELS"


class ImageFault(ValueError):
    """An image that cannot be used; the message says why (no file name: callers add it)."""


def max_pixels() -> int:
    """The pixel limit in force: ``MSAPR_MAX_PIXELS`` when set, else :data:`MAX_PIXELS`."""
    text = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not text:
        return MAX_PIXELS
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise MsaprError(f"{MAX_PIXELS_ENV}={text!r}: give the largest image to accept as a "
                         f"pixel count >= 1, e.g. {MAX_PIXELS} (the default)")
    return value


def _too_large(w: int, h: int, limit: int) -> ImageFault:
    return ImageFault(f"image is {w}x{h} = {w * h} pixels, more than the limit of {limit} (a "
                      "decompression bomb, or a photo to shrink first; `msapr --max-pixels N` "
                      f"or {MAX_PIXELS_ENV}=N raises the limit)")


def _open_bounded(fp, formats: list[str] | None, limit: int) -> Image.Image:
    """``Image.open`` (which reads the header only), refusing an image over ``limit`` pixels
    before any pixel is decoded. Pillow's own bound is lifted meanwhile, so that the one
    limit decides and the message can give the image's size."""
    bound = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None
    try:
        img = Image.open(fp, formats=formats)
    finally:
        Image.MAX_IMAGE_PIXELS = bound
    w, h = img.size
    if w * h > limit:
        raise _too_large(w, h, limit)
    return img


def resized_size(width: int, height: int, short: int, min_short: int = 0) -> tuple[int, int]:
    """``(width, height)`` after the pack's resize: the short side down to ``short`` when it
    is longer (``0``: no resize; never enlarged), then, when ``min_short`` is set, up to
    ``min_short`` when it is shorter (``predict``: a photo smaller than the crop). The short
    side is exact, the long side rounded; 640x480 -> 341x256 at 256."""
    s = min(width, height)
    target = short if 0 < short < s else s
    target = max(target, min_short)
    if target == s:
        return width, height
    scale = target / s
    if width <= height:
        return target, max(target, round(height * scale))
    return max(target, round(width * scale)), target


def to_rgb(img: Image.Image) -> Image.Image:
    """8-bit RGB in the stored pixel order, the one rule for every image mode.

    16-bit greyscale (``I;16*``) keeps its top 8 bits (Pillow's ``convert`` would clip it to
    white); 32-bit integer greyscale (``I``, whose depth the file does not say) is read as
    16-bit when a value exceeds 255 (clipped to 0..65535, top 8 bits) and as 8-bit
    otherwise; transparent pixels (``RGBA``, ``LA``, ``PA``, ``P`` with a transparent
    colour) become black, not whatever colour the file left under them; every other mode
    (``1``, ``L``, ``P``, ``CMYK``, ``YCbCr``, ``F`` clipped to 0..255, ...) goes through
    Pillow's ``convert("RGB")``. The EXIF orientation tag is ignored on purpose: a pose's
    camera axes (x right, y down) refer to the stored pixels. `pack`, `predict` and
    `attention` all convert here (the stream reads what `pack` stored: RGB).
    """
    if img.mode.startswith("I;16"):
        a = np.asarray(img, dtype=np.uint32) >> 8
        img = Image.fromarray(a.astype(np.uint8), mode="L")
    elif img.mode == "I":
        a = np.asarray(img, dtype=np.int64)
        a = (np.clip(a, 0, 65535) >> 8) if a.max(initial=0) > 255 else np.clip(a, 0, 255)
        img = Image.fromarray(a.astype(np.uint8), mode="L")
    if img.mode == "RGB":
        return img
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        img = img.convert("RGBA")
        out = Image.new("RGB", img.size)
        out.paste(img, mask=img.getchannel("A"))
        return out
    return img.convert("RGB")


def open_image(src: bytes | str | Path | BinaryIO, formats: list[str] | None = None,
               draft_short: int = 0) -> Image.Image:
    """Open and fully decode an image (so truncation is caught), within :func:`max_pixels`.

    ``formats``: the Pillow formats to accept (default: any). ``draft_short > 0`` lets a JPEG
    decode at a reduced DCT scale (1/2, 1/4, 1/8) while its short side stays at least that.
    Raises :class:`ImageFault` for anything that is not such an image; the mode is the
    file's (see :func:`to_rgb`). ``img.info["full_size"]`` keeps the ``(width, height)``
    before a reduced-scale decode.
    """
    if isinstance(src, (str, os.PathLike)):
        with _image_file(src) as f:
            return open_image(f, formats, draft_short)
    fp = io.BytesIO(src) if isinstance(src, bytes) else src
    limit = max_pixels()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = _open_bounded(fp, formats, limit)
            w, h = img.size
            if draft_short > 0 and img.format == "JPEG":
                img.draft("RGB", (draft_short, draft_short))
            img.load()
            img.info["full_size"] = (w, h)
    except ImageFault:
        raise
    except UnidentifiedImageError:
        raise ImageFault("cannot decode image (not an image Pillow can read)") from None
    except Exception as e:  # Pillow raises OSError, SyntaxError, ValueError, zlib.error, ...
        raise ImageFault(f"cannot decode image ({type(e).__name__}: {e})") from None
    return img


def _image_file(path: str | os.PathLike) -> BinaryIO:
    """The image file ``path`` opened for reading, only when it is a regular file (a FIFO
    or a device named as an image would block or never end)."""
    try:
        return open_regular_file(path)
    except NotARegularFile as e:
        raise ImageFault(f"is {e.what}, not an image file") from None
    except FileNotFoundError:
        raise ImageFault("no such file") from None
    except OSError as e:
        raise ImageFault(f"cannot be read ({e.strerror})") from None


def has_signature(data: bytes, ext: str) -> bool:
    """Whether ``data`` starts like a file of the stored format ``ext``."""
    return data.startswith(_MAGIC[ext]) and (ext != "webp" or data[8:12] == b"WEBP")


def decode_image(data: bytes, ext: str, *, resize_short: int = 0,
                 decode_scale: bool = True) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB from stored image bytes of format ``ext`` (jpg, png, webp).

    ``resize_short > 0`` shrinks the short side to that size by :func:`resized_size`
    (bilinear); for JPEGs, ``decode_scale`` first lets the decoder decode at a reduced DCT
    scale, skipping detail the resize would discard (``data.decode_scale``). Raises
    :class:`ImageFault` for bytes that are not a decodable image of ``ext``.
    """
    fmt = IMAGE_FORMATS[ext]
    if not has_signature(data, ext):
        raise ImageFault(f"the bytes are not a {fmt} file (wrong signature)")
    limit = max_pixels()
    if ext == "jpg" and _RsDecoder is not None:
        # The fast decoder whenever the image needs no resize: the stream's usual case, a
        # pack stored at the recipe's short side (341x256 under resize_short=256).
        dec = _rs_decoder.get(os.getpid())
        if dec is None:
            dec = _rs_decoder[os.getpid()] = _RsDecoder()
        try:
            size = dec.read_header(data)  # the fast decoder has no bound: check it first
            if size.width * size.height > limit:
                raise _too_large(size.width, size.height, limit)
            if resized_size(size.width, size.height, resize_short) == (size.width,
                                                                       size.height):
                return dec.decode(data)
        except ImageFault:
            raise
        except Exception:  # kornia_rs refuses some valid JPEGs (CMYK): Pillow decides
            pass  # below, and names what is wrong when the bytes are broken
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            im = _open_bounded(io.BytesIO(data), [fmt], limit)
            target = resized_size(*im.size, resize_short)
            if ext == "jpg" and decode_scale and target != im.size:
                im.draft("RGB", (min(target), min(target)))
            im = to_rgb(im)
            if im.size != target:
                im = im.resize(target, Image.Resampling.BILINEAR, reducing_gap=None)
            return np.asarray(im)
        except ImageFault:
            raise
        except Exception as e:  # OSError, SyntaxError, ValueError, Image.DecompressionBombError
            raise ImageFault(f"cannot decode the {fmt} image ({e})") from None


def decode_jpeg_window(data: bytes, size: tuple[int, int], window: tuple[int, int, int],
                       resize_short: int = 0) -> np.ndarray | None:
    """The ``crop x crop`` square at ``window = (top, left, crop)`` of the JPEG ``data``,
    which is ``size = (height, width)``, decoding only that part of it
    (:mod:`msapr.manifests.jpeg_region`): the pixels of :func:`decode_image` cut afterwards,
    as a view that the next call overwrites. None where that cannot be done (no libjpeg-turbo
    3 library, an image that ``resize_short`` shrinks, a kind of JPEG that library is not used
    for, or a damaged image): the caller then decodes the whole image, which names the
    fault."""
    height, width = size
    if (resized_size(width, height, resize_short) != (width, height)
            or not has_signature(data, "jpg") or width * height > max_pixels()):
        return None
    decoder = region_decoder()
    if decoder is None:
        return None
    top, left, crop = window
    return decoder.decode(data, size, top, left, (crop, crop))
