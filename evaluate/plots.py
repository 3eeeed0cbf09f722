"""PNG figures of an evaluation: error CDFs, top-down trajectories, scene confusion, scene
calibration (reliability) and coverage / accuracy.

Drawn with matplotlib's object API (``Figure`` rendered by Agg), never ``pyplot``: no global
state, no display needed, safe in worker processes and tests. Inputs are the per-image table of
:mod:`msapr.evaluate.image_table`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
from msapr.evaluate.calibration import coverage_curve
from msapr.geometry import pose
from msapr.manifests.io import column_array
from msapr.storage import atomic

_DPI = 130


def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=_DPI, layout="constrained")


def _save(fig, path: Path) -> Path:
    with atomic.atomic_open(path) as f:
        fig.savefig(f, format="png")
    return path


def safe_name(text: str) -> str:
    """A file-name-safe form of a dataset or scene name."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-") or "x"


def _scene_mask(table: pa.Table, dataset: str, scene: str) -> np.ndarray:
    d = np.asarray(column_array(table, "dataset"), dtype=object)
    s = np.asarray(column_array(table, "scene"), dtype=object)
    return (d == dataset) & (s == scene)


# ----------------------------------------------------------------------------- CDF


def _cdf(ax, values: np.ndarray, **kw) -> None:
    v = np.sort(values)
    y = np.arange(1, len(v) + 1) / len(v)
    ax.step(np.concatenate([[0.0], v]), np.concatenate([[0.0], y]), where="post", **kw)


def plot_error_cdf(table: pa.Table, dataset: str, scenes: Sequence[str], path: Path) -> Path:
    """Cumulative distribution of position and orientation errors, one curve per scene of
    ``dataset`` (solid: model, dotted: the scene's mean-pose baseline, dash-dot: its nearest
    training pose where the table has it; same colour). The error axis is logarithmic: errors
    of one model span centimetres to metres."""
    fig = _figure(11, 4.2)
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axes = fig.subplots(1, 2)
    cmap = _colours(len(scenes))
    cols = (("position_error_m", "baseline_position_error_m",
             "nearest_train_position_error_m", "position error [m]", "m"),
            ("orientation_error_deg", "baseline_orientation_error_deg",
             "nearest_train_orientation_error_deg", "orientation error [°]", "°"))
    oracle = False
    for ax, (col, bcol, ncol, label, unit) in zip(axes, cols, strict=True):
        values = column_array(table, col)
        base = column_array(table, bcol)
        near = (np.asarray(column_array(table, ncol), np.float64)
                if ncol in table.column_names else np.full(len(values), np.nan))
        lo, hi = np.inf, 0.0
        for i, scene in enumerate(scenes):
            mask = _scene_mask(table, dataset, scene)
            if not mask.any():
                continue
            v = values[mask]
            med = float(np.median(v))
            _cdf(ax, v, color=cmap[i], lw=1.8, label=f"{scene} (median {med:.3g}{unit})")
            _cdf(ax, base[mask], color=cmap[i], lw=1.0, ls=":", alpha=0.9)
            if np.isfinite(near[mask]).all():
                _cdf(ax, near[mask], color=cmap[i], lw=1.0, ls="-.", alpha=0.9)
                oracle = True
            lo = min(lo, float(np.percentile(v, 1)))
            hi = max(hi, float(np.percentile(v, 99)), float(np.percentile(base[mask], 90)))
        lo = lo if np.isfinite(lo) and lo > 0 else hi * 1e-3 if hi > 0 else 1e-3
        lo, hi = lo / 1.5, max(hi, lo * 10) * 1.5
        if unit == "°":
            hi = min(hi, 185.0)  # no rotation error exceeds 180 degrees
        ax.set_xscale("log")
        ax.set_xlim(lo, hi)
        # Plain numbers (0.2, 0.5, 1, 2) on the ticks, 1-2-5 steps when the range is narrow.
        subs = (1.0, 2.0, 5.0) if np.log10(hi / lo) < 3.5 else (1.0,)
        ax.xaxis.set_major_locator(LogLocator(base=10, subs=subs))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_ylim(0, 1.0)
        ax.axhline(0.5, color="0.6", lw=0.7, ls="--")
        ax.set_xlabel(label + " (log scale)")
        ax.set_ylabel("fraction of test images")
        ax.grid(alpha=0.3, which="both")
        title = "model (solid), baseline (dotted)" + (
            ",\nnearest training pose (dash-dot)" if oracle else "")
        ax.legend(fontsize=8, loc="upper left", title=title, title_fontsize=8)
    fig.suptitle(f"{dataset}: cumulative error distribution per scene")
    return _save(fig, path)


