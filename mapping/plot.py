"""A top view of each mapped scene's walks: training and test camera centres in two colours.

With the world's z axis up (:mod:`msapr.mapping.align`), x-y is the floor plan.
"""

from __future__ import annotations

from pathlib import Path

from msapr.storage.atomic import replacing


def top_view(scenes: list, out: Path) -> Path:
    """One panel per scene (``SceneMap``: ``name``, ``centres`` by split, ``summary``),
    written to ``out`` (PNG) atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(scenes)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 4.2 * rows), squeeze=False)
    for ax, sc in zip(axes.flat, scenes, strict=False):
        unit = "m" if sc.summary["units"] == "m" else "SfM units"
        for split, colour in (("train", "tab:blue"), ("test", "tab:orange")):
            c = sc.centres.get(split)
            if c is not None and len(c):
                ax.plot(c[:, 0], c[:, 1], ".", ms=3, color=colour,
                        label=f"{split} ({len(c)} frames)")
        ax.set_title(f"{sc.name}: {sc.summary['registered']}/{sc.summary['frames']} "
                     "frames registered", fontsize=9)
        ax.set_xlabel(f"x ({unit})")
        ax.set_ylabel(f"y ({unit})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    with replacing(out, keep_suffix=True) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return out
