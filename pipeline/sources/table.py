"""A generic table of images and poses (CSV or Parquet), for users' own captures.

One row per image. Logical columns (``--column LOGICAL=ACTUAL`` renames any of them):

===========  ========  ============================================================
logical      needed    found by default under (case-insensitive)
===========  ========  ============================================================
``image``    yes       image, img_path, image_path, path, file, filename
``split``    yes       split (values ``train`` / ``test``)
``x y z``    yes       x/tx/t1, y/ty/t2, z/tz/t3
``q1..q4``   yes       q1..q4, or q + the letters of ``--quat-order`` (qw qx qy qz)
``scene``    no        scene (default: one scene named after the dataset)
``seq``      no        seq, sequence (default: the image's folder, else ``main``)
``frame``    no        frame (default: the image's file name without extension)
``hfov``     no        hfov, hfov_deg, fov: the image's horizontal field of view in
                       degrees (default, or an empty cell: unknown; ``--hfov`` overrides)
===========  ========  ============================================================

Conventions are explicit options: ``--quat-order`` (the order of q1..q4: ``wxyz`` or
``xyzw``), ``--convention`` (the quaternion's rotation: ``c2w``, the default, or ``w2c``)
and ``--position`` (``x y z`` is the camera ``centre``, the default, or the
``translation`` t of the world-to-camera transform ``X_cam = R_w2c X_world + t``).
Image paths are relative to ``--root`` (default: the table's folder).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
from msapr.config.choices import Split, values
from msapr.config.errors import not_utf8
from msapr.geometry.checks import check_finite, check_quaternions
from msapr.geometry.pose import canonical_quat, pose_from_w2c, quat_c2w_from_w2c
from msapr.manifests.schema import is_field_of_view
from msapr.pipeline.sources.base import Layout, Record, SourceResult
from msapr.pipeline.sources.errors import SourceError
from msapr.pipeline.sources.faults import Faults, earlier
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.records import (
    Row,
    dataset_name,
    finish,
    frame_names,
    keep_good,
    merge_reasons,
    select_scenes,
    to_records,
)
from msapr.pipeline.sources.tree import DirTree, outside_reason

FORMAT = "table"
# SourceOptions fields this reader uses (besides name, on_error).
OPTIONS = ("root", "convention", "position", "quat_order", "columns", "scenes",
           "poses_only", "max_rows")
DESCRIPTION = "a table of images and poses (.csv, .parquet or .pq)"
SUFFIXES = (".csv", ".parquet", ".pq")
LOGICAL = ("image", "scene", "split", "seq", "frame", "x", "y", "z", "q1", "q2", "q3", "q4",
           "hfov")
REQUIRED = ("image", "split", "x", "y", "z", "q1", "q2", "q3", "q4")
NUMERIC = ("x", "y", "z", "q1", "q2", "q3", "q4")
ALIASES = {
    "image": ("image", "img_path", "image_path", "path", "file", "filename"),
    "scene": ("scene",),
    "split": ("split",),
    "seq": ("seq", "sequence"),
    "frame": ("frame",),
    "hfov": ("hfov", "hfov_deg", "fov"),
    "x": ("x", "tx", "t1"),
    "y": ("y", "ty", "t2"),
    "z": ("z", "tz", "t3"),
}


@dataclass
class Table:
    """A table's cells by logical column, with each row's location for messages."""

    file: Path
    cells: dict[str, list]  # logical column -> one value per row (str, number or None)
    locations: list[str]
    widths: list[int] | None = None  # CSV: fields per row, to report short or long lines
    width: int = 0  # CSV: fields in the header


def default_mapping(header: list[str], quat_order: str, overrides: dict[str, str], file: Path):
    """Logical column -> actual column name, from the aliases and ``--column`` overrides."""
    unknown = sorted(set(overrides) - set(LOGICAL))
    if unknown:
        raise SourceError(
            f"--column: {', '.join(unknown)} not a logical column (one of {', '.join(LOGICAL)})"
        )
    by_lower = {h.strip().lower(): h for h in header}
    mapping: dict[str, str] = {}
    for logical in LOGICAL:
        if logical in overrides:
            actual = overrides[logical]
            if actual not in header:
                raise SourceError(
                    f"--column {logical}={actual}: {file} has no column {actual!r} (it has: "
                    f"{', '.join(header)})"
                )
            mapping[logical] = actual
            continue
        if logical.startswith("q"):
            i = int(logical[1]) - 1
            names: tuple[str, ...] = (logical, "q" + quat_order[i])
        else:
            names = ALIASES[logical]
        found = next((by_lower[n] for n in names if n in by_lower), None)
        if found is not None:
            mapping[logical] = found
        elif logical in REQUIRED:
            raise SourceError(
                f"{file}: no column for {logical!r} (looked for {', '.join(names)}; it has: "
                f"{', '.join(header)}); name it with --column {logical}=COLUMN"
            )
    return mapping


def _too_many(file: Path, max_rows: int) -> SourceError:
    return SourceError(f"{file}: more than {max_rows} rows, the most read here; keep the "
                       "rows wanted (every K-th pose, the scenes wanted) in a smaller file")


def read_csv(file: Path, mapping_for, max_rows: int = 0) -> Table:
    """A CSV table; ``mapping_for(header, file)`` picks the columns. Locations: ``file:line``.
    ``max_rows > 0``: an error past that many rows, raised as the row is reached."""
    try:
        f = open(file, newline="", encoding="utf-8-sig")
    except OSError as e:
        raise SourceError(f"{file}: cannot read ({e})") from e
    try:
        with f:
            return _csv_table(file, f, mapping_for, max_rows)
    except UnicodeDecodeError as e:  # decoded a block at a time: no line to name
        raise SourceError(not_utf8(file, e)) from None


def _csv_table(file: Path, f, mapping_for, max_rows: int) -> Table:
    """The rows of the open CSV ``f`` (see :func:`read_csv`)."""
    reader = csv.reader(f)
    header = next(reader, None)
    if header is None:
        raise SourceError(f"{file}: empty file; expected a header line")
    mapping = mapping_for([h.strip() for h in header], file)
    index = {h.strip(): i for i, h in enumerate(header)}
    cols = {logical: index[actual] for logical, actual in mapping.items()}
    cells: dict[str, list] = {logical: [] for logical in cols}
    locations: list[str] = []
    widths: list[int] = []
    width = len(header)
    try:
        for fields in reader:
            if not fields or (len(fields) == 1 and not fields[0].strip()):
                continue
            if len(locations) == max_rows > 0:
                raise _too_many(file, max_rows)
            locations.append(f"{file}:{reader.line_num}")
            widths.append(len(fields))
            # A short or long line keeps its place (as Nones) and is reported later.
            ok = len(fields) == width
            for logical, i in cols.items():
                cells[logical].append(fields[i].strip() if ok else None)
    except csv.Error as e:
        raise SourceError(f"{file}:{reader.line_num}: not readable as CSV ({e})") from e
    return Table(file, cells, locations, widths, width)


def read_parquet(file: Path, mapping_for, max_rows: int = 0) -> Table:
    """A Parquet table. Locations are ``file, row N`` (1-based). ``max_rows > 0``: an error
    past that many rows, from the file's metadata before any row is read."""
    import pyarrow.parquet as pq

    try:
        schema = pq.read_schema(file)
        if 0 < max_rows < pq.read_metadata(file).num_rows:
            raise _too_many(file, max_rows)
        mapping = mapping_for(list(schema.names), file)
        table = pq.read_table(file, columns=sorted(set(mapping.values())))
    except (OSError, ValueError) as e:  # pyarrow's errors derive from these
        raise SourceError(f"{file}: cannot read as Parquet ({e})") from e
    cells = {logical: table.column(actual).to_pylist() for logical, actual in mapping.items()}
    n = table.num_rows
    return Table(file, cells, [f"{file}, row {i}" for i in range(1, n + 1)])


