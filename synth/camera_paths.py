"""Smooth camera paths that circle a scene's walkable floor, looking across it.

Like a person capturing a room (or a square) for 7Scenes: walk around it once or twice,
nearer the walls at times and nearer the middle at others, mostly facing the middle but
looking left and right, up and down. Every sequence of a scene draws its own path from the
same distribution, so the paths differ but cover the same poses, and a test sequence lies
among the training ones in position *and* orientation:

* position: a loop around the walkable rectangle's centre (1.25 to 2 turns, either way) whose
  distance from the centre swings between 35% and 100% of the way to the edge, so the paths
  sweep most of the floor; the eye stays at standing height;
* heading: towards the centre +-45 deg, so it turns through the full circle with each loop;
* pitch within +-18 deg, roll within +-4 deg.

A path is a function of time ``t`` in [0, 1]; ``frames`` samples it evenly, so more frames
give the same path, denser.
"""

from __future__ import annotations

import numpy as np
from msapr.geometry.pose import matrix_to_quat
from msapr.synth.scenes import Scene, scene_rng

MAX_PITCH_DEG = 18.0
MAX_ROLL_DEG = 4.0
MAX_GLANCE_DEG = 30.0  # how far the heading strays from facing the middle
INNER = 0.35  # the loop's closest approach to the middle, as a fraction of the way to the edge


def camera_rotations(
    up: np.ndarray, horizontal: tuple[int, int], heading, pitch, roll
) -> np.ndarray:
    """Camera-to-world rotations (F, 3, 3) for angles in radians, each (F,).

    Heading turns from the first ``horizontal`` axis towards the second; positive pitch looks
    up; roll turns the camera about its viewing axis. Camera axes: x right, y down, z forward.
    """
    heading, pitch, roll = (np.asarray(a, np.float64) for a in (heading, pitch, roll))
    e0, e1 = np.eye(3)[horizontal[0]], np.eye(3)[horizontal[1]]
    forward = np.cos(heading)[:, None] * e0 + np.sin(heading)[:, None] * e1
    down = np.broadcast_to(-np.asarray(up, np.float64), forward.shape)
    level = np.stack([np.cross(down, forward), down, forward], axis=-1)  # columns: x, y, z
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    one, zero = np.ones_like(pitch), np.zeros_like(pitch)
    r_pitch = np.stack([one, zero, zero, zero, cp, -sp, zero, sp, cp], -1).reshape(-1, 3, 3)
    r_roll = np.stack([cr, -sr, zero, sr, cr, zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return level @ r_pitch @ r_roll


def _wave(rng: np.random.Generator, t: np.ndarray, freq: tuple[float, float]) -> np.ndarray:
    """A smooth signal in [-1, 1] that reaches its extremes: a phase-modulated sinusoid."""
    f, g = rng.uniform(*freq), rng.uniform(0.3, 1.2)
    phase, mod_phase = rng.uniform(0, 2 * np.pi, 2)
    depth = rng.uniform(0.3, 1.2)
    return np.sin(2 * np.pi * f * t + phase + depth * np.sin(2 * np.pi * g * t + mod_phase))


def _squircle(angle: np.ndarray) -> np.ndarray:
    """Unit vectors (F, 2) stretched to a rounded square (|x|^6 + |y|^6 = 1): loops that reach
    into the corners of a rectangle yet stay smooth."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c, s], -1) / ((c**6 + s**6) ** (1 / 6))[:, None]


def sequence_poses(scene: Scene, seed: int, seq: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses of sequence ``seq`` (1-based) of ``scene``: ``frames`` samples of its path.

    Returns ``position`` (F, 3), camera centres in world coordinates (m), and ``orientation``
    (F, 4), unit quaternions (w, x, y, z), w >= 0, of the camera-to-world rotations.
    """
    rng = scene_rng(seed, scene.kind, scene.index, 1000 + seq)
    t = np.linspace(0.0, 1.0, frames) if frames > 1 else np.zeros(1)
    walk = scene.walkable
    lo, hi = np.asarray(walk.lo), np.asarray(walk.hi)
    centre, half = (lo + hi) / 2, (hi - lo) / 2

    loops = rng.uniform(1.25, 2.0) * rng.choice([-1.0, 1.0])  # > 1: every heading, despite wobble
    around = rng.uniform(0, 2 * np.pi) + 2 * np.pi * loops * t + 0.5 * _wave(rng, t, (0.5, 1.5))
    reach = (1 + INNER) / 2 + (1 - INNER) / 2 * _wave(rng, t, (1.0, 3.0))
    floor = centre + half * reach[:, None] * _squircle(around)
    eye_lo, eye_hi = walk.eye_height
    eye = (eye_lo + eye_hi) / 2 + (eye_hi - eye_lo) / 2 * _wave(rng, t, (0.5, 2.0))
    position = np.zeros((len(t), 3))
    position[:, walk.horizontal[0]] = floor[:, 0]
    position[:, walk.horizontal[1]] = floor[:, 1]
    position += eye[:, None] * np.asarray(scene.up, np.float64)

    to_middle = np.arctan2(centre[1] - floor[:, 1], centre[0] - floor[:, 0])
    heading = to_middle + np.deg2rad(MAX_GLANCE_DEG) * _wave(rng, t, (1.0, 3.0))
    pitch = np.deg2rad(MAX_PITCH_DEG) * (
        0.8 * _wave(rng, t, (0.7, 2.5)) + 0.2 * _wave(rng, t, (2.0, 4.0))
    )
    roll = np.deg2rad(MAX_ROLL_DEG) * _wave(rng, t, (0.5, 2.0))
    r = camera_rotations(scene.up, walk.horizontal, heading, pitch, roll)
    return position, matrix_to_quat(r)
