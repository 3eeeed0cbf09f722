"""Pose math, the second layer from the bottom: the project's one pose convention and every
conversion, error and check on it.

* :mod:`msapr.geometry.pose`: numpy (float64), no torch: readers, the renderer, metrics,
  baselines, plots;
* :mod:`msapr.geometry.pose_torch`: the same conventions on torch tensors (batched,
  differentiable, kornia-backed): augmentation, the loss, training statistics;
* :mod:`msapr.geometry.checks`: is a pose usable? (finite, rigid, unit quaternion).
"""