def read_table(file: Path, mapping_for, max_rows: int = 0) -> Table:
    if file.suffix.lower() == ".csv":
        return read_csv(file, mapping_for, max_rows)
    return read_parquet(file, mapping_for, max_rows)


def _number(value) -> float | None:
    if value is None or isinstance(value, bool):
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def convert_poses(
    t: np.ndarray, q: np.ndarray, convention: str, position: str
) -> tuple[np.ndarray, np.ndarray]:
    """Project-convention poses from (N, 3) ``t`` and unit (N, 4) w-first quaternions ``q``.

    ``convention``: ``q`` is the camera-to-world (``c2w``) or world-to-camera (``w2c``)
    rotation. ``position``: ``t`` is the camera ``centre`` or the ``translation`` of
    ``X_cam = R_w2c X_world + t``.
    """
    # Inverting a rotation is its own inverse: the same call turns c2w into w2c.
    q_w2c = q if convention == "w2c" else quat_c2w_from_w2c(q)
    if position == "translation":
        return pose_from_w2c(q_w2c, t)
    q_c2w = canonical_quat(q) if convention == "c2w" else quat_c2w_from_w2c(q)
    return np.asarray(t, np.float64), q_c2w


def _source(image: str, root: Path) -> str:
    """The image path relative to the dataset root (an absolute path outside it, allowed by
    --allow-outside-root, stays so)."""
    p = Path(image)
    if not p.is_absolute():
        return PurePosixPath(image).as_posix()
    try:
        return p.relative_to(root).as_posix()
    except ValueError:
        return p.as_posix()


