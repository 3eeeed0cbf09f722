"""Training curves of one or more runs, from their ``RUN/metrics.jsonl`` (``msapr plot``, and
the training section of ``msapr eval``'s report).

Three PNG figures, every run in its own colour and labelled, the run's global step as x:

* ``loss.png``: the total loss and its terms (``loss``, ``pose`` = L_p, ``position`` = L_x,
  ``orientation`` = L_q, ``scene_nll``), and the gradient norm when clipping logged it;
* ``optimisation.png``: the learning rate, the learned loss weights ``s_x`` and ``s_q``, the
  training batches' median position / orientation errors and images/s;
* ``validation.png`` (runs that validated): per scene the validation median position
  (top row) and orientation error (bottom row) with the mean-pose baseline dotted, and
  the run's score and scene accuracy.

Each value is the mean over a logging window (``train.log_every`` steps), as in the log.
Stage boundaries are dotted vertical lines; ``mark_step`` (the evaluated checkpoint) a
dashed one. Drawn with matplotlib's object API, as :mod:`msapr.evaluate.plots`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from msapr.config.errors import MsaprError
from msapr.evaluate.plots import _colours, _figure, _save
from msapr.train.metrics_jsonl import read_metrics

LOSS_PANELS = (("loss", "total loss"), ("pose", "pose loss L_p"),
               ("scene_nll", "scene NLL"), ("position", "position loss L_x [m]"),
               ("orientation", "orientation loss L_q"), ("grad_norm", "gradient norm"))
OPTIM_PANELS = (("lr", "learning rate"), ("s_x", "s_x (learned position weight)"),
                ("s_q", "s_q (learned orientation weight)"),
                ("position_error", "batch median position error [m]"),
                ("orientation_error", "batch median orientation error [°]"),
                ("images_per_s", "images/s"))


@dataclass
class RunCurves:
    """A run's logged records: ``train`` and ``val`` in step order, the stage starts."""

    label: str
    path: Path
    train: list[dict[str, Any]] = field(default_factory=list)
    val: list[dict[str, Any]] = field(default_factory=list)

    @property
    def stage_starts(self) -> list[tuple[int, str]]:
        """``(first step, name)`` of every stage after the first."""
        out, last = [], None
        for r in self.train:
            stage = r.get("stage")
            if last is not None and stage != last:
                out.append((int(r["step"]), str(stage)))
            last = stage
        return out

    def series(self, kind: str, key: str, scene: str | None = None
               ) -> tuple[list[int], list[float]]:
        records = self.train if kind == "train" else self.val
        xs, ys = [], []
        for r in records:
            source = r.get("scenes", {}).get(scene, {}) if scene is not None else r
            v = source.get(key)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                xs.append(int(r["step"]))
                ys.append(float(v))
        return xs, ys


def metrics_file(run: Path) -> Path:
    """``RUN/metrics.jsonl`` of a run folder (or the file itself)."""
    run = Path(run)
    return run if run.is_file() else run / "metrics.jsonl"


def run_of_checkpoint(checkpoint: Path) -> Path | None:
    """The run folder a checkpoint lies in (``RUN/last.pt``, ``RUN/stage-NAME/step-N.pt``),
    when its ``metrics.jsonl`` is there; else None."""
    parent = Path(checkpoint).resolve().parent
    for folder in (parent, parent.parent):
        if (folder / "metrics.jsonl").is_file():
            return folder
        if not parent.name.startswith("stage-"):
            break
    return None


def load_runs(runs: Sequence[Path], labels: Sequence[str] | None = None) -> list[RunCurves]:
    """Read each run's ``metrics.jsonl``; labels default to the folder names (with their
    parents where two names are the same)."""
    paths = [Path(r) for r in runs]
    if labels and len(labels) != len(paths):
        raise MsaprError(f"--label given {len(labels)} times for {len(paths)} runs: give one "
                         "per run, in the same order")
    out = []
    for i, p in enumerate(paths):
        f = metrics_file(p)
        if not f.is_file():
            raise MsaprError(f"{p}: no metrics.jsonl; pass a run folder written by msapr train")
        try:
            records = read_metrics(f)
        except ValueError as e:
            raise MsaprError(f"{f} is not a metrics log ({e})") from None
        label = labels[i] if labels else _default_label(paths, i)
        out.append(RunCurves(label, p, [r for r in records if r.get("kind") == "train"],
                             [r for r in records if r.get("kind") == "val"]))
    return out


def _default_label(paths: list[Path], i: int) -> str:
    folders = [(p.parent if p.is_file() else p).resolve() for p in paths]
    name = folders[i].name
    if sum(f.name == name for f in folders) > 1:
        return f"{folders[i].parent.name}/{name}"
    return name


