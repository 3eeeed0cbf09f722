"""The crop geometry the stream's workers and the augmenter share."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from msapr.geometry.pose import turn_to_ray
from msapr.pipeline.crops import (
    centre_offset,
    crop_ray,
    crop_window,
    random_offset,
    turned_orientations,
)


def test_crop_maths_loads_no_torch():
    code = "import sys, msapr.pipeline.crops; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_window_is_the_centre_one_or_the_random_offsets_of_its_draws():
    assert crop_window(30, 40, 16, True, (0.9, 0.1)) == (centre_offset(30, 16),
                                                          centre_offset(40, 16)) == (7, 12)
    # u = (u_x, u_y): u_y places the top, u_x the left.
    top, left = crop_window(30, 40, 16, False, (0.9, 0.1), 0.5)
    assert (top, left) == (int(random_offset(30, 16, 0.1, 0.5)),
                           int(random_offset(40, 16, 0.9, 0.5)))
    assert crop_window(30, 40, 16, False, (0.0, 0.0)) == (0, 0)
    assert crop_window(30, 40, 16, False, (0.9999, 0.9999)) == (14, 24)


def test_turned_orientations_look_at_each_crops_centre():
    q = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    windows = [(0, 0, 30, 40), (7, 12, 30, 40)]  # a corner crop, the centre crop
    focal = np.array([35.0, 35.0])
    got = turned_orientations(q, windows, 16, focal)
    want = turn_to_ray(q, crop_ray(np.array([0, 7]), np.array([0, 12]), 16, 30, 40, focal))
    assert np.array_equal(got, want)
    assert np.allclose(got[1], q[1])  # the centre crop keeps its label
