"""Turning checked rows into :class:`Record` lists: the steps every reader shares."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
from msapr.pipeline.sources.base import Record, SourceResult
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.faults import Faults


@dataclass(frozen=True)
class Row:
    """A sample found in a dataset's files whose pose is still to be checked and converted."""

    scene: str
    split: str
    seq: str
    frame: str
    source: str  # image path relative to the dataset root
    path: Path
    member: str | None
    location: str  # "file:line" of its pose, for messages


def keep_good(rows: list[Row], reasons: list[str | None], faults: Faults) -> np.ndarray:
    """Report every row with a reason as a fault; the mask of the rows without one."""
    keep = np.ones(len(rows), dtype=bool)
    for i, reason in enumerate(reasons):
        if reason is not None:
            faults.sample(rows[i].location, reason, rows[i].source, rows[i].scene)
            keep[i] = False
    return keep


def merge_reasons(*lists: list[str | None]) -> list[str | None]:
    """Per row, the first reason any check gave."""
    return [next((r for r in rs if r is not None), None) for rs in zip(*lists, strict=True)]


def to_records(
    dataset: str, rows: list[Row], positions: np.ndarray, orientations: np.ndarray,
    hfov_deg: float | list[float | None] | None = None,
) -> list[Record]:
    """Records from rows and their converted poses (N, 3) centres, (N, 4) w,x,y,z c2w, and
    the images' horizontal fields of view (one for all, one per row, or None: unknown)."""
    fovs = hfov_deg if isinstance(hfov_deg, list) else [hfov_deg] * len(rows)
    return [
        Record(
            dataset=dataset,
            scene=r.scene,
            split=r.split,  # type: ignore[arg-type]
            seq=r.seq,
            frame=r.frame,
            position=(float(p[0]), float(p[1]), float(p[2])),
            orientation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            source=r.source,
            path=r.path,
            member=r.member,
            hfov_deg=fov,
        )
        # "+ 0.0" turns -0.0 (from sign flips) into 0.0, so manifests print cleanly.
        for r, p, q, fov in zip(
            rows, (positions + 0.0).tolist(), (orientations + 0.0).tolist(), fovs, strict=True
        )
    ]


def frame_names(image_paths: list[str], groups: list[tuple[str, str]]) -> list[str]:
    """A frame name per image, unique within its ``(scene, seq)`` group.

    The file name up to its first dot (``frame-000000.color.png`` -> ``frame-000000``, as
    the native 7Scenes reader names it), where that is unique in the group; otherwise the
    whole relative path without its extension, ``/`` replaced by ``-``.
    """
    stems = [PurePosixPath(p).name.split(".")[0] or PurePosixPath(p).stem for p in image_paths]
    counts = Counter(zip(groups, stems, strict=True))
    return [
        s if counts[(g, s)] == 1 else str(PurePosixPath(p).with_suffix("")).replace("/", "-")
        for p, g, s in zip(image_paths, groups, stems, strict=True)
    ]


def select_scenes(found: list[str], wanted: list[str], where: str) -> list[str]:
    """The found scenes that ``--scenes`` asks for (all when it is empty), sorted."""
    if not wanted:
        return sorted(found)
    missing = sorted(set(wanted) - set(found))
    if missing:
        raise SourceError(
            f"--scenes: {', '.join(missing)} not found in {where} (it has: "
            f"{', '.join(sorted(found)) or 'no scenes'})"
        )
    return sorted(set(found) & set(wanted))


def finish(
    dataset: str,
    fmt: str,
    root: Path,
    records: list[Record],
    faults: Faults,
    scenes: dict[str, str],
) -> SourceResult:
    """Sort the records, and refuse a scene left without samples (even with ``skip``).

    ``scenes`` maps each scene that was read to where it lives, for the message.
    """
    if not scenes:
        raise SourceError(f"{root}: no {fmt} scenes found (dataset {dataset!r})")
    counts = Counter(r.scene for r in records)
    for scene, where in sorted(scenes.items()):
        if counts[scene] == 0:
            lost = faults.per_scene.get(scene, 0)
            plural = "s" if lost != 1 else ""
            why = f"{lost} problem{plural} left none usable" if lost else "its files list no images"
            raise SourceError(
                f"scene {scene!r} ({where}) has no samples: {why}; a scene needs at least one "
                "usable image with a pose (fix its files, or leave it out with --scenes)"
            )
    records.sort(key=lambda r: (r.scene, r.seq, r.frame))
    return SourceResult(dataset=dataset, format=fmt, root=root, records=records,
                        rejects=faults.rejects, renormalised=dict(faults.renormalised))


def dataset_name(
    name: str | None, root: Path, single_scene: bool, fmt: str, path: Path, scene: str = ""
) -> str:
    """``--name``, else the dataset root folder's name; a lone scene must be given one."""
    if name:
        return name
    if single_scene:
        raise SourceError(
            f"{path} is a single {fmt} scene ({(scene or path.name)!r}); pass --name DATASET to "
            "say which dataset it belongs to (its own name is the scene's)"
        )
    if not root.name:
        raise SourceError(f"{path}: cannot name the dataset after {root}; pass --name DATASET")
    return root.name
