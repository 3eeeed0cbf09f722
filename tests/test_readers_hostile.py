"""Property tests over the readers' inputs (issue 35): label files, tables, CSVs and manifests,
edited at random, are either read correctly or refused with a clean error, never a traceback.

Each example starts from a valid file (the writers of tests/test_sources.py, a real pack's
manifest) and applies a few edits hypothesis draws: a token replaced by a hostile one (nan,
1e400, a path out of the dataset, a NUL, non-UTF-8 bytes), a line dropped, doubled or cut, a
line of junk inserted. The read then either raises :class:`MsaprError` (what the CLI prints as
one ``error:`` line) or returns records that keep the project's pose contract: finite
positions, unit quaternions with w >= 0, images inside the dataset. The number of examples is
bounded so that the file takes seconds.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from msapr.config.errors import MsaprError
from msapr.pipeline.sources import SourceOptions, load_source
from test_sources import write_7scenes, write_cambridge, write_colmap, write_csv

EXAMPLES = settings(max_examples=40, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])

HOSTILE = ["nan", "inf", "-inf", "1e400", "-1e400", "1e308", "", "0", "-0", "abc", "1,2", "\x00",
           "é", "9" * 40, "../../etc/hostname", "/etc/hostname", "seq1/absent.png", "0x10",
           "1_000", "  ", "\t", '"', "'", ";", "#", "train", "test", "-1", "1e-320"]
TOKEN = st.one_of(st.sampled_from(HOSTILE), st.text(max_size=12))


@st.composite
def edits(draw):
    """A list of edits: (kind, line number, token)."""
    kinds = st.sampled_from(["token", "token", "token", "drop", "double", "cut", "junk"])
    return draw(st.lists(st.tuples(kinds, st.integers(0, 40), TOKEN), min_size=1, max_size=4))


def apply(text: str, changes) -> str:
    lines = text.split("\n")
    for kind, at, token in changes:
        i = at % max(1, len(lines))
        if kind == "token":
            parts = re.split(r"([ ,\t]+)", lines[i])
            words = [k for k in range(0, len(parts), 2)]
            parts[words[at % len(words)]] = token
            lines[i] = "".join(parts)
        elif kind == "drop":
            del lines[i]
        elif kind == "double":
            lines.insert(i, lines[i])
        elif kind == "cut":
            lines[i] = lines[i][: at % (len(lines[i]) + 1)]
        else:
            lines.insert(i, token)
    return "\n".join(lines)


def _check_records(result, root: Path) -> None:
    root = root.resolve()
    for r in result.records:
        assert np.isfinite(r.position).all(), r
        q = np.asarray(r.orientation)
        assert np.isfinite(q).all() and abs(np.linalg.norm(q) - 1.0) < 1e-6, r
        assert q[0] >= 0, r
        assert r.path.resolve().is_relative_to(root), r


def _read_or_refuse(spec: str, options: SourceOptions, root: Path) -> None:
    """The property: a clean refusal or a read that keeps the pose contract."""
    try:
        result = load_source(spec, options)
    except MsaprError as e:
        assert str(e).strip(), "an error without a message"
        return
    _check_records(result, root)


# Each case: (writer of a valid dataset under a folder, its label file relative to the folder,
# the spec and options to read it with).
CASES = {
    "cambridge": (lambda d: write_cambridge(d, scenes=("KingsCollege",), frames=3),
                  "KingsCollege/dataset_train.txt", lambda d: (str(d), {})),
    "7scenes": (lambda d: write_7scenes(d, scenes=("chess",), frames=2),
                "chess/seq-01/frame-000000.pose.txt", lambda d: (str(d), {})),
    "7scenes-split": (lambda d: write_7scenes(d, scenes=("chess",), frames=2),
                      "chess/TrainSplit.txt", lambda d: (str(d), {})),
    "csv": (lambda d: write_csv(d, rows=4), "labels.csv",
            lambda d: (f"csv:{d / 'labels.csv'}", {"convention": "c2w"})),
    "table": (lambda d: write_csv(d, rows=4), "labels.csv",
              lambda d: (f"table:{d / 'labels.csv'}", {})),
    "colmap": (lambda d: write_colmap(d / "proj", n=4), "proj/sparse/0/images.txt",
               lambda d: (str(d / "proj"), {"test_every": 2})),
}


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """Each case's valid dataset, written once; examples work on copies of the label file."""
    made = {}
    for name, (write, label, _) in CASES.items():
        folder = tmp_path_factory.mktemp(name)
        write(folder)
        made[name] = (folder, (folder / label).read_bytes())
    return made


