"""The model's test-time preprocessing, for arbitrary image files.

Training sees images the way ``msapr pack`` stored them (short side resized down to
``--resize-short``, never up) and crops them to ``augment.crop``; at test time the crop is
the centre one (paper sec. 4, reference ``Resize(256), CenterCrop(224)``). A user's photo
of any size must go through the same two steps before it reaches the model:

1. resize so that the short side is ``resize_short`` when it is larger (the pack's rule;
   ``0`` keeps the size), and up to ``crop`` when it is smaller than the crop (training could
   never have seen such an image, so this is the least-bad choice);
2. take the centre ``crop x crop`` square.

The result is a uint8 tensor ``(3, crop, crop)``, RGB; the model converts to float and
normalises itself. :class:`Preprocessed` also keeps where the crop lies in the original
image, so attention maps can be drawn back onto the photo the user gave.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from msapr.config.errors import MsaprError
from msapr.manifests.images import ImageFault, open_image, resized_size, to_rgb
from msapr.pipeline.augment import centre_offset
from PIL import Image

# Suffixes `expand_inputs` picks from a directory (lower case). Files named explicitly are
# tried whatever their suffix.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")


class ImageReadError(MsaprError):
    """An image file that cannot be read; the message names the file and the reason."""


@dataclass(frozen=True)
class Preprocessed:
    """One image ready for the model.

    ``image``: uint8 ``(3, crop, crop)`` RGB. ``size``: the original ``(width, height)``.
    ``box``: the crop in original pixel coordinates as
    ``(left, top, right, bottom)`` floats (the crop is square in the resized image, so in the
    original it is a square of side ``crop / scale``).
    """

    image: torch.Tensor
    size: tuple[int, int]
    box: tuple[float, float, float, float]


def load_rgb(path: str | Path, min_short: int = 0) -> Image.Image:
    """Open an image file as 8-bit RGB, in the file's stored pixel order, by the pack's own
    rules (:func:`msapr.manifests.images.to_rgb`: the EXIF orientation tag is ignored, as a
    pose's camera axes refer to the stored pixels; 16-bit and transparent images convert as
    `msapr pack` converts them).

    ``min_short > 0`` lets a JPEG decode at a reduced scale (1/2, 1/4, 1/8, in the DCT) as
    long as its short side stays at least ``min_short``: a 12-megapixel photo headed for a
    256-pixel resize then decodes several times faster, and the resize that follows still
    only shrinks. Raises :class:`ImageReadError` naming the file for anything that cannot be
    decoded (missing file, not an image, truncated data, more than the pixel limit).
    """
    return _load(path, min_short)[0]


def _load(path: str | Path, min_short: int) -> tuple[Image.Image, tuple[int, int]]:
    """:func:`load_rgb` and the full-resolution ``(width, height)`` (which a reduced-scale
    decode does not have)."""
    path = Path(path)
    try:
        img = open_image(path, draft_short=min_short)
    except ImageFault as e:
        raise ImageReadError(f"{path}: {e}") from None
    return to_rgb(img), img.info["full_size"]


def preprocess_pil(img: Image.Image, crop: int, resize_short: int,
                   full_size: tuple[int, int] | None = None) -> Preprocessed:
    """Steps 1 and 2 above on an RGB PIL image. ``full_size``: the original's size when
    ``img`` was decoded at a reduced scale (the box is reported in the original's pixels)."""
    width, height = img.size
    new_w, new_h = resized_size(width, height, resize_short, min_short=crop)
    if (new_w, new_h) != (width, height):
        img = img.resize((new_w, new_h), Image.Resampling.BILINEAR, reducing_gap=None)
    left, top = centre_offset(new_w, crop), centre_offset(new_h, crop)
    img = img.crop((left, top, left + crop, top + crop))
    image = torch.from_numpy(np.asarray(img, dtype=np.uint8).copy()).permute(2, 0, 1)
    full_w, full_h = full_size or (width, height)
    sx, sy = full_w / new_w, full_h / new_h
    box = (left * sx, top * sy, (left + crop) * sx, (top + crop) * sy)
    return Preprocessed(image=image.contiguous(), size=(full_w, full_h), box=box)


def preprocess_file(path: str | Path, crop: int, resize_short: int) -> Preprocessed:
    """Load ``path`` and apply the test preprocessing (see the module docstring)."""
    min_short = max(resize_short, crop) if resize_short > 0 else 0
    img, full = _load(path, min_short)
    return preprocess_pil(img, crop, resize_short, full_size=full)


def expand_inputs(inputs: list[str | Path]) -> list[Path]:
    """Files named on the command line, with each directory replaced by its image files.

    A directory contributes the files directly inside it whose suffix is in
    ``IMAGE_SUFFIXES``, sorted by name; explicit files are kept as given (in order), so an
    unreadable one is reported later rather than silently dropped. A path that does not exist
    is kept too and reported by the reader.
    """
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files = sorted(
                f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES
            )
            out.extend(files)
        else:
            out.append(p)
    return out
