"""Reading and writing a pack's Parquet files: manifests, the scene registry and rejects.

Writes are atomic (temporary name, fsync, rename). Reads check each file against its schema
in :mod:`msapr.manifests.schema` and fail with a message naming the file. The entry point for
everything that consumes a pack (stream, train, eval) is :func:`read_pack`::

    scenes, manifest = read_pack("packs/all")          # pyarrow Tables
    train = manifest.filter(pc.equal(manifest["split"], "train"))

Paths stored in a manifest (``shard``) are relative to the pack directory.

A pack is read where it lies: ``root`` is a local folder or a URL (``s3://bucket/pack``,
``https://host/pack``, ``pipe:...``; :func:`msapr.storage.remote.location`), each file
fetched whole in one request with the storage layer's retries. Only local packs are written
here (`pack` to a URL stages a local pack and uploads it: :mod:`msapr.manifests.publish`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from msapr.config.errors import MsaprError
from msapr.manifests.schema import (
    MANIFEST_SCHEMA,
    OPTIONAL_COLUMNS,
    REJECTS_SCHEMA,
    SCENES_SCHEMA,
    SCHEMA_VERSION,
    SPLITS,
    registry_problems,
)
from msapr.manifests.staging import pending_commits
from msapr.storage import atomic
from msapr.storage.remote import RemotePath, StorageError, location

Location = Path | RemotePath

SCENES_FILE = "scenes.parquet"
MANIFESTS_DIR = "manifests"
SHARDS_DIR = "shards"
REJECTS_DIR = "rejects"
# A manifest's schema metadata also indexes its shards (fingerprint, sha256, size, rejects),
# so that a rerun of `pack` can keep shards whose inputs did not change.
SHARD_INDEX_KEY = b"msapr.shards"
# ... and says what the dataset was packed from: {"format", "root"} (absolute path).
SOURCE_KEY = b"msapr.source"
# ... and how many of the split's samples per scene had a label quaternion whose norm was
# off 1 by more than print rounding, normalised by the reader: {scene: count}.
RENORMALISED_KEY = b"msapr.renormalised"


class NotAPackError(MsaprError):
    """A directory that is not (or not yet) a complete pack."""


def manifest_rel(dataset: str, split: str) -> str:
    return f"{MANIFESTS_DIR}/{dataset}-{split}.parquet"


def rejects_rel(dataset: str) -> str:
    return f"{REJECTS_DIR}/{dataset}.parquet"


def shard_rel(dataset: str, scene: str, split: str, index: int) -> str:
    return f"{SHARDS_DIR}/{dataset}/{scene}/{split}-{index:06d}.tar"


def write_table(
    path: Path,
    data: pa.Table | Sequence[dict],
    schema: pa.Schema,
    extra_metadata: dict[bytes, bytes] | None = None,
) -> None:
    """Write rows (dicts) or a table with exactly ``schema``, atomically."""
    table = data if isinstance(data, pa.Table) else pa.Table.from_pylist(list(data), schema)
    table = table.select(schema.names).cast(schema)
    meta = dict(schema.metadata or {})
    meta.update(extra_metadata or {})
    table = table.replace_schema_metadata(meta)
    with atomic.atomic_open(path) as f:
        pq.write_table(table, f)


def _parquet(path: Location) -> pa.Table:
    if isinstance(path, RemotePath):
        try:
            data = path.read_bytes()
        except StorageError as e:
            if e.missing:
                raise FileNotFoundError(str(path)) from None
            raise
        return pq.read_table(pa.BufferReader(data))
    return pq.read_table(path)


def read_table(path: Location | str, schema: pa.Schema) -> pa.Table:
    """Read a pack file and check it against ``schema`` (extra columns are dropped, a
    missing optional column reads as nulls). The table keeps the file's schema metadata
    (pose convention, versions, shard index)."""
    path = location(path)
    try:
        table = _parquet(path)
    except FileNotFoundError:
        raise NotAPackError(f"{path}: missing") from None
    except (OSError, pa.ArrowException) as e:
        raise MsaprError(f"{path}: not a readable Parquet file ({e}); repack: `msapr pack` "
                         "of the dataset's source into the same --out rebuilds it") from None
    meta = table.schema.metadata or {}
    found = meta.get(b"msapr.schema_version", b"?").decode()
    if found != SCHEMA_VERSION:
        raise MsaprError(
            f"{path}: pack schema version {found}, this msapr reads version {SCHEMA_VERSION}; "
            "repack the dataset with this version of msapr"
        )
    for field in schema:
        if field.name not in table.schema.names and field.name in OPTIONAL_COLUMNS:
            table = table.append_column(field, pa.nulls(table.num_rows, field.type))
        if field.name not in table.schema.names:
            raise MsaprError(f"{path}: column {field.name!r} is missing; repack the dataset")
        if not table.schema.field(field.name).type.equals(field.type):
            raise MsaprError(
                f"{path}: column {field.name!r} has type {table.schema.field(field.name).type}, "
                f"expected {field.type}; repack the dataset"
            )
        if not field.nullable and table.column(field.name).null_count:
            raise MsaprError(f"{path}: column {field.name!r} has "
                             f"{table.column(field.name).null_count} empty value(s), where every "
                             "row needs one; repack the dataset")
    return table.select(schema.names).cast(schema).replace_schema_metadata(meta)


def shard_index(table: pa.Table, path: object = "a manifest") -> dict[str, dict]:
    """The shard index in a manifest table's metadata (as :func:`read_table` returns it):
    ``{shard: {fingerprint, sha256, bytes, rejects}}``, empty for a manifest without one;
    ``path`` names the file when the index is damaged."""
    return _parse_index(table.schema.metadata or {}, path)


def _parse_index(meta: dict, path: object) -> dict[str, dict]:
    """The shard index of a manifest's metadata, refused naming ``path`` when it is not a
    JSON object of objects (a damaged or edited file)."""
    if SHARD_INDEX_KEY not in meta:
        return {}
    try:
        index = json.loads(meta[SHARD_INDEX_KEY])
    except (ValueError, UnicodeDecodeError) as e:
        index, why = None, f"not JSON ({e})"
    else:
        why = "not a JSON object of shard entries"
    if isinstance(index, dict) and all(isinstance(v, dict) for v in index.values()):
        return index
    raise MsaprError(f"{path}: its shard index ({SHARD_INDEX_KEY.decode()} metadata) is {why}; "
                     "repack: `msapr pack` of the dataset's source into the same --out "
                     "rebuilds it")


def _file_metadata(path: Location) -> dict | None:
    """A Parquet file's schema metadata (``{}`` without any), None for a missing file."""
    if isinstance(path, RemotePath):
        try:
            data = path.read_bytes()
        except StorageError as e:
            if e.missing:
                return None
            raise
        return pq.read_schema(pa.BufferReader(data)).metadata or {}
    return (pq.read_schema(path).metadata or {}) if path.is_file() else None


