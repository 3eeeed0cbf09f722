"""``report.json`` and ``report.md``: the per-scene, per-dataset and overall numbers.

Every number is computed from the per-image table of :mod:`msapr.evaluate.image_table`
(the rows written as ``predictions.parquet``), so any value can be recomputed from that file.
The markdown is rendered from the JSON report alone. The schema is documented in
``docs/eval.md``; :data:`SCHEMA_VERSION` changes whenever a key changes meaning or goes away.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from msapr.console import markdown_lines, print_table
from msapr.evaluate.calibration import (
    calibration_summary,
    coverage_points,
    expected_calibration_error,
)
from msapr.evaluate.metrics import (
    RECALL_THRESHOLDS,
    average_of_medians,
    error_summary,
    recalls,
    scene_summary,
)
from msapr.geometry.pose import POSE_CONVENTION
from msapr.manifests.baseline import SceneBaseline
from msapr.manifests.io import column_array

SCHEMA_VERSION = 1

# Keys of each per-scene entry, in the order they are written (docs/eval.md explains them).
SCENE_KEYS = (
    "dataset", "scene", "scene_id", "n",
    "median_position_m", "median_orientation_deg",
    "mean_position_m", "mean_orientation_deg",
    "p90_position_m", "p90_orientation_deg",
    "scene_accuracy", "recall", "scene_right", "scene_wrong", "misclassified_as",
    "baseline_median_position_m", "baseline_median_orientation_deg",
    "baseline_position", "baseline_orientation", "baseline_n_train",
    "nearest_train_median_position_m", "nearest_train_median_orientation_deg",
    "scene_ece", "scene_nll", "mean_scene_prob", "abstained", "answered", "coverage_accuracy",
    "shortlist_recall",
)


def build_report(
    table: pa.Table,
    model_scenes: Sequence[tuple[str, str]],
    baselines: dict[tuple[str, str], SceneBaseline],
    *,
    meta: dict[str, Any] | None = None,
    runtime: dict[str, Any] | None = None,
    units: dict[str, str] | None = None,
    min_scene_prob: float = 0.0,
) -> dict[str, Any]:
    """The report as plain JSON-safe data.

    ``table``: the per-image table (:func:`msapr.evaluate.image_table.to_table`);
    ``model_scenes``: the checkpoint's scene list (index = ``scene_id``); ``baselines``: one per
    evaluated scene; ``meta`` (checkpoint, packs, split, ...) and ``runtime`` are copied in;
    ``units``: a dataset's position units where not metres (``"sfm"``: a capture mapped
    without a scale), recorded per dataset and printed in its tables.
    ``min_scene_prob``: the threshold the table's ``abstained`` column applied (recorded).
    Scenes appear in the model's scene order; only scenes with at least one image are listed.
    """
    dataset = np.asarray(column_array(table, "dataset"), dtype=object)
    scene = np.asarray(column_array(table, "scene"), dtype=object)
    pos = column_array(table, "position_error_m")
    ori = column_array(table, "orientation_error_deg")
    correct = column_array(table, "scene_correct").astype(bool)
    pred_dataset = np.asarray(column_array(table, "pred_dataset"), dtype=object)
    pred_scene = np.asarray(column_array(table, "pred_scene"), dtype=object)
    b_pos = column_array(table, "baseline_position_error_m")
    b_ori = column_array(table, "baseline_orientation_error_deg")
    n_pos, n_ori = _nearest_columns(table)
    conf = _Confidence.of(table, pos, ori, correct)
    hits = _shortlist_hits(table)

    scenes = []
    for scene_id, (d, s) in enumerate(model_scenes):
        mask = (dataset == d) & (scene == s)
        if not mask.any():
            continue
        summary = scene_summary(pos[mask], ori[mask], correct[mask])
        base = error_summary(b_pos[mask], b_ori[mask])
        near = error_summary(n_pos[mask & ~np.isnan(n_pos)], n_ori[mask & ~np.isnan(n_ori)])
        bl = baselines[(d, s)]
        entry = {"dataset": d, "scene": s, "scene_id": scene_id, **summary,
                 "baseline_median_position_m": base["median_position_m"],
                 "baseline_median_orientation_deg": base["median_orientation_deg"],
                 "baseline_position": [float(v) for v in bl.position],
                 "baseline_orientation": [float(v) for v in bl.orientation],
                 "baseline_n_train": bl.n_train,
                 "nearest_train_median_position_m": near["median_position_m"],
                 "nearest_train_median_orientation_deg": near["median_orientation_deg"],
                 "misclassified_as": _misclassified(pred_dataset[mask & ~correct],
                                                    pred_scene[mask & ~correct]),
                 **conf.entry(mask),
                 "shortlist_recall": _share(hits, mask)}
        scenes.append({k: entry[k] for k in SCENE_KEYS})

    evaluated = {(e["dataset"], e["scene"]) for e in scenes}
    unknown = sorted(set(zip(dataset, scene, strict=True)) - evaluated)
    if unknown:
        raise ValueError(f"rows of scenes the model does not know: {unknown}")

    datasets = [
        _group(d, [e for e in scenes if e["dataset"] == d], dataset == d, pos, ori, correct)
        | conf.group(dataset == d, [e for e in scenes if e["dataset"] == d])
        for d in sorted({e["dataset"] for e in scenes})
    ]
    for d in datasets:
        d["units"] = (units or {}).get(d["dataset"], "m")
    everything = np.ones(len(pos), bool)
    overall = _group(None, scenes, everything, pos, ori, correct) | conf.group(everything,
                                                                                scenes)
    overall["shortlist_recall"] = _share(hits, everything)
    return {
        "schema_version": SCHEMA_VERSION,
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        **(meta or {}),
        "pose_convention": POSE_CONVENTION,
        "model_scenes": [
            {"scene_id": i, "dataset": d, "scene": s} for i, (d, s) in enumerate(model_scenes)
        ],
        "recall_thresholds": [
            {"name": n, "position_m": m, "orientation_deg": deg} for n, m, deg in RECALL_THRESHOLDS
        ],
        "scenes": scenes,
        "datasets": datasets,
        "overall": overall,
        "calibration": {"min_scene_prob": float(min_scene_prob),
                        **calibration_summary(conf.prob, correct)},
        "runtime": runtime or {},
    }


def _nearest_columns(table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """The nearest training pose's per-image errors (NaN where unknown, also for a table
    written before the columns existed)."""
    names = ("nearest_train_position_error_m", "nearest_train_orientation_error_deg")
    if not all(n in table.column_names for n in names):
        return np.full(table.num_rows, np.nan), np.full(table.num_rows, np.nan)
    return tuple(np.asarray(column_array(table, n), np.float64) for n in names)


@dataclass(frozen=True)
class _Confidence:
    """The per-image confidence columns (``scene_prob``, ``scene_nll``, ``abstained``) and
    the errors, summarised per scene and per group of images."""

    prob: np.ndarray
    nll: np.ndarray
    abstained: np.ndarray
    pos: np.ndarray
    ori: np.ndarray
    correct: np.ndarray

    @classmethod
    def of(cls, table: pa.Table, pos, ori, correct) -> _Confidence:
        return cls(np.asarray(column_array(table, "scene_prob"), np.float64),
                   np.asarray(column_array(table, "scene_nll"), np.float64),
                   column_array(table, "abstained").astype(bool), pos, ori, correct)

    def answered(self, mask: np.ndarray) -> dict[str, Any]:
        """``{"n", "median_position_m", "median_orientation_deg", "scene_accuracy"}`` over
        the images of ``mask`` that did not abstain."""
        m = mask & ~self.abstained
        summary = error_summary(self.pos[m], self.ori[m])
        return {"n": summary["n"], "median_position_m": summary["median_position_m"],
                "median_orientation_deg": summary["median_orientation_deg"],
                "scene_accuracy": float(self.correct[m].mean()) if m.any() else None}

    def entry(self, mask: np.ndarray) -> dict[str, Any]:
        """A scene's calibration (ECE, NLL, mean ``scene_prob``), abstentions, the answered
        images' medians and its coverage / accuracy points."""
        return {"scene_ece": expected_calibration_error(self.prob[mask], self.correct[mask]),
                "scene_nll": float(self.nll[mask].mean()) if mask.any() else None,
                "mean_scene_prob": float(self.prob[mask].mean()) if mask.any() else None,
                "abstained": int((mask & self.abstained).sum()),
                "answered": self.answered(mask),
                "coverage_accuracy": coverage_points(self.prob[mask], self.correct[mask])}

    def group(self, mask: np.ndarray, entries: list[dict[str, Any]]) -> dict[str, Any]:
        """A dataset's (or all scenes') pooled ECE and NLL, abstentions, and the averages
        over its scenes of the answered images' medians."""
        answered = [e["answered"] for e in entries]
        return {"scene_ece": expected_calibration_error(self.prob[mask], self.correct[mask]),
                "scene_nll": float(self.nll[mask].mean()) if mask.any() else None,
                "mean_scene_prob": float(self.prob[mask].mean()) if mask.any() else None,
                "abstained": int((mask & self.abstained).sum()),
                "answered": {"n": int((mask & ~self.abstained).sum()),
                             **average_of_medians(answered),
                             "scene_accuracy": self.answered(mask)["scene_accuracy"]}}