def _colours(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


# ----------------------------------------------------------------------------- trajectory


def horizontal_basis(position: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """Two orthonormal world axes ``(2, 3)`` spanning the scene's horizontal plane.

    'Up' is the mean camera up axis, ``-y`` of the camera-to-world rotation (camera y points
    down): y in 7Scenes, z in Cambridge, whatever a pack's world frame is. When the cameras
    roll too much for that mean to be meaningful, up is the direction in which the camera
    centres vary least (PCA). The first axis is the positions' main direction in the plane and
    ``e1 x e2 = up``, so the plot is seen from above.
    """
    position = np.asarray(position, np.float64)
    r = pose.quat_to_matrix(orientation)  # (N, 3, 3) c2w
    up = -r[:, :, 1].mean(axis=0)
    centred = position - position.mean(axis=0)
    if np.linalg.norm(up) < 0.5:
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        up = vt[-1] if len(vt) == 3 else np.array([0.0, 0.0, 1.0])
    up = up / np.linalg.norm(up)
    flat = centred - np.outer(centred @ up, up)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    e1 = vt[0] - (vt[0] @ up) * up
    if np.linalg.norm(e1) < 1e-9:  # all cameras on the up line: any horizontal axis
        e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 = e1 / np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1)])


def plot_trajectory(table: pa.Table, dataset: str, scene: str, path: Path,
                    train_position: np.ndarray | None = None) -> Path:
    """Top-down view of one scene: ground-truth camera path (per sequence), predicted centres
    coloured by position error with a grey segment to their ground truth, training camera
    centres faint behind, images whose scene was misclassified marked with a red cross."""
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    mask = _scene_mask(table, dataset, scene)
    keys = np.asarray(column_array(table, "key"), dtype=object)[mask]
    seq = np.asarray(column_array(table, "seq"), dtype=object)[mask]
    gt = column_array(table, "position_gt")[mask]
    pred = column_array(table, "position")[mask]
    err = column_array(table, "position_error_m")[mask]
    correct = column_array(table, "scene_correct")[mask].astype(bool)
    basis = horizontal_basis(gt, column_array(table, "orientation_gt")[mask])
    origin = gt.mean(axis=0)
    to2d = lambda p: (np.asarray(p) - origin) @ basis.T  # noqa: E731
    g2, p2 = to2d(gt), to2d(pred)

    ref = g2
    t2 = None
    if train_position is not None and len(train_position):
        t2 = to2d(train_position)
        ref = np.concatenate([g2, t2])
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    pad = 0.12 * max(float((hi - lo).max()), 1e-3)
    lo, hi = lo - pad, hi + pad
    ratio = float((hi[1] - lo[1]) / (hi[0] - lo[0]))
    fig = _figure(7.5, float(np.clip(6.0 * ratio + 1.6, 3.8, 9.0)))
    ax = fig.subplots()
    if t2 is not None:
        ax.scatter(t2[:, 0], t2[:, 1], s=3, color="0.82", zorder=1)
    order = np.lexsort((keys, seq))  # keys sort frames within a sequence
    for s in sorted(set(seq)):
        idx = order[seq[order] == s]
        ax.plot(g2[idx, 0], g2[idx, 1], color="black", lw=1.0, marker="o", ms=1.5,
                zorder=3)
    ax.add_collection(LineCollection(np.stack([g2, p2], axis=1), colors="0.55", lw=0.5,
                                     alpha=0.6, zorder=2))
    # Colour scale from the correctly classified images: a few wrong-scene predictions tens
    # of metres away must not wash out the differences among the rest.
    ref_err = err[correct] if correct.any() else err
    vmax = float(np.percentile(ref_err, 90)) if ref_err.size else 1.0
    sc = ax.scatter(p2[:, 0], p2[:, 1], c=err, cmap="viridis", vmin=0, vmax=vmax or 1.0, s=10,
                    zorder=4)
    if (~correct).any():
        ax.scatter(p2[~correct, 0], p2[~correct, 1], marker="x", color="red", s=28, lw=1.2,
                   zorder=5)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    outside = int(((p2 < lo) | (p2 > hi)).any(axis=1).sum())
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("horizontal axis 1 [m]")
    ax.set_ylabel("horizontal axis 2 [m]")
    ax.grid(alpha=0.3)
    handles = [
        Line2D([], [], color="black", lw=1.0, marker="o", ms=1.5, label="ground truth"),
        Line2D([], [], ls="", marker="o", ms=4, color=sc.cmap(0.45), label="prediction"),
    ]
    if t2 is not None:
        handles.append(Line2D([], [], ls="", marker="o", ms=3, color="0.82",
                              label="training cameras"))
    if (~correct).any():
        handles.append(Line2D([], [], ls="", marker="x", ms=6, color="red",
                              label=f"wrong scene ({int((~correct).sum())})"))
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8,
               frameon=False)
    fig.colorbar(sc, ax=ax, shrink=0.8, extend="max",
                 label="position error [m] (colour capped at p90)")
    median = float(np.median(err)) if err.size else float("nan")
    title = f"{dataset}/{scene}: top-down view, median position error {median:.3g} m"
    if outside:
        title += f"\n{outside} prediction(s) outside the view (grey lines point to them)"
    ax.set_title(title, fontsize=10)
    return _save(fig, path)