def read_shard_index(path: Location | str) -> dict[str, dict]:
    """The shard index stored in a manifest file's metadata (see :func:`shard_index`)."""
    path = location(path)
    return _parse_index(_file_metadata(path) or {}, path)


def read_renormalised(root: Location | str, dataset: str) -> dict[tuple[str, str], int]:
    """``(scene, split) -> count`` of samples whose label quaternion the reader renormalised
    (see :data:`RENORMALISED_KEY`; empty for a dataset packed without the count)."""
    out: dict[tuple[str, str], int] = {}
    for split in SPLITS:
        meta = _file_metadata(location(root) / manifest_rel(dataset, split)) or {}
        for scene, n in json.loads(meta.get(RENORMALISED_KEY, b"{}")).items():
            out[(scene, split)] = int(n)
    return out


def read_optional(path: Location, schema: pa.Schema) -> pa.Table | None:
    """:func:`read_table`, or None for a file that does not exist (one request remotely)."""
    if isinstance(path, RemotePath):
        try:
            return read_table(path, schema)
        except NotAPackError:
            return None
    return read_table(path, schema) if path.is_file() else None


def is_pack(root: Location | str) -> bool:
    return (location(root) / SCENES_FILE).is_file()


def _require_pack(root: Location | str) -> Location:
    root = location(root)
    if isinstance(root, RemotePath):
        return root  # reading its registry says whether it is one
    if not root.is_dir():
        raise NotAPackError(f"{root}: no such directory; make a pack with `msapr pack ... --out`")
    pending = pending_commits(root)
    if pending:
        raise NotAPackError(
            f"{root}: the commit of {', '.join(pending)} was interrupted; run any `msapr pack` "
            "into this directory again to finish it"
        )
    if not is_pack(root):
        raise NotAPackError(
            f"{root}: not a msapr pack (no {SCENES_FILE}); make one with "
            f"`msapr pack SOURCE --out {root}`"
        )
    return root