@pytest.mark.parametrize("case", sorted(CASES))
def test_valid_files_read(case, originals):
    folder, _ = originals[case]
    spec, options = CASES[case][2](folder)
    assert load_source(spec, SourceOptions(**options)).records


@pytest.mark.parametrize("case", sorted(CASES))
@EXAMPLES
@given(changes=edits(), skip=st.booleans())
def test_edited_label_files_read_or_refuse(case, originals, changes, skip):
    folder, original = originals[case]
    label = folder / CASES[case][1]
    try:
        label.write_text(apply(original.decode(), changes))
        spec, options = CASES[case][2](folder)
        on_error = "skip" if skip else "fail"
        _read_or_refuse(spec, SourceOptions(on_error=on_error, **options), folder)
    finally:
        label.write_bytes(original)


@pytest.mark.parametrize("case", sorted(CASES))
@EXAMPLES
@given(at=st.integers(0, 10_000), junk=st.binary(min_size=1, max_size=8))
def test_label_files_with_bytes_not_utf8_read_or_refuse(case, originals, at, junk):
    folder, original = originals[case]
    label = folder / CASES[case][1]
    at %= len(original) + 1
    try:
        label.write_bytes(original[:at] + b"\xff" + junk + original[at:])
        spec, options = CASES[case][2](folder)
        _read_or_refuse(spec, SourceOptions(**options), folder)
    finally:
        label.write_bytes(original)


# ----------------------------------------------------------------------------- manifests

MANIFEST_EDITS = st.sampled_from([
    ("drop", "position"), ("drop", "orientation"), ("drop", "scene_id"), ("drop", "shard"),
    ("null", "position"), ("null", "scene"), ("null", "offset"), ("nan", "position"),
    ("nan", "orientation"), ("negative", "offset"), ("negative", "size"), ("huge", "size"),
    ("huge", "offset"), ("string", "scene_id"), ("string", "offset"), ("empty", "key"),
])


def _edit_manifest(table: pa.Table, kind: str, column: str) -> pa.Table:
    i = table.schema.get_field_index(column)
    n = table.num_rows
    if kind == "drop":
        return table.remove_column(i)
    values = table.column(column).to_pylist()
    if kind == "null":
        values[0] = None
    elif kind == "nan":
        values[0] = [float("nan")] * len(values[0])
    elif kind == "negative":
        values[0] = -1
    elif kind == "huge":
        values[0] = 10**15
    elif kind == "string":
        return table.set_column(i, column, pa.array([str(v) for v in values]))
    elif kind == "empty":
        values[0] = ""
    column_type = table.schema.field(column).type
    assert len(values) == n
    return table.set_column(i, pa.field(column, column_type), pa.array(values, type=column_type))


@pytest.fixture(scope="module")
def tiny_pack(tmp_path_factory):
    from msapr.pipeline.pack import PackOptions, pack

    root = tmp_path_factory.mktemp("hostile-pack")
    write_cambridge(root / "data", scenes=("KingsCollege",), frames=3)
    pack(root / "pack", [str(root / "data")], PackOptions(workers=0))
    return root / "pack"


@EXAMPLES
@given(edit=MANIFEST_EDITS)
def test_edited_manifests_read_or_refuse(tiny_pack, tmp_path_factory, edit):
    from msapr.config.run import DataConfig
    from msapr.manifests.verify import verify_pack
    from msapr.pipeline.selection import select

    work = tmp_path_factory.mktemp("edited") / "pack"
    shutil.copytree(tiny_pack, work)
    manifest = next((work / "manifests").glob("*-train.parquet"))
    table = pq.read_table(manifest)
    pq.write_table(_edit_manifest(table, *edit), manifest)
    for read in (lambda: verify_pack(work, workers=0), lambda: select([work], DataConfig()),
                 lambda: select([work], DataConfig(), "test")):
        try:
            read()
        except MsaprError as e:
            assert str(e).strip()