def _shortlist_hits(table: pa.Table) -> np.ndarray | None:
    """The ``in_shortlist`` column as bools (``None`` for a model without a shortlist, or a
    table written before the column existed)."""
    if "in_shortlist" not in table.column_names or table.column("in_shortlist").null_count:
        return None
    return column_array(table, "in_shortlist").astype(bool)


def _share(hits: np.ndarray | None, mask: np.ndarray) -> float | None:
    """The share of ``mask``'s images whose true scene the shortlist decoded."""
    return float(hits[mask].mean()) if hits is not None and mask.any() else None


def _misclassified(datasets: np.ndarray, scenes: np.ndarray) -> list[dict[str, Any]]:
    """The scenes a scene's misclassified images were given to: ``{dataset, scene, n}``,
    most images first (ties by name)."""
    counts: dict[tuple[str, str], int] = {}
    for key in zip(datasets.tolist(), scenes.tolist(), strict=True):
        counts[key] = counts.get(key, 0) + 1
    order = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    return [{"dataset": d, "scene": s, "n": n} for (d, s), n in order]


def _group(name, entries, mask, pos, ori, correct) -> dict[str, Any]:
    """A dataset's (or all scenes') numbers: averages over scenes of per-scene values (the
    paper's tables), plus the scene accuracy and recalls pooled over its images."""
    out: dict[str, Any] = {} if name is None else {"dataset": name}
    out |= {
        "n_scenes": len(entries),
        "n": int(mask.sum()),
        "scenes": [f"{e['dataset']}/{e['scene']}" for e in entries],
        **average_of_medians(entries, ("median_position_m", "median_orientation_deg",
                                       "baseline_median_position_m",
                                       "baseline_median_orientation_deg",
                                       "nearest_train_median_position_m",
                                       "nearest_train_median_orientation_deg")),
        "scene_accuracy": float(correct[mask].mean()) if mask.any() else None,
        "recall": recalls(pos[mask], ori[mask]),
    }
    return out


