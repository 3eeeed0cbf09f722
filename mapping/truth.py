"""How close a map came to known true poses (a rendered capture's ``truth.csv``, or any
table of poses in the project's convention).

Per scene: the frames registered; after the least-squares similarity from the mapped camera
centres onto the true ones, the camera-centre errors (median, and as a fraction of the
scene's extent: the diagonal of the true centres' bounding box) and the rotation errors; and
the similarity's scale (1 for a map in metres that got its scale right).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from msapr.geometry.pose import (
    matrix_to_quat,
    orientation_error_deg,
    pose_from_w2c,
    quat_to_matrix,
)
from msapr.geometry.similarity import fit_similarity
from msapr.mapping.align import frame_key
from msapr.pipeline.sources import colmap
from msapr.pipeline.sources.mapped import scene_models


def read_truth(file: Path) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """``(scene, walk/frame) -> (centre (3,), c2w quaternion (4,))`` from a truth table
    (columns scene, image, x, y, z, qw, qx, qy, qz)."""
    out = {}
    with open(file, newline="") as f:
        for row in csv.DictReader(f):
            pos = np.array([float(row[k]) for k in "xyz"])
            q = np.array([float(row[k]) for k in ("qw", "qx", "qy", "qz")])
            out[(row["scene"], frame_key(row["image"]))] = (pos, q)
    return out


def mapped_poses(scene_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``walk/frame -> (centre, c2w quaternion)`` of a mapped scene's models."""
    out = {}
    for model in scene_models(scene_dir):
        for name, numbers, _camera, _where in colmap.read_images_bin(model / "images.bin"):
            c, q = pose_from_w2c(np.array(numbers[:4]), np.array(numbers[4:7]))
            out[frame_key(name)] = (c, q)
    return out


def compare_with_truth(out: Path, truth_file: Path) -> dict[str, dict]:
    """Per mapped scene of ``out`` (a `msapr map` output): registration and pose errors."""
    truth = read_truth(truth_file)
    report = {}
    scenes = sorted({s for s, _ in truth})
    for scene in scenes:
        if not (Path(out) / scene).is_dir():
            continue
        mapped = mapped_poses(Path(out) / scene)
        names = sorted(k for k in mapped if (scene, k) in truth)
        est_c = np.array([mapped[k][0] for k in names])
        est_q = np.array([mapped[k][1] for k in names])
        true_c = np.array([truth[(scene, k)][0] for k in names])
        true_q = np.array([truth[(scene, k)][1] for k in names])
        fit = fit_similarity(est_c, true_c)
        centre_err = np.linalg.norm(fit.points(est_c) - true_c, axis=1)
        r = fit.rotation @ quat_to_matrix(est_q)
        rot_err = orientation_error_deg(matrix_to_quat(r), true_q)
        all_true = np.array([v[0] for (s, _), v in truth.items() if s == scene])
        extent = float(np.linalg.norm(all_true.max(0) - all_true.min(0)))
        report[scene] = {
            "frames": int(sum(1 for s, _ in truth if s == scene)),
            "registered": len(names),
            "centre_error_median_m": float(np.median(centre_err)),
            "centre_error_median_of_extent": float(np.median(centre_err) / extent),
            "rotation_error_median_deg": float(np.median(rot_err)),
            "rotation_error_max_deg": float(rot_err.max()),
            "extent_m": extent,
            "scale": float(fit.scale),
        }
    return report