def _text(cells: dict[str, list], column: str, i: int) -> str:
    value = cells[column][i] if column in cells else None
    return "" if value is None else str(value).strip()


@dataclass
class _Candidate:
    scene: str
    split: str
    seq: str
    frame: str  # "" until derived from the image path
    source: str
    path: Path
    location: str
    numbers: list[float]
    hfov: float | None = None


def _row_candidate(
    table: Table, i: int, dataset: str, root: Path, images: DirTree, faults, scenes: dict,
    poses_only: bool = False,
):
    """The sample of row ``i``, or ``None`` after reporting why it is unusable (a missing
    image is one reason, unless ``poses_only``).

    Each scene named is entered in ``scenes`` (so one whose every row is bad is reported
    as empty rather than silently missing).
    """
    cells, location = table.cells, table.locations[i]
    if table.widths is not None and table.widths[i] != table.width:
        reason = f"expected {table.width} fields, found {table.widths[i]}"
        faults.sample(location, reason, location)
        return None
    image = _text(cells, "image", i).replace("\\", "/").removeprefix("./")
    if not image:
        faults.sample(location, "no image path", location)
        return None
    source = _source(image, root)
    scene = _text(cells, "scene", i) if "scene" in cells else dataset
    if not scene:
        faults.sample(location, "no scene name", source)
        return None
    scenes.setdefault(scene, str(table.file))
    split = _text(cells, "split", i).lower()
    if split not in values(Split):
        reason = f"split {cells['split'][i]!r} is neither 'train' nor 'test'"
        faults.sample(location, reason, source, scene)
        return None
    numbers = [_number(cells[c][i]) for c in NUMERIC]
    if None in numbers:
        bad = NUMERIC[numbers.index(None)]
        value = cells[bad][i]
        empty = value is None or (isinstance(value, str) and not value)
        reason = (
            f"column {bad!r} is empty" if empty else f"column {bad!r}: {value!r} is not a number"
        )
        faults.sample(location, reason, source, scene)
        return None
    path = Path(image) if Path(image).is_absolute() else root / image
    real = images.outside(image)
    if real is not None:
        faults.sample(location, outside_reason(images, image, real), source, scene)
        return None
    exists = path.is_file() if Path(image).is_absolute() else images.is_file(image)
    if not exists and not poses_only:
        faults.sample(location, f"image {path} is missing", source, scene)
        return None
    hfov = None
    if _text(cells, "hfov", i):
        hfov = _number(cells["hfov"][i])
        if hfov is None or not is_field_of_view(hfov):
            reason = (f"column 'hfov': {cells['hfov'][i]!r} is not a field of view in degrees "
                      "(in (0, 180); leave the cell empty where it is unknown)")
            faults.sample(location, reason, source, scene)
            return None
    seq = _text(cells, "seq", i) or (PurePosixPath(source).parent.name or "main")
    frame = _text(cells, "frame", i)
    return _Candidate(scene, split, seq, frame, source, path, location, numbers, hfov)


