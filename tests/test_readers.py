"""The reader registry: every registered format declares its contract, the command line
offers every option a reader reads, and every format round-trips rendered data.

A new format must add a writer to ``WRITERS`` below (the test says so when it is missing):
it writes the session's rendered Cambridge dataset in that format, and the reader must give
back the planned names, splits and poses.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
from pathlib import Path

import numpy as np
import pytest
from msapr.geometry import pose
from msapr.pipeline.sources import FORMATS, READERS, SourceOptions, load_source
from msapr.pipeline.sources.registry import COMMON_OPTIONS


def test_every_reader_declares_its_contract():
    fields = {f.name for f in dataclasses.fields(SourceOptions)}
    used = set(COMMON_OPTIONS)
    assert len(set(FORMATS)) == len(FORMATS)
    for r in READERS:
        assert isinstance(r.FORMAT, str) and isinstance(r.DESCRIPTION, str), r.__name__
        for fn in ("detect", "resolve", "load"):
            assert callable(getattr(r, fn, None)), f"{r.__name__} lacks {fn}()"
        unknown = set(r.OPTIONS) - fields
        assert not unknown, f"{r.FORMAT} reads options SourceOptions lacks: {unknown}"
        used |= set(r.OPTIONS)
    assert used == fields, f"SourceOptions fields no reader reads: {fields - used}"


def test_pack_command_offers_every_source_option():
    from msapr.cli import pack as cli_pack

    params = set(inspect.signature(cli_pack.command).parameters)
    renamed = {"format": "fmt", "columns": "column", "hfov_deg": "hfov"}  # --format, --column
    not_packing = {"poses_only", "max_rows"}  # msapr synth --trajectory's, not pack's
    missing = {f.name for f in dataclasses.fields(SourceOptions)
               if renamed.get(f.name, f.name) not in params and f.name not in not_packing}
    assert not missing, f"msapr pack has no option for {missing}"


# ----------------------------------------------------------------------------- round trip


def _frames(plan):
    return sorted(plan.frames(), key=lambda f: (f.scene, f.seq, f.frame))


def _as_cambridge(root: Path, plan, tmp: Path) -> tuple[str, SourceOptions]:
    return str(root), SourceOptions()


def _as_7scenes(root: Path, plan, tmp: Path) -> tuple[str, SourceOptions]:
    """The renders as 7Scenes: split lists, c2w matrices, the images linked under 7Scenes
    names (symbolic links out of the dataset's folder, hence allow_outside)."""
    out = tmp / "seven"
    for sc in plan.scenes:
        d = out / sc.name
        for split, fname in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
            nums = [s.number for s in sc.sequences if s.split == split]
            d.mkdir(parents=True, exist_ok=True)
            (d / fname).write_text("".join(f"sequence{n}\n" for n in nums))
        for seq in sc.sequences:
            sd = d / f"seq-{seq.number:02d}"
            sd.mkdir()
            for i, stem in enumerate(seq.frames):
                m = pose.c2w_matrix(seq.position[i], seq.orientation[i])
                (sd / f"frame-{i:06d}.pose.txt").write_text(
                    "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in m))
                (sd / f"frame-{i:06d}.color.png").symlink_to(
                    root / sc.name / seq.folder / plan.image_name(stem))
    return str(out), SourceOptions(allow_outside=True)


def _as_colmap(root: Path, plan, tmp: Path) -> tuple[str, SourceOptions]:
    """One COLMAP project per scene: images.txt with w2c qvec/tvec, every 3rd image test."""
    out = tmp / "colmap"
    for sc in plan.scenes:
        lines, k = [], 1
        for seq in sc.sequences:
            for i, stem in enumerate(seq.frames):
                r_w2c = pose.quat_to_matrix(seq.orientation[i]).T
                q = pose.matrix_to_quat(r_w2c)
                t = -r_w2c @ seq.position[i]
                name = f"{seq.folder}/{plan.image_name(stem)}"
                lines += [f"{k} {' '.join(f'{v:.17g}' for v in (*q, *t))} 1 {name}", ""]
                k += 1
        model = out / sc.name / "sparse" / "0"
        model.mkdir(parents=True)
        (model / "images.txt").write_text("\n".join(lines) + "\n")
        (out / sc.name / "images").symlink_to(root / sc.name)
    return str(out), SourceOptions(test_every=3)


def _as_csv(root: Path, plan, tmp: Path) -> tuple[str, SourceOptions]:
    rows = ["scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4"]
    for f in _frames(plan):
        rows.append(",".join([f.scene, f.split, f.seq, f.source,
                              *(f"{v:.17g}" for v in (*f.position, *f.orientation))]))
    path = tmp / "labels.csv"
    path.write_text("\n".join(rows) + "\n")
    return str(path), SourceOptions(name="ref", root=root, convention="c2w")


def _as_table(root: Path, plan, tmp: Path) -> tuple[str, SourceOptions]:
    """x,y,z,w quaternions of the world-to-camera rotation and its translation t."""
    rows = ["image,scene,split,seq,frame,tx,ty,tz,qx,qy,qz,qw"]
    for f in _frames(plan):
        r_w2c = pose.quat_to_matrix(np.array(f.orientation)).T
        q = pose.matrix_to_quat(r_w2c)
        t = -r_w2c @ np.array(f.position)
        rows.append(",".join([f.source, f.scene, f.split, f.seq, f.frame,
                              *(f"{v:.17g}" for v in (*t, *q[1:], q[0]))]))
    path = tmp / "poses.csv"
    path.write_text("\n".join(rows) + "\n")
    return str(path), SourceOptions(name="table", root=root, convention="w2c",
                                    position="translation", quat_order="xyzw")


def _as_map(root: Path, plan, tmp: Path) -> tuple[str, SourceOptions]:
    """What `msapr map` writes: the COLMAP projects above, and msapr-map.json beside them
    with every frame's split (as the capture's walks chose them) and the units."""
    out, _ = _as_colmap(root, plan, tmp)
    scenes = {sc.name: {"units": "m", "scale_source": "1 known distance", "splits": {
        f"{seq.folder}/{plan.image_name(stem)}": seq.split
        for seq in sc.sequences for stem in seq.frames}} for sc in plan.scenes}
    (Path(out) / "msapr-map.json").write_text(json.dumps({"msapr_map": 1, "scenes": scenes}))
    return out, SourceOptions()


WRITERS = {"7scenes": _as_7scenes, "cambridge": _as_cambridge, "colmap": _as_colmap,
           "csv": _as_csv, "table": _as_table, "map": _as_map}


def test_every_registered_format_has_a_round_trip_writer():
    assert set(WRITERS) == set(FORMATS), (
        f"formats without a writer in tests/test_readers.py: {set(FORMATS) - set(WRITERS)}")


@pytest.mark.parametrize("fmt", FORMATS)
def test_registered_reader_round_trips_rendered_data(fmt, synth_cambridge,
                                                     synth_cambridge_plan, tmp_path):
    spec, options = WRITERS[fmt](synth_cambridge, synth_cambridge_plan, tmp_path)
    res = load_source(spec, options)
    assert res.format == fmt and not res.rejects
    want = _frames(synth_cambridge_plan)
    # Records come sorted by (scene, seq, frame); every writer keeps that order.
    assert [r.scene for r in res.records] == [f.scene for f in want]
    if fmt != "colmap":  # COLMAP has no splits of its own: --test-every made them
        assert [r.split for r in res.records] == [f.split for f in want]
    np.testing.assert_allclose([r.position for r in res.records], [f.position for f in want],
                               atol=1e-9)
    np.testing.assert_allclose([r.orientation for r in res.records],
                               [f.orientation for f in want], atol=1e-9)