# ----------------------------------------------------------------------------- writing


# ----------------------------------------------------------------------------- markdown


def fmt_m(v: float | None, units: str = "m") -> str:
    """Metres as the paper prints them (two decimals; three below 0.1 m so that indoor
    errors of a few centimetres stay readable); ``units="sfm"``: three significant digits
    and "SfM", never "m"."""
    if v is None or not math.isfinite(v):
        return "-"
    if units != "m":
        return f"{v:.3g} SfM"
    return f"{v:.2f}m" if v >= 0.095 else f"{v:.3f}m"


def fmt_deg(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.2f}°"


def fmt_pose(p: float | None, o: float | None, units: str = "m") -> str:
    """A paper-style cell: ``0.11m/4.48°``."""
    return f"{fmt_m(p, units)}/{fmt_deg(o)}"


def fmt_pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def method_name(report: dict[str, Any]) -> str:
    step = (report.get("checkpoint") or {}).get("step")
    return "MS-Transformer" + (f" (step {step})" if step is not None else "")


@dataclass(frozen=True)
class ReportTable:
    """One table of a report, as text cells: ``report.md`` renders it as markdown, the
    terminal (``msapr eval``) with rich. ``align``: ``l``/``r`` per column; ``dim``: rows
    drawn faint in the terminal (the baseline)."""

    title: str
    header: list[str]
    rows: list[list[str]]
    align: str
    dim: tuple[int, ...] = ()

    def markdown(self) -> list[str]:
        return [*markdown_lines(self.header, self.rows, self.align), ""]

    def print(self, console=None) -> None:
        """On the terminal (rich) or, in a log, as markdown (:mod:`msapr.console`)."""
        print_table(self.title, self.header, self.rows, self.align,
                    styles=[("dim" if i in self.dim else None) for i in range(len(self.rows))],
                    bold_last=True, console=console)