def load_tables(
    files: list[Path],
    *,
    root: Path,
    dataset: str,
    fmt: str,
    mapping_for,
    convention: str,
    position: str,
    quat_order: str,
    options: SourceOptions,
) -> SourceResult:
    """Records from one or more tables read with the same column mapping and conventions."""
    faults = Faults(dataset, options.on_error)
    images = DirTree(root, allow_outside=options.allow_outside)
    scenes: dict[str, str] = {}  # scene -> the first file naming it
    seen: dict[str, tuple[Path, _Candidate]] = {}  # source -> its first row and file
    found: list[_Candidate] = []
    repeated = 0  # rows that another file lists alike, counted once
    for file in files:
        table = read_table(file, mapping_for, options.max_rows)
        for i in range(len(table.locations)):
            c = _row_candidate(table, i, dataset, root, images, faults, scenes,
                               options.poses_only)
            if c is None:
                continue
            if options.scenes and c.scene not in options.scenes:
                continue
            if c.source in seen:
                repeated += _repeat(seen[c.source], file, c, faults)
                continue
            seen[c.source] = (file, c)
            found.append(c)
    chosen = select_scenes(list(scenes), options.scenes, ", ".join(map(str, files)))
    derived = frame_names([c.source for c in found], [(c.scene, c.seq) for c in found])
    rows: list[Row] = []
    numbers: list[list[float]] = []
    fovs: list[float | None] = []
    frames: dict[tuple[str, str, str], str] = {}
    for c, frame in zip(found, derived, strict=True):
        key = (c.scene, c.seq, c.frame or frame)
        if key in frames:
            first = earlier(frames[key], c.location)
            reason = f"frame {key[2]!r} of {c.scene}/{c.seq} is used already (at {first})"
            faults.sample(c.location, reason, c.source, c.scene)
            continue
        frames[key] = c.location
        rows.append(Row(c.scene, c.split, c.seq, key[2], c.source, c.path, None, c.location))
        numbers.append(c.numbers)
        fovs.append(c.hfov)
    records: list[Record] = []
    if rows:
        arr = np.asarray(numbers, dtype=np.float64)
        q = arr[:, 3:] if quat_order == "wxyz" else arr[:, [6, 3, 4, 5]]
        quats, q_reasons, renormalised = check_quaternions(q)
        keep = keep_good(
            rows, merge_reasons(check_finite(arr[:, :3], "position"), q_reasons), faults
        )
        faults.note_renormalised(rows, renormalised & keep)
        if keep.any():
            kept = [r for r, k in zip(rows, keep, strict=True) if k]
            positions, orientations = convert_poses(
                arr[keep, :3], quats[keep], convention, position
            )
            records = to_records(dataset, kept, positions, orientations,
                                 hfov_deg=[v for v, k in zip(fovs, keep, strict=True) if k])
    result = finish(dataset, fmt, root, records, faults, {s: scenes[s] for s in chosen})
    if repeated:
        result.notes.append(f"{repeated} duplicate row{'s' if repeated != 1 else ''} across "
                            "files counted once")
    return result


def _differs(first: _Candidate, again: _Candidate) -> list[str]:
    """What a second row of the same image says otherwise than its first."""
    fields = [("scene", first.scene != again.scene), ("split", first.split != again.split),
              ("seq", first.seq != again.seq), ("frame", first.frame != again.frame),
              ("pose", first.numbers != again.numbers), ("hfov", first.hfov != again.hfov)]
    return [name for name, differs in fields if differs]


def _repeat(first: tuple[Path, _Candidate], file: Path, c: _Candidate, faults) -> int:
    """1 when ``c`` repeats its image's first row from another file alike (label folders
    such as the reference's list each scene's rows in its own file and again in one of
    every scene); else 0 after reporting the repeat, naming both rows."""
    first_file, prev = first
    differs = _differs(prev, c)
    if first_file != file and not differs:
        return 1
    other = f" with a different {' and '.join(differs)}" if differs else ""
    reason = f"{c.source} is listed again{other} (first at {earlier(prev.location, c.location)})"
    faults.sample(c.location, reason, c.source, c.scene)
    return 0


def detect(path: Path) -> Layout | None:
    """A ``.csv`` (other than the reference's), ``.parquet`` or ``.pq`` file (the reference
    CSV's reader comes first in the registry)."""
    if path.is_file() and path.suffix.lower() in SUFFIXES:
        return Layout(FORMAT, path, False)
    return None


def resolve(path: Path) -> Layout:
    """``table:PATH``: one table file."""
    if not (path.is_file() and path.suffix.lower() in SUFFIXES):
        raise SourceError(f"{path}: a table is one .csv, .parquet or .pq file")
    return Layout(FORMAT, path, False)


def load(layout: Layout, options: SourceOptions) -> SourceResult:
    """A generic table; see the module docstring for its columns and conventions."""
    file = layout.path
    root = (options.root or file.parent).expanduser()
    name = dataset_name(options.name, root, False, "table", file)
    convention = options.convention or "c2w"
    return load_tables(
        [file],
        root=root,
        dataset=name,
        fmt="table",
        mapping_for=lambda header, f: default_mapping(
            header, options.quat_order, options.columns, f
        ),
        convention=convention,
        position=options.position,
        quat_order=options.quat_order,
        options=options,
    )
