"""Where a square crop lies in an image, and what a crop does to the pose label.

The stream's loader workers cut the crop where images differ in size; the augmenter cuts it
on the device otherwise (:mod:`msapr.pipeline.augment`). Both take the offsets from here, so
the two places cut the same window for the same draws. Numpy only (no torch): a loader
worker needs nothing heavier.

A crop is treated as pose-preserving unless the images' horizontal field of view is known
(``augment.crop_turn_fov``): a random crop's orientation is then that of the camera turned
to look at the crop's centre (:func:`crop_ray`, :func:`turned_orientations`).
"""

from __future__ import annotations

import numpy as np
from msapr.config.choices import Crop
from msapr.config.run import AugmentConfig
from msapr.geometry.pose import turn_to_ray

CROPS = ("auto", "random", "centre")  # the stream's crop modes; "auto": by the stream's mode


def centre_offset(size: int, crop: int) -> int:
    """Where a centred ``crop`` starts along a side of ``size`` pixels (the test view)."""
    return (size - crop) // 2


def random_offset(size: int, crop: int, u, shift: float = 1.0):
    """Where a random ``crop`` starts along a side of ``size`` pixels, for ``u`` uniform in
    ``[0, 1)`` (a float, or an array or tensor of them): every start equally likely, or with
    ``shift < 1`` (``augment.crop_shift``) every start within ``shift`` of the half-room
    either side of the centre crop's (0: the centre crop)."""
    room = size - crop
    if shift >= 1:
        return u * (room + 1) // 1
    reach = int(shift * room / 2)
    return room // 2 - reach + u * (2 * reach + 1) // 1


def crop_window(height: int, width: int, crop: int, centred: bool, u: tuple[float, float],
                shift: float = 1.0) -> tuple[int, int]:
    """``(top, left)`` of one image's ``crop x crop`` window: the centre one (``centred``),
    else the random one of the draws ``u = (u_x, u_y)``."""
    if centred:
        return centre_offset(height, crop), centre_offset(width, crop)
    ux, uy = u
    return int(random_offset(height, crop, uy, shift)), int(random_offset(width, crop, ux, shift))


def focal_px(width, fov_deg: float) -> np.ndarray:
    """The focal length in pixels of images ``width`` pixels wide (a number or an array)
    whose horizontal field of view is ``fov_deg`` degrees."""
    return np.asarray(width, np.float64) / 2 / np.tan(np.radians(fov_deg) / 2)


def crop_ray(top, left, crop: int, height, width, focal) -> np.ndarray:
    """The direction (..., 3) in the camera's frame (x right, y down, z forward) of the centre
    of the ``crop x crop`` window at ``top``/``left`` of an image ``height x width`` whose
    focal length is ``focal`` pixels (arrays or numbers; :func:`focal_px` from a field of
    view), the principal point at the image centre: ``(dx, dy, focal)`` in pixels; the
    centre crop's is ``(0, 0, focal)``."""
    width = np.asarray(width, np.float64)
    dx = np.asarray(left, np.float64) - (width - crop) / 2
    dy = np.asarray(top, np.float64) - (np.asarray(height, np.float64) - crop) / 2
    return np.stack(np.broadcast_arrays(dx, dy, focal), axis=-1)


def turned_orientations(orientations, windows, crop: int, focal) -> np.ndarray:
    """The camera-to-world orientations ``(n, 4)`` (w, x, y, z) of ``n`` images turned to
    look at the centres of their crops; ``windows``: each crop's ``(top, left, height,
    width)`` (the last two the image's), ``focal``: each image's focal length in pixels."""
    top, left, height, width = np.asarray(windows, np.float64).T
    return turn_to_ray(np.asarray(orientations), crop_ray(top, left, crop, height, width,
                                                          focal))


def stream_crop(cfg: AugmentConfig, train: bool) -> Crop:
    """Where the stream's workers cut the crop of a training (``train``) or test batch."""
    return cfg.train_crop if train else "centre"