def dataset_tables(report: dict[str, Any]) -> list[ReportTable]:
    """Per dataset, the paper's table: a column per scene and the average of the per-scene
    medians last; rows for the model, the two references (the mean-pose baseline, and the
    nearest training pose where known) and scene accuracy."""
    method = method_name(report)
    tables = []
    for ds in report["datasets"]:
        entries = [e for e in report["scenes"] if e["dataset"] == ds["dataset"]]
        u = ds.get("units", "m")
        header = ["Method", *[e["scene"] for e in entries], "Average"]
        rows = [
            [method, *[fmt_pose(e["median_position_m"], e["median_orientation_deg"], u)
                       for e in entries],
             fmt_pose(ds["avg_median_position_m"], ds["avg_median_orientation_deg"], u)],
            ["Mean-pose baseline",
             *[fmt_pose(e["baseline_median_position_m"], e["baseline_median_orientation_deg"], u)
               for e in entries],
             fmt_pose(ds["avg_baseline_median_position_m"],
                      ds["avg_baseline_median_orientation_deg"], u)],
        ]
        if any(e.get("nearest_train_median_position_m") is not None for e in entries):
            rows.append(
                ["Nearest training pose",
                 *[fmt_pose(e["nearest_train_median_position_m"],
                            e["nearest_train_median_orientation_deg"], u) for e in entries],
                 fmt_pose(ds.get("avg_nearest_train_median_position_m"),
                          ds.get("avg_nearest_train_median_orientation_deg"), u)])
        dim = tuple(range(1, len(rows)))
        rows.append(["Scene accuracy", *[fmt_pct(e["scene_accuracy"]) for e in entries],
                     fmt_pct(ds["scene_accuracy"])])
        tables.append(ReportTable(
            f"{ds['dataset']}: median position/orientation error ({ds['n']} images"
            f"{'' if u == 'm' else '; positions in SfM units'})",
            header, rows, "l" + "r" * (len(header) - 1), dim=dim))
    return tables


def summary_table(report: dict[str, Any]) -> ReportTable | None:
    """One row per dataset and one for all (only when there are several datasets)."""
    if len(report["datasets"]) < 2:
        return None
    ov = report["overall"]
    ov_units = "m" if all(d.get("units", "m") == "m" for d in report["datasets"]) else "sfm"
    rows = [[d["dataset"], str(d["n_scenes"]),
             fmt_pose(d["avg_median_position_m"], d["avg_median_orientation_deg"],
                      d.get("units", "m")),
             fmt_pose(d["avg_baseline_median_position_m"],
                      d["avg_baseline_median_orientation_deg"], d.get("units", "m")),
             fmt_pct(d["scene_accuracy"])] for d in report["datasets"]]
    rows.append(["all", str(ov["n_scenes"]),
                 fmt_pose(ov["avg_median_position_m"], ov["avg_median_orientation_deg"],
                          ov_units),
                 fmt_pose(ov["avg_baseline_median_position_m"],
                          ov["avg_baseline_median_orientation_deg"], ov_units),
                 fmt_pct(ov["scene_accuracy"])])
    return ReportTable("All datasets", ["Dataset", "Scenes", method_name(report),
                                        "Mean-pose baseline", "Scene accuracy"], rows, "lrrrr")


def detail_table(report: dict[str, Any]) -> ReportTable:
    """Per scene: median, mean and 90th percentile, the split by scene classification, and
    the recalls, and the scene classifier's NLL (mean ``-log p(true scene)``)."""
    names = [t["name"] for t in report["recall_thresholds"]]
    header = ["Scene", "n", "Median", "Mean", "P90", "Right", "Wrong", *names, "NLL"]
    units = {d["dataset"]: d.get("units", "m") for d in report["datasets"]}
    rows = []
    for e in report["scenes"]:
        u = units.get(e["dataset"], "m")
        r, w = e["scene_right"], e["scene_wrong"]
        rows.append([
            f"{e['dataset']}/{e['scene']}", str(e["n"]),
            fmt_pose(e["median_position_m"], e["median_orientation_deg"], u),
            fmt_pose(e["mean_position_m"], e["mean_orientation_deg"], u),
            fmt_pose(e["p90_position_m"], e["p90_orientation_deg"], u),
            f"{fmt_pose(r['median_position_m'], r['median_orientation_deg'], u)} ({r['n']})",
            f"{fmt_pose(w['median_position_m'], w['median_orientation_deg'], u)} ({w['n']})"
            if w["n"] else "- (0)",
            *[fmt_pct(e["recall"][n]) for n in names],
            fmt_num(e.get("scene_nll")),
        ])
    return ReportTable("Per-scene details", header, rows, "l" + "r" * (len(header) - 1))