def plot_runs(runs: Sequence[Path], out: Path, *, labels: Sequence[str] | None = None,
              mark_step: int | None = None, prefix: str = "") -> list[Path]:
    """Write the curves of ``runs`` (run folders or their ``metrics.jsonl``) as PNGs into
    ``out`` (``<prefix>loss.png``, ``<prefix>optimisation.png``, ``<prefix>validation.png``
    when any run validated); returns their paths."""
    curves = load_runs(runs, labels)
    if not any(c.train for c in curves):
        raise MsaprError("no training records in " + ", ".join(str(c.path) for c in curves))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [_panel_figure(curves, "train", LOSS_PANELS, "training loss (mean per log window)",
                           out / f"{prefix}loss.png", mark_step),
             _panel_figure(curves, "train", OPTIM_PANELS, "optimisation",
                           out / f"{prefix}optimisation.png", mark_step)]
    if any(c.val for c in curves):
        files.append(_validation_figure(curves, out / f"{prefix}validation.png", mark_step))
    return [f for f in files if f is not None]


def _title(curves: list[RunCurves], what: str) -> str:
    return f"{curves[0].label}: {what}" if len(curves) == 1 else what


def _decorate(ax, curves: list[RunCurves], colours, mark_step: int | None) -> None:
    for c, colour in zip(curves, colours, strict=True):
        for step, name in c.stage_starts:
            ax.axvline(step, color=colour, ls=":", lw=1.0, alpha=0.8)
            ax.annotate(f"stage {name}", (step, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(2, -10), textcoords="offset points", fontsize=7,
                        color=colour)
    if mark_step is not None:
        ax.axvline(mark_step, color="black", ls="--", lw=0.9, alpha=0.7)
    ax.grid(alpha=0.3)
    ax.set_xlabel("step", fontsize=8)
    ax.tick_params(labelsize=7)


def _scale(ax, values: list[float]) -> None:
    """Log scale for a positive series spanning more than 20x (losses fall by decades)."""
    pos = [v for v in values if v > 0]
    if values and len(pos) == len(values) and max(pos) / min(pos) > 20:
        ax.set_yscale("log")


def _legend(fig, curves: list[RunCurves], colours) -> None:
    if len(curves) < 2:
        return
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=col, lw=2, label=c.label)
               for c, col in zip(curves, colours, strict=True)]
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4),
               fontsize=8, frameon=False)


def _panel_figure(curves, kind, panels, what, path: Path, mark_step) -> Path | None:
    present = [(k, name) for k, name in panels if any(c.series(kind, k)[0] for c in curves)]
    if not present:
        return None
    cols = 3
    rows = math.ceil(len(present) / cols)
    fig = _figure(4.0 * cols, 2.9 * rows + 0.6)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    colours = _colours(len(curves))
    for ax, (key, name) in zip(axes, present, strict=False):
        every: list[float] = []
        for c, colour in zip(curves, colours, strict=True):
            xs, ys = c.series(kind, key)
            if xs:
                ax.plot(xs, ys, color=colour, lw=1.3, marker="." if len(xs) < 30 else None,
                        ms=4)
                every += ys
        if key == "lr" and every and min(every) > 0:
            ax.set_yscale("log")  # decays are factors
        else:
            _scale(ax, every)
        ax.set_title(name, fontsize=9)
        _decorate(ax, curves, colours, mark_step)
    for ax in axes[len(present):]:
        ax.set_visible(False)
    _legend(fig, curves, colours)
    fig.suptitle(_title(curves, what), fontsize=11)
    return _save(fig, path)


def _validation_figure(curves: list[RunCurves], path: Path, mark_step) -> Path:
    scenes: list[str] = []
    for c in curves:
        for r in c.val:
            scenes += [s for s in r.get("scenes", {}) if s not in scenes]
    cols = len(scenes) + 1
    fig = _figure(max(3.1 * cols, 6.5), 6.4)
    axes = fig.subplots(2, cols, squeeze=False)
    colours = _colours(len(curves))
    rows = (("median_position_m", "baseline_position_m", "position [m]"),
            ("median_orientation_deg", "baseline_orientation_deg", "orientation [°]"))
    for j, scene in enumerate(scenes):
        for i, (key, base_key, unit) in enumerate(rows):
            ax = axes[i, j]
            every: list[float] = []
            for c, colour in zip(curves, colours, strict=True):
                xs, ys = c.series("val", key, scene)
                if xs:
                    ax.plot(xs, ys, color=colour, lw=1.4, marker="o", ms=3)
                    every += ys
                bx, by = c.series("val", base_key, scene)
                if bx:
                    ax.plot(bx, by, color=colour, lw=0.9, ls=":")
                    every += by
            _scale(ax, every)
            ax.set_title(f"{scene}: median {unit}", fontsize=8)
            _decorate(ax, curves, colours, mark_step)
    for i, (key, name) in enumerate((("score", "score (1 = mean-pose baseline)"),
                                     ("scene_accuracy", "scene accuracy"))):
        ax = axes[i, -1]
        for c, colour in zip(curves, colours, strict=True):
            xs, ys = c.series("val", key)
            if xs:
                ax.plot(xs, ys, color=colour, lw=1.4, marker="o", ms=3)
        if key == "score":
            ax.axhline(1.0, color="0.5", lw=0.8, ls=":")
        ax.set_title(f"all scenes: {name}", fontsize=8)
        _decorate(ax, curves, colours, mark_step)
    _legend(fig, curves, colours)
    fig.suptitle(_title(curves, "validation (held-out training frames; dotted: mean-pose "
                                "baseline)"), fontsize=11)
    return _save(fig, path)