# ----------------------------------------------------------------------------- confusion


def plot_confusion(counts: np.ndarray, rows: Sequence[str], columns: Sequence[str],
                   path: Path, true_columns: Sequence[int] | None = None) -> Path:
    """Scene confusion matrix: rows = true (evaluated) scenes, columns = the model's scenes;
    colour = share of the row, numbers = image counts. ``true_columns[r]`` is row ``r``'s
    column (default: the column of the same name); it gives the accuracy in the title."""
    counts = np.asarray(counts)
    if true_columns is None:
        true_columns = [list(columns).index(r) for r in rows]
    share = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1)
    w = max(5.0, 0.55 * len(columns) + 2.8)
    h = max(4.0, 0.45 * len(rows) + 2.2)
    fig = _figure(w, h)
    ax = fig.subplots()
    im = ax.imshow(share, cmap="Blues", vmin=0, vmax=1, aspect="auto")
    ax.set_xticks(range(len(columns)), columns, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_xlabel("predicted scene")
    ax.set_ylabel("true scene")
    for r in range(counts.shape[0]):
        for c in range(counts.shape[1]):
            if counts[r, c]:
                ax.text(c, r, str(counts[r, c]), ha="center", va="center", fontsize=7,
                        color="white" if share[r, c] > 0.5 else "black")
    fig.colorbar(im, ax=ax, shrink=0.8, label="share of the true scene's images")
    from matplotlib.patches import Rectangle

    for r, c in enumerate(true_columns):  # outline the right answer of each row
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, fill=False, ec="darkorange", lw=1.5))
    right = sum(int(counts[r, c]) for r, c in enumerate(true_columns))
    acc = right / max(int(counts.sum()), 1)
    ax.set_title(f"scene classification: {100 * acc:.1f}% of {int(counts.sum())} images right",
                 fontsize=10)
    return _save(fig, path)


# ----------------------------------------------------------------------------- confidence


def plot_reliability(report: dict, path: Path) -> Path:
    """Reliability diagram of the chosen scene's probability over all images: per bin the
    share right against the mean stated probability (the diagonal is perfect calibration),
    bar widths the bins, the number of images in each bin above it."""
    cal = report["calibration"]
    fig = _figure(5.5, 4.6)
    ax = fig.subplots()
    bins = cal["reliability"]
    width = 1.0 / cal["bins"]
    ax.bar([b["lo"] for b in bins], [b["accuracy"] for b in bins], width=width, align="edge",
           color="tab:blue", alpha=0.75, edgecolor="white", label="share right")
    ax.plot([b["confidence"] for b in bins], [b["accuracy"] for b in bins], "o",
            color="tab:orange", ms=4, label="mean scene_prob of the bin")
    for b in bins:
        ax.text(b["lo"] + width / 2, min(b["accuracy"] + 0.02, 0.97), str(b["n"]),
                ha="center", fontsize=6)
    ax.plot([0, 1], [0, 1], ls="--", color="0.4", lw=1.0, label="perfect calibration")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("probability of the chosen scene (scene_prob)")
    ax.set_ylabel("share of images whose scene is right")
    ece = cal.get("ece")
    t = report.get("scene_temperature")
    ax.set_title(f"scene calibration: ECE {100 * ece:.1f}%" if ece is not None else
                 "scene calibration", fontsize=10)
    ax.legend(fontsize=8, loc="upper left",
              title=f"temperature {t:.3g}" if t is not None else "no temperature",
              title_fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_coverage(table: pa.Table, scenes: Sequence[tuple[str, str]], path: Path) -> Path:
    """Scene accuracy of the answered images against the share answered, the most confident
    first: one curve per scene and one for all images (black)."""
    prob = np.asarray(column_array(table, "scene_prob"), np.float64)
    correct = column_array(table, "scene_correct").astype(bool)
    fig = _figure(6.5, 4.6)
    ax = fig.subplots()
    cmap = _colours(len(scenes))
    lowest = 1.0
    for i, (d, s) in enumerate(scenes):
        mask = _scene_mask(table, d, s)
        if mask.any():
            cov, acc, _ = coverage_curve(prob[mask], correct[mask])
            ax.plot(cov, acc, color=cmap[i], lw=1.2, label=f"{d}/{s}")
            lowest = min(lowest, float(acc.min()))
    cov, acc, _ = coverage_curve(prob, correct)
    ax.plot(cov, acc, color="black", lw=2.0, label="all images")
    ax.set_xlim(0, 1)
    ax.set_ylim(max(0.0, lowest - 0.05), 1.01)
    ax.set_xlabel("share of images answered (most confident first)")
    ax.set_ylabel("scene accuracy of the answered images")
    ax.set_title("coverage / accuracy of the scene probabilities", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)
    return _save(fig, path)