def fmt_num(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.3f}"


def confidence_table(report: dict[str, Any]) -> ReportTable:
    """Per scene and for all: scene accuracy, the mean probability of the chosen scene, ECE,
    NLL, the images that abstained (``--min-scene-prob``), the scene accuracy and the median
    errors of the answered images beside those of all (for all: averages of the per-scene
    medians)."""
    units = {d["dataset"]: d.get("units", "m") for d in report["datasets"]}
    rows = []
    for e in report["scenes"]:
        u, a = units.get(e["dataset"], "m"), e["answered"]
        rows.append([f"{e['dataset']}/{e['scene']}", str(e["n"]), fmt_pct(e["scene_accuracy"]),
                     fmt_pct(e["mean_scene_prob"]), fmt_pct(e["scene_ece"]),
                     fmt_num(e["scene_nll"]), str(e["abstained"]), fmt_pct(a["scene_accuracy"]),
                     fmt_pose(e["median_position_m"], e["median_orientation_deg"], u),
                     f"{fmt_pose(a['median_position_m'], a['median_orientation_deg'], u)} "
                     f"({a['n']})"])
    ov = report["overall"]
    u = "m" if all(d.get("units", "m") == "m" for d in report["datasets"]) else "sfm"
    ans = ov["answered"]
    rows.append(["all", str(ov["n"]), fmt_pct(ov["scene_accuracy"]),
                 fmt_pct(ov["mean_scene_prob"]), fmt_pct(ov["scene_ece"]),
                 fmt_num(ov["scene_nll"]), str(ov["abstained"]), fmt_pct(ans["scene_accuracy"]),
                 fmt_pose(ov["avg_median_position_m"], ov["avg_median_orientation_deg"], u),
                 f"{fmt_pose(ans['avg_median_position_m'], ans['avg_median_orientation_deg'], u)}"
                 f" ({ans['n']})"])
    header = ["Scene", "n", "Scene accuracy", "Mean scene_prob", "ECE", "NLL", "Abstained",
              "Accuracy (answered)", "Median (all)", "Median (answered)"]
    return ReportTable("Scene confidence", header, rows, "l" + "r" * (len(header) - 1))


def _confidence_lines(report: dict[str, Any]) -> list[str]:
    """``report.md``'s section on the scene probabilities."""
    t = report.get("scene_temperature")
    cal = report.get("calibration") or {}
    p = cal.get("min_scene_prob", 0.0)
    temp = (f"at the temperature {t:.3g} fitted at the end of training" if t is not None
            else "as the model gives them (no temperature applied)")
    return ["## Scene confidence", "",
            f"Scene probabilities {temp}. *Mean scene_prob*: the mean probability of the "
            "chosen scene; *ECE*: the expected calibration error of that probability "
            f"({cal.get('bins', '?')} equal-width bins); *NLL*: the mean negative "
            "log-probability of the true scene. "
            + (f"Images whose chosen scene's probability is below {p:g} abstain "
               "(`--min-scene-prob`): they are counted, kept in predictions.parquet "
               "(`abstained`), and left out of the answered medians (image counts in "
               "brackets)." if p > 0 else "No image abstains (`--min-scene-prob` 0)."),
            "", *confidence_table(report).markdown(), *_shortlist_lines(report)]


def _shortlist_lines(report: dict[str, Any]) -> list[str]:
    """With a scene shortlist: how often each scene's true scene was decoded."""
    overall = (report.get("overall") or {}).get("shortlist_recall")
    if overall is None:
        return []
    each = ", ".join(f"{e['dataset']}/{e['scene']} {fmt_pct(e['shortlist_recall'])}"
                     for e in report["scenes"])
    return ["", f"Shortlist recall (the true scene among those decoded, an upper bound on "
                f"the scene accuracy): {fmt_pct(overall)} of all images; {each}."]