def _registry(root: Location) -> pa.Table:
    try:
        return read_table(root / SCENES_FILE, SCENES_SCHEMA)
    except NotAPackError:
        if isinstance(root, RemotePath):
            raise NotAPackError(
                f"{root}: not a msapr pack (no {SCENES_FILE} there); check the URL, or make "
                f"one with `msapr pack SOURCE --out {root}`") from None
        raise


def read_scenes(root: Location | str) -> pa.Table:
    """The scene registry (SCENES_SCHEMA), sorted by ``scene_id``; a registry that
    :func:`~msapr.manifests.schema.registry_problems` finds unusable is an error."""
    root = _require_pack(root)
    table = _registry(root)
    problems = registry_problems(table.to_pylist())
    if problems:
        raise MsaprError(
            f"{root / SCENES_FILE}: {'; '.join(problems)}: the scene registry is damaged; "
            f"any `msapr pack SOURCE --out {root}` rebuilds it from the manifests (`msapr "
            f"verify {root}` checks the pack)")
    return table.sort_by("scene_id")


def manifest_paths(root: Location | str) -> list[Location]:
    """Every ``DIR/manifests/<dataset>-<split>.parquet``, sorted by name (a remote pack that
    cannot be listed: those its registry's datasets would have)."""
    root = location(root)
    d = root / MANIFESTS_DIR
    if isinstance(root, RemotePath):
        found = d.files()
        if found is None:
            datasets = sorted(set(_registry(root).column("dataset").to_pylist()))
            return [root / manifest_rel(ds, sp) for ds in datasets for sp in SPLITS]
        return sorted((p for p in found if p.name.endswith(".parquet")
                       and "/" not in p.relative_to(d).as_posix()), key=lambda p: p.name)
    return sorted(d.glob("*.parquet")) if d.is_dir() else []


def read_manifests(
    root: Location | str, datasets: Iterable[str] | None = None,
    splits: Iterable[str] | None = None
) -> pa.Table:
    """All manifest rows of a pack (MANIFEST_SCHEMA), optionally only some datasets/splits.

    Rows come per file in name order, and within a file in shard order.
    """
    root = _require_pack(root)
    want_d = None if datasets is None else set(datasets)
    want_s = set(SPLITS if splits is None else splits)
    registry = _registry(root)
    known = set(registry.column("dataset").to_pylist())
    if want_d is not None and want_d - known:
        raise MsaprError(
            f"{root}: no dataset {', '.join(sorted(want_d - known))} in this pack "
            f"(it has: {', '.join(sorted(known)) or 'none'})"
        )
    tables = []
    for dataset in sorted(known if want_d is None else want_d):
        for split in SPLITS:
            if split not in want_s:
                continue
            # `pack` writes both; a pack made otherwise may lack a split
            table = read_optional(root / manifest_rel(dataset, split), MANIFEST_SCHEMA)
            if table is not None:
                tables.append(table.replace_schema_metadata(MANIFEST_SCHEMA.metadata))
    if not tables:
        return MANIFEST_SCHEMA.empty_table()
    return pa.concat_tables(tables)


