"""Decode, resize and encode one source image: the per-sample work that `pack` runs in parallel.

This module runs inside the worker processes; nothing it imports needs torch, so a fresh
worker starts in a fraction of a second. Everything here is deterministic: the same bytes
and :class:`EncodeSpec` give the same output bytes (Pillow's JPEG, PNG and WebP encoders
are deterministic at fixed settings).
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from pathlib import Path

from msapr.config.choices import ImageFormat, check
from msapr.config.errors import MsaprError
from msapr.manifests.images import IMAGE_FORMATS, ImageFault, open_image, resized_size, to_rgb
from msapr.pipeline.sources.archives import read_member
from msapr.storage.regular import NotARegularFile, read_regular
from PIL import Image


@dataclass(frozen=True)
class EncodeSpec:
    """How a stored image is made from a source image.

    ``resize_short``: the stored image's shorter side in pixels (aspect ratio kept, never
    upscaled); 0 keeps the source size. ``image_format``: ``jpg``, ``png`` or ``webp``.
    ``quality``: JPEG/WebP quality 1..100 (PNG is lossless and ignores it).
    """

    resize_short: int = 256
    image_format: ImageFormat = "jpg"
    quality: int = 95

    def __post_init__(self) -> None:
        check(ImageFormat, self.image_format, "--image-format")
        if self.resize_short < 0:
            raise MsaprError(f"--resize-short {self.resize_short}: use 0 (keep) or a size > 0")
        if not 1 <= self.quality <= 100:
            raise MsaprError(f"--quality {self.quality}: use a value in 1..100")


@dataclass(frozen=True)
class Encoded:
    """A stored image: its encoded bytes, size in pixels and the sha256 (hex) of the bytes."""

    data: bytes
    width: int
    height: int
    sha256: str


def encode_image(data: bytes, spec: EncodeSpec) -> Encoded:
    """Decode ``data`` fully (so truncation is caught), convert to 8-bit RGB
    (:func:`msapr.manifests.images.to_rgb`), resize (:func:`~msapr.manifests.images.resized_size`),
    encode.

    When no resize or conversion is needed and the source is already in the target format,
    the source bytes are stored as they are: re-encoding a JPEG would only lose quality.
    Raises :class:`~msapr.manifests.images.ImageFault` for an unusable image.
    """
    im = open_image(data)
    source_format, source_mode = im.format, im.mode
    width, height = im.size
    size = resized_size(width, height, spec.resize_short)
    pil_format = IMAGE_FORMATS[spec.image_format]
    if size == (width, height) and source_format == pil_format and source_mode == "RGB":
        out = data
    else:
        im = to_rgb(im)
        if size != (width, height):
            # Bilinear with Pillow's antialiasing support: what torchvision's Resize does.
            im = im.resize(size, Image.Resampling.BILINEAR)
        buf = io.BytesIO()
        if pil_format == "PNG":
            im.save(buf, "PNG")
        else:
            im.save(buf, pil_format, quality=spec.quality)
        out = buf.getvalue()
    return Encoded(out, size[0], size[1], hashlib.sha256(out).hexdigest())


def read_source(path: str, member: str | None) -> bytes:
    """The bytes of a record's image: the file ``path``, or the entry ``member`` of the zip
    ``path`` (as :meth:`Record.read_bytes`, from plain values a worker can unpickle)."""
    if member is None:
        return read_regular(path)
    return read_member(Path(path), member)


def encode_file(path: str, member: str | None, spec: EncodeSpec) -> Encoded | str:
    """Read and encode one image; a string is the reason it cannot be used."""
    try:
        data = read_source(path, member)
    except FileNotFoundError:
        return "missing image file"
    except NotARegularFile as e:
        return f"the image is {e.what}, not a file"
    except Exception as e:  # OSError, a missing zip entry, a broken archive
        return f"cannot read image ({type(e).__name__}: {e})"
    if not data:
        return "empty image file"
    try:
        return encode_image(data, spec)
    except ImageFault as e:
        return str(e)


def encode_task(task: tuple[str, str | None, EncodeSpec]) -> Encoded | str:
    """:func:`encode_file` on one ``(path, member, spec)`` tuple: a picklable pool task made
    of plain values, so that a worker never imports the readers to unpickle a Record."""
    return encode_file(*task)