def confusion_table(report: dict[str, Any]) -> ReportTable | None:
    """Per scene with misclassified images: how many, and which scenes they went to (most
    first); ``None`` when every image's scene was right."""
    rows = []
    for e in report["scenes"]:
        wrong = e.get("misclassified_as") or []
        if not wrong:
            continue
        same = all(w["dataset"] == e["dataset"] for w in wrong)
        went = ", ".join(f"{w['scene'] if same else w['dataset'] + '/' + w['scene']} ({w['n']})"
                         for w in wrong)
        rows.append([f"{e['dataset']}/{e['scene']}", str(e["n"]),
                     str(sum(w["n"] for w in wrong)), fmt_pct(e["scene_accuracy"]), went])
    if not rows:
        return None
    return ReportTable("Misclassified images", ["Scene", "n", "Wrong", "Scene accuracy",
                                                "Classified as"], rows, "lrrrl")


def runtime_table(report: dict[str, Any]) -> ReportTable | None:
    rt = report.get("runtime") or {}
    rows = []
    if rt.get("ms_per_image_batch1") is not None:
        rows.append(["1", f"{rt['ms_per_image_batch1']:.1f}",
                     f"{rt.get('n_timed_batch1', '?')} images"])
    if rt.get("ms_per_image_batch") is not None:
        rows.append([str(rt.get("batch_size", "?")), f"{rt['ms_per_image_batch']:.1f}",
                     f"{rt.get('n_timed_batch', '?')} images"])
    if not rows:
        return None
    return ReportTable("Inference time", ["Batch", "ms / image", "measured on"], rows, "rrl")


def render_markdown(report: dict[str, Any]) -> str:
    """``report.md`` from the JSON report: per dataset a paper-style table (scene columns,
    ``pos/orient`` median cells, the average of the medians last), then the details."""
    ck = report.get("checkpoint") or {}
    lines = [f"# Evaluation of {Path(str(ck.get('path', 'model'))).name}", ""]
    lines += [
        f"- checkpoint: `{ck.get('path', '?')}` (step {ck.get('step', '?')})",
        f"- data: {', '.join(f'`{p}`' for p in report.get('packs', []))}, "
        f"split `{report.get('split', '?')}`",
        f"- {report['overall']['n']} images, {report['overall']['n_scenes']} scenes; "
        f"msapr {report.get('msapr_version', '?')}, {report.get('created_utc', '')}",
        "",
        "Median position/orientation error per scene; *Average* is the mean of the per-scene "
        "medians, as the MS-Transformer paper reports it. The baseline predicts each scene's "
        "mean training position and chordal-mean training rotation. The nearest training "
        "pose is an oracle: for each image the training pose closest to its true pose, what "
        "a model that only recognised its training views could score at best; where it is "
        "far off, the test images leave the training coverage.",
        "",
    ]
    for t in dataset_tables(report):
        lines += [f"## {t.title.split(':')[0]}", "", *t.markdown()]
    summary = summary_table(report)
    if summary is not None:
        lines += [f"## {summary.title}", "", *summary.markdown()]
    lines += ["## Per-scene details", "",
              "Errors as position/orientation. *Right*/*wrong*: median over the images whose "
              "scene the model classified right/wrong (count in brackets). Recall: share of "
              "images within both thresholds.", "", *detail_table(report).markdown()]
    lines += _confidence_lines(report)
    confusion = confusion_table(report)
    if confusion is not None:
        lines += ["## Misclassified images", "",
                  "Images whose scene the model got wrong, and the scenes it chose instead "
                  "(image counts in brackets; a scene of the same dataset is named alone).", "",
                  *confusion.markdown()]
    runtime = runtime_table(report)
    if runtime is not None:
        rt = report["runtime"]
        lines += ["## Inference time", "",
                  f"Model forward pass only (after the crop), on {rt.get('device_name', '?')}"
                  f"{' with device synchronisation' if rt.get('synchronized') else ''}.", "",
                  *runtime.markdown()]
    files = report.get("files") or {}
    if files.get("plots"):
        lines += ["## Plots", ""]
        lines += [f"![{Path(p).stem}]({p})" for p in files["plots"]] + [""]
    if files.get("curves"):
        lines += ["## Training", "",
                  "The curves of the run the checkpoint comes from (its `metrics.jsonl`; the "
                  "dashed line is the checkpoint's step).", ""]
        lines += [f"![{Path(p).stem}]({p})" for p in files["curves"]] + [""]
    return "\n".join(lines)