def read_source(root: Location | str, dataset: str) -> dict | None:
    """What ``dataset`` was packed from (``{"format", "root"}``, and ``capture`` for a
    `msapr map` output: its ``units`` and per-scene scale sources), or None when the pack
    does not say (or its train manifest is missing or damaged)."""
    try:
        meta = _file_metadata(location(root) / manifest_rel(dataset, "train"))
        return json.loads(meta[SOURCE_KEY]) if meta and SOURCE_KEY in meta else None
    except (OSError, ValueError, pa.ArrowException):  # damaged: it is being rebuilt
        return None


def position_units(root: Location | str, dataset: str) -> str:
    """``"m"``, or ``"sfm"`` for a dataset mapped without a scale (``msapr map --units
    sfm``): positions in the reconstruction's own units."""
    source = read_source(root, dataset) or {}
    return (source.get("capture") or {}).get("units", "m")


def read_rejects(root: Location | str, dataset: str) -> pa.Table | None:
    """The samples that `pack --on-error skip` left out of ``dataset``, or None."""
    return read_optional(location(root) / rejects_rel(dataset), REJECTS_SCHEMA)


class PackTables(NamedTuple):
    """A pack's scene registry and all its manifest rows (pyarrow Tables)."""

    scenes: pa.Table
    manifest: pa.Table


def read_pack(
    root: Location | str, datasets: Iterable[str] | None = None,
    splits: Iterable[str] | None = None
) -> PackTables:
    """Read a pack's registry and manifests; a clear :class:`NotAPackError` if ``root`` is
    not a complete pack. ``datasets``/``splits`` select manifest rows (default: all); the
    registry is always whole. Join shards with ``root / row["shard"]``."""
    return PackTables(read_scenes(root), read_manifests(root, datasets, splits))


def column_array(table: pa.Table, name: str) -> np.ndarray:
    """A column as numpy; fixed-size-list columns (poses) become ``(N, width)`` arrays."""
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        width = col.type.list_size
        return col.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
    return col.to_numpy(zero_copy_only=False)


def rows_of_scenes(packs: Sequence[Location | str], scenes: Iterable[tuple[str, str]],
                   split: str) -> pa.Table:
    """Every manifest row (MANIFEST_SCHEMA) of ``split`` whose ``(dataset, scene)`` is in
    ``scenes``, from every pack that has it, in pack then manifest order."""
    return rows_of_scenes_by_split(packs, scenes, [split])[split]


def rows_of_scenes_by_split(packs: Sequence[Location | str],
                            scenes: Iterable[tuple[str, str]], splits: Iterable[str]
                            ) -> dict[str, pa.Table]:
    """:func:`rows_of_scenes` of each of ``splits`` (a split named twice is one entry), each
    manifest file read once."""
    wanted = set(scenes)
    names = pa.array(sorted(f"{d}\x00{s}" for d, s in wanted))
    tables: dict[str, list[pa.Table]] = {split: [] for split in splits}
    for pack in packs:
        in_pack = set(read_scenes(pack).column("dataset").to_pylist())
        datasets = sorted({d for d, _ in wanted} & in_pack)
        if not datasets:
            continue
        for split, parts in tables.items():
            t = read_manifests(pack, datasets=datasets, splits=[split])
            ident = pc.binary_join_element_wise(t["dataset"], t["scene"], "\x00")
            parts.append(t.filter(pc.is_in(ident, names)))
    return {split: pa.concat_tables(parts) if parts else MANIFEST_SCHEMA.empty_table()
            for split, parts in tables.items()}
