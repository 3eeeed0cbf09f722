"""One row per evaluated image: ground truth, prediction, errors, scene probabilities.

:class:`Predictions` is what the runner collects from the model; :func:`to_table` adds the
per-image errors (model, mean-pose baseline, nearest training pose) and gives the Arrow
table that is written as ``predictions.parquet`` and from which every number of the report is
computed, so a reader can recompute any report value from the file.

Columns of ``predictions.parquet`` (poses in the project convention: camera centre in world
metres, quaternion w, x, y, z of the camera-to-world rotation):

===================================  ================  ===================================
column                               type              meaning
===================================  ================  ===================================
key                                  string            the sample's key in the pack
dataset, scene, seq                  string            true scene and sequence
scene_index                          int64             model's index of the true scene
position_gt, orientation_gt          list<f64>[3],[4]  ground-truth pose
position, orientation                list<f64>[3],[4]  predicted pose (the chosen
                                                       scene's query)
position_error_m                     float64           ``||x - x_gt||``
orientation_error_deg                float64           ``2 acos(|<q, q_gt>|)``, clamped
pred_scene_index                     int64             the scene the model chose
pred_dataset, pred_scene             string            its name
scene_correct                        bool              ``pred_scene_index == scene_index``
scene_probs                          list<f32>[S]      softmax over the model's S scenes
                                                       (at the checkpoint's temperature)
scene_prob                           float64           the chosen scene's probability
runner_up_dataset, runner_up_scene   string            the next most probable scene (null
                                                       for a model of one scene)
runner_up_prob                       float64           its probability (0 without one)
scene_nll                            float64           ``-log p(true scene)``
abstained                            bool              ``scene_prob`` below
                                                       ``--min-scene-prob`` (the row is
                                                       kept, its pose still given)
in_shortlist                         bool              the true scene was among those a
                                                       ``model.scene_shortlist`` decoded
                                                       (null for a model without one)
baseline_position_error_m            float64           the mean-pose baseline's errors
baseline_orientation_error_deg       float64
nearest_train_key                    string            the training sample whose pose is
                                                       nearest the true one (the oracle;
                                                       null without the training poses)
nearest_train_position_error_m       float64           its pose's errors (NaN without)
nearest_train_orientation_error_deg  float64
===================================  ================  ===================================

The schema metadata ``msapr.model_scenes`` holds the JSON list ``[[dataset, scene], ...]``
naming the entries of ``scene_probs`` (index = the model's scene index), and
``msapr.min_scene_prob`` the threshold the ``abstained`` column applies.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from msapr.config.version import MSAPR_VERSION
from msapr.geometry.pose import POSE_CONVENTION, orientation_error_deg, position_error
from msapr.manifests.baseline import SceneBaseline, TrainingPoses
from msapr.storage import atomic


@dataclass
class Predictions:
    """Model outputs for N images of a model with S scenes (shapes in brackets)."""

    model_scenes: list[tuple[str, str]]  # [S] (dataset, scene), index = model's scene index
    key: list[str]  # [N]
    dataset: list[str]  # [N] true scene's dataset
    scene: list[str]  # [N] true scene's name
    scene_index: np.ndarray  # (N,) int64, model's index of the true scene
    position_gt: np.ndarray  # (N, 3)
    orientation_gt: np.ndarray  # (N, 4) w-first c2w
    position: np.ndarray  # (N, 3)
    orientation: np.ndarray  # (N, 4) w-first c2w
    pred_scene_index: np.ndarray  # (N,) int64
    scene_probs: np.ndarray  # (N, S)
    seq: list[str] = field(default_factory=list)  # [N] or empty when unknown
    # (N, S) float64, what scene_probs was taken from (None: the log of scene_probs)
    scene_log_probs: np.ndarray | None = None
    # (N,) bool: the true scene was decoded (None: the model has no shortlist)
    in_shortlist: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.key)
        if not self.seq:
            self.seq = [""] * n
        if self.scene_log_probs is None:
            tiny = np.finfo(np.float32).tiny  # a probability that underflowed stays finite
            self.scene_log_probs = np.log(np.maximum(np.asarray(self.scene_probs, np.float64),
                                                     tiny))
        for name in ("dataset", "scene", "seq"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Predictions.{name} has {len(getattr(self, name))} rows, not {n}")
        shapes = {"scene_index": (n,), "pred_scene_index": (n,), "position_gt": (n, 3),
                  "orientation_gt": (n, 4), "position": (n, 3), "orientation": (n, 4),
                  "scene_probs": (n, len(self.model_scenes)),
                  "scene_log_probs": (n, len(self.model_scenes))}
        for name, shape in shapes.items():
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise ValueError(f"Predictions.{name} has shape {a.shape}, expected {shape}")
            setattr(self, name, a)
        if self.in_shortlist is not None:
            self.in_shortlist = np.asarray(self.in_shortlist, bool).reshape(n)

    @classmethod
    def concatenate(cls, parts: list[Predictions]) -> Predictions:
        """Join per-batch parts (all of the same model) into one."""
        if not parts:
            raise ValueError("no predictions to join")
        lists = ("key", "dataset", "scene", "seq")
        arrays = ("scene_index", "position_gt", "orientation_gt", "position", "orientation",
                  "pred_scene_index", "scene_probs", "scene_log_probs")
        kw = {n: [v for p in parts for v in getattr(p, n)] for n in lists}
        kw |= {n: np.concatenate([getattr(p, n) for p in parts]) for n in arrays}
        hits = [p.in_shortlist for p in parts]
        if all(h is not None for h in hits):
            kw["in_shortlist"] = np.concatenate(hits)
        return cls(model_scenes=parts[0].model_scenes, **kw)


def to_table(pred: Predictions, baselines: dict[tuple[str, str], SceneBaseline],
             training: dict[tuple[str, str], TrainingPoses] | None = None,
             min_scene_prob: float = 0.0) -> pa.Table:
    """The full per-image table (columns in the module docstring), rows in input order.
    ``training``: each scene's training poses, for the nearest-training-pose columns (null
    and NaN without); ``min_scene_prob``: the images whose chosen scene's probability is
    below it are marked ``abstained``."""
    n = len(pred.key)
    pos_err = position_error(pred.position, pred.position_gt)
    ori_err = orientation_error_deg(pred.orientation, pred.orientation_gt)
    b_pos, b_ori = np.full(n, np.nan), np.full(n, np.nan)
    n_pos, n_ori = np.full(n, np.nan), np.full(n, np.nan)
    n_key: list[str | None] = [None] * n
    ident = list(zip(pred.dataset, pred.scene, strict=True))
    for scene in sorted(set(ident)):
        mask = np.array([s == scene for s in ident])
        gt = pred.position_gt[mask], pred.orientation_gt[mask]
        b_pos[mask], b_ori[mask] = baselines[scene].errors(*gt)
        if training is not None:
            near = training[scene].nearest(*gt)
            n_pos[mask], n_ori[mask] = near.position_error, near.orientation_error
            for i, k in zip(np.flatnonzero(mask), near.key, strict=True):
                n_key[i] = k
    names = pred.model_scenes
    probs = np.asarray(pred.scene_probs, np.float32)
    columns = {
        "key": pa.array(pred.key, pa.string()),
        "dataset": pa.array(pred.dataset, pa.string()),
        "scene": pa.array(pred.scene, pa.string()),
        "seq": pa.array(pred.seq, pa.string()),
        "scene_index": pa.array(pred.scene_index.astype(np.int64)),
        "position_gt": _fixed(pred.position_gt, 3),
        "orientation_gt": _fixed(pred.orientation_gt, 4),
        "position": _fixed(pred.position, 3),
        "orientation": _fixed(pred.orientation, 4),
        "position_error_m": pa.array(pos_err),
        "orientation_error_deg": pa.array(ori_err),
        "pred_scene_index": pa.array(pred.pred_scene_index.astype(np.int64)),
        "pred_dataset": pa.array([names[i][0] for i in pred.pred_scene_index], pa.string()),
        "pred_scene": pa.array([names[i][1] for i in pred.pred_scene_index], pa.string()),
        "scene_correct": pa.array(pred.pred_scene_index == pred.scene_index),
        "scene_probs": pa.FixedSizeListArray.from_arrays(
            pa.array(probs.reshape(-1), pa.float32()), len(names)
        ),
        **confidence_columns(pred, min_scene_prob),
        "baseline_position_error_m": pa.array(b_pos),
        "baseline_orientation_error_deg": pa.array(b_ori),
        "nearest_train_key": pa.array(n_key, pa.string()),
        "nearest_train_position_error_m": pa.array(n_pos),
        "nearest_train_orientation_error_deg": pa.array(n_ori),
    }
    meta = {
        b"msapr.model_scenes": json.dumps([list(s) for s in names]).encode(),
        b"msapr.pose_convention": POSE_CONVENTION.encode(),
        b"msapr.version": MSAPR_VERSION.encode(),
        b"msapr.min_scene_prob": json.dumps(float(min_scene_prob)).encode(),
    }
    return pa.table(columns).replace_schema_metadata(meta)


def confidence_columns(pred: Predictions, min_scene_prob: float = 0.0) -> dict[str, pa.Array]:
    """``scene_prob``, the runner-up scene and its probability, ``scene_nll`` and
    ``abstained`` of each row."""
    n, names = len(pred.key), pred.model_scenes
    rows = np.arange(n)
    probs = np.asarray(pred.scene_probs, np.float64)
    chosen = probs[rows, pred.pred_scene_index]
    others = probs.copy()
    others[rows, pred.pred_scene_index] = -np.inf
    second = np.argmax(others, axis=1) if len(names) > 1 else np.zeros(n, np.int64)
    has = len(names) > 1
    return {
        "scene_prob": pa.array(chosen),
        "runner_up_dataset": pa.array([names[i][0] if has else None for i in second],
                                      pa.string()),
        "runner_up_scene": pa.array([names[i][1] if has else None for i in second],
                                    pa.string()),
        "runner_up_prob": pa.array(others[rows, second] if has else np.zeros(n)),
        "scene_nll": pa.array(-np.asarray(pred.scene_log_probs)[rows, pred.scene_index]),
        "abstained": pa.array(chosen < min_scene_prob),
        "in_shortlist": pa.array(pred.in_shortlist if pred.in_shortlist is not None
                                 else [None] * n, pa.bool_()),
    }


def _fixed(a: np.ndarray, width: int) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(
        pa.array(np.asarray(a, np.float64).reshape(-1)), width
    )


def write_parquet(table: pa.Table, path: Path) -> None:
    """Write ``table`` to ``path`` atomically."""
    with atomic.atomic_open(path) as f:
        pq.write_table(table, f)
