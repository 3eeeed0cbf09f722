"""`pack`: dataset records -> deterministic webdataset shards, Parquet manifests, scene registry.

The output contract (layout, sample fields, manifest columns, guarantees) is in
``docs/pack.md`` and DESIGN.md "Pack layout". How one dataset is packed:

1. its reader (``msapr.pipeline.sources``) yields records in the project's pose convention;
2. records are checked (finite poses, unit quaternions, unique keys) and keyed
   ``<dataset>_<scene>_<seq>_<frame>`` (sanitised to ``[A-Za-z0-9_-]``);
3. within each (scene, split) the samples are put in a seeded pseudo-random order (a hash of
   seed and key, so the order does not depend on numpy's generator or on other frames) and
   cut into shards of balanced counts;
4. each shard has a fingerprint of everything that determines its bytes; a shard already in
   the pack or finished in the staging area with the same fingerprint (and intact bytes) is
   kept, the others are encoded by a process pool and written, in order, by this process;
5. the new manifests, rejects and registry are staged, then published by one commit journal
   (:mod:`msapr.manifests.staging`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from msapr.config.choices import ImageFormat, OnError, check
from msapr.config.errors import MsaprError
from msapr.geometry.checks import stored_pose_fault
from msapr.manifests import sample
from msapr.manifests.io import (
    RENORMALISED_KEY,
    SCENES_FILE,
    SHARD_INDEX_KEY,
    SHARDS_DIR,
    SOURCE_KEY,
    is_pack,
    manifest_paths,
    manifest_rel,
    read_scenes,
    read_shard_index,
    read_source,
    read_table,
    rejects_rel,
    shard_rel,
    write_table,
)
from msapr.manifests.publish import default_stage, publish, pull_tables
from msapr.manifests.registry import assign_scene_ids, registry_rows, replace_dataset
from msapr.manifests.schema import (
    MANIFEST_SCHEMA,
    REJECTS_SCHEMA,
    SCENES_SCHEMA,
    SCHEMA_VERSION,
    SPLITS,
)
from msapr.manifests.shards import ShardWriter, file_sha256
from msapr.manifests.staging import STAGING_NAME, PackLock, Staging, recover
from msapr.manifests.workers import WorkerPool, default_workers
from msapr.pipeline.encode import Encoded, EncodeSpec, encode_task
from msapr.pipeline.sources import load_source
from msapr.pipeline.sources.archives import display
from msapr.pipeline.sources.base import Record, SourceResult
from msapr.pipeline.sources.detect import parse_spec
from msapr.pipeline.sources.faults import Faults
from msapr.storage import atomic
from msapr.storage.lock import LOCK_NAME
from msapr.storage.remote import is_url, location

# Bumped when the bytes that the same inputs produce change, so old shards are not reused.
PACK_FORMAT = 2  # 2: manifest rows record each image's offset and size
# Samples per shard-size estimate when --shard-bytes is given (encoded first, reused after).
_PROBE = 8
# Tar bytes per sample besides the image: two 512-byte headers, the JSON block, padding.
_SAMPLE_OVERHEAD = 1536
_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")


@dataclass(frozen=True)
class PackOptions:
    """How `pack` stores a dataset (every field is a ``msapr pack`` option)."""

    resize_short: int = 256  # the paper's training resize: shorter side 256; 0 keeps originals
    image_format: ImageFormat = "jpg"
    quality: int = 95  # JPEG/WebP; high because every later crop and jitter starts from it
    shard_samples: int = 500  # shards of tens of MB at 256 px: enough shards per scene to spread
    shard_bytes: int | None = None  # also cap a shard's estimated size (bytes)
    workers: int | None = None  # encode processes; None: every core; 0: in this process
    on_error: OnError = "fail"  # fail: bad sample aborts; skip: left out, in rejects/
    seed: int = 0  # order of samples within a scene

    def __post_init__(self) -> None:
        if self.shard_samples < 1:
            raise MsaprError(f"--shard-samples {self.shard_samples}: use a count >= 1")
        if self.shard_bytes is not None and self.shard_bytes < 1:
            raise MsaprError(f"--shard-bytes {self.shard_bytes}: use a size >= 1")
        check(OnError, self.on_error, "--on-error")
        if self.workers is not None and self.workers < 0:
            raise MsaprError(f"--workers {self.workers}: use 0 (no pool) or more")

    @property
    def spec(self) -> EncodeSpec:
        return EncodeSpec(self.resize_short, self.image_format, self.quality)


@dataclass
class DatasetReport:
    """What packing one dataset did."""

    dataset: str
    format: str
    root: Path
    samples: dict[str, int]  # per split, in the pack
    rejects: int  # left out (--on-error skip), reader's and ours
    # Samples whose label quaternion the reader renormalised, per (scene, split).
    renormalised: dict[tuple[str, str], int]
    shards: int
    reused: int  # shards kept from the pack or from an interrupted run
    encoded: int  # images decoded and encoded in this run
    seconds: float
    scene_ids: dict[str, int]


@dataclass
class PackReport:
    root: Path | str  # the pack: a folder, or the URL it was uploaded to
    datasets: list[DatasetReport] = field(default_factory=list)


Log = Callable[[str], None]
EncodeProgress = Callable[[str, int, int], None]  # (dataset, done, total) images encoded


def pack(
    out: Path | str,
    sources: Iterable[str | SourceResult],
    options: PackOptions | None = None,
    source_options: object | None = None,
    *,
    log: Log | None = None,
    progress: EncodeProgress | None = None,
    stage: Path | None = None,
    storage_options: dict | None = None,
    check_remote: bool = False,
) -> PackReport:
    """Pack each source (a SOURCE spec read with ``source_options``, or records already read)
    into the pack directory ``out``, one dataset after another, each committed when complete.

    ``out`` may be a URL of an object store (``s3://bucket/pack``, written with
    ``storage_options``): the pack is then built in the local folder ``stage`` (default:
    :func:`msapr.manifests.publish.default_stage`) and uploaded, shards first and the
    registry last (:mod:`msapr.manifests.publish`); ``check_remote``: hash the bucket's
    shards first, so that one whose bytes were changed there is uploaded again.

    Rerunning with the same inputs is idempotent; rerunning after a kill finishes the job.
    Raises :class:`MsaprError` on bad input and when another `pack` holds ``out``.
    """
    if is_url(out):
        return _pack_to_url(str(out), sources, options, source_options, log=log,
                            progress=progress, stage=stage, storage_options=storage_options,
                            check_remote=check_remote)
    options = options or PackOptions()
    log = log or (lambda _msg: None)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise MsaprError(f"--out {out}: exists and is not a directory")
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _pack(out, sources, options, source_options, log, progress)
    except atomic.DiskFullError as e:
        raise atomic.DiskFullError(
            f"{e}. The pack {out} is as it was before this dataset: what was finished stays "
            f"staged in {out / STAGING_NAME} and the next `msapr pack` of the same sources "
            "continues from it") from None
    except OSError as e:
        full = atomic.disk_full(e, Path(e.filename or out))
        if full is None:
            raise
        raise full from None
    finally:
        if made:  # a refused or failed first pack leaves no folder, unless shards to keep
            _remove_empty_folders(out)


def _remove_empty_folders(top: Path) -> None:
    """Remove ``top`` and the folders below it that hold no file (deepest first)."""
    for folder, _dirs, _files in sorted(os.walk(top), key=lambda w: -w[0].count(os.sep)):
        with contextlib.suppress(OSError):  # not empty: it keeps what is in it
            os.rmdir(folder)


def _pack(out: Path, sources, options: PackOptions, source_options, log: Log,
          progress: EncodeProgress | None) -> PackReport:
    report = PackReport(out)
    workers = default_workers() if options.workers is None else options.workers
    # The pool before the lock: forked workers must not inherit the lock's file descriptor
    # (a worker outliving a killed pack would hold the lock), nor any thread of this process.
    with WorkerPool(workers) as pool, PackLock(out, log):
        recover(out, log)
        _check_out_dir(out)
        packed: dict[str, str] = {}
        for src in sources:
            if isinstance(src, SourceResult):
                result, how = src, "given"
            else:
                result = load_source(src, source_options)
                forced = getattr(source_options, "format", None) or parse_spec(src)[0]
                how = "forced" if forced else "detected"
            log(
                f"{src if isinstance(src, str) else result.root}: {how} format "
                f"{result.format}, dataset {result.dataset!r}, {len(result.records)} records"
                + (f", {len(result.rejects)} rejected" if result.rejects else "")
            )
            for note in result.notes:
                log(f"{result.dataset}: {note}")
            if result.dataset in packed:
                raise MsaprError(
                    f"{src}: is dataset {result.dataset!r} like {packed[result.dataset]}, "
                    "packed just before it; rename one folder, or pack them one per call "
                    "with --name"
                )
            packed[result.dataset] = str(src if isinstance(src, str) else result.root)
            report.datasets.append(_pack_dataset(out, result, options, pool, log, progress))
    return report


def _pack_to_url(url: str, sources: Iterable[str | SourceResult], options, source_options,
                 *, log: Log | None, progress: EncodeProgress | None, stage: Path | None,
                 storage_options: dict | None, check_remote: bool = False) -> PackReport:
    log = log or (lambda _msg: None)
    remote = location(url, storage_options)
    remote.check_writable()
    stage = Path(stage) if stage is not None else default_stage(remote.url)
    stage.mkdir(parents=True, exist_ok=True)
    log(f"{remote.url}: packing in the staging folder {stage}, then uploading")
    # The staging folder's own lock is taken by the local pack; this one also covers pulling
    # the bucket's tables into it and uploading from it.
    with _publish_lock(stage, log):
        pulled = pull_tables(remote, stage, log, check=check_remote)
        report = pack(stage, sources, options, source_options, log=log, progress=progress)
        publish(stage, remote, pulled, log)
    report.root = remote.url
    return report


def _publish_lock(stage: Path, log: Log) -> PackLock:
    folder = stage.parent / f".{stage.name}.publish"
    folder.mkdir(parents=True, exist_ok=True)
    return PackLock(folder, log)


def _check_out_dir(out: Path) -> None:
    if is_pack(out):
        try:
            meta = pq.read_schema(out / SCENES_FILE).metadata or {}
        except (OSError, ValueError, pa.ArrowException):
            return  # a damaged registry: this pack rebuilds it from the manifests
        found = meta.get(b"msapr.schema_version", b"?").decode()
        if found != SCHEMA_VERSION:
            raise MsaprError(
                f"--out {out}: a pack of schema version {found}, written by another msapr; "
                f"this one writes version {SCHEMA_VERSION} and cannot add to it: pack into a "
                f"new directory (or delete {out} and pack everything again)")
        return
    others = sorted(p.name for p in out.iterdir() if p.name not in (LOCK_NAME, STAGING_NAME))
    if others:
        raise MsaprError(
            f"--out {out}: not empty and not a msapr pack (it holds {', '.join(others[:5])}); "
            "pack into a new or empty directory, or into an existing pack"
        )


def _check_name(name: str, what: str, hint: str) -> None:
    if not _NAME.fullmatch(name or ""):
        raise MsaprError(
            f"{what} name {name!r} cannot name a folder in a pack: use letters, digits, '.', "
            f"'_' or '-', not starting with '.' ({hint})"
        )


def _reject(faults: Faults, record: Record, reason: str) -> list[str]:
    """``[source, reason]`` of a bad sample under ``--on-error skip`` (raises under fail)."""
    got = faults.sample(display(record.path, record.member), reason, record.source,
                        record.scene)
    return [got.source, got.reason]


@dataclass
class _Sample:
    record: Record
    key: str
    scene_id: int


@dataclass
class _Shard:
    rel: str  # final path relative to the pack root
    scene: str
    split: str
    samples: list[_Sample]
    fingerprint: str = ""


@dataclass
class _Done:
    """A finished shard: its manifest rows, rejects and index entry."""

    rows: list[dict]
    rejects: list[list[str]]  # [source, reason]
    sha256: str | None  # None: every sample was rejected, no file
    size: int
    in_place: bool = False  # already in the pack (else in the staging area)


def _pack_dataset(
    root: Path,
    result: SourceResult,
    opts: PackOptions,
    pool: WorkerPool,
    log: Log,
    progress: EncodeProgress | None,
) -> DatasetReport:
    t0 = time.perf_counter()
    dataset = result.dataset
    _check_name(dataset, "dataset", "choose another with --name")
    faults = Faults(dataset, opts.on_error, hint=(
        f"dataset {dataset!r}; nothing of it was committed; fix or remove the file, or pass "
        f"--on-error skip to leave such samples out and list them in rejects/{dataset}.parquet"))
    if result.rejects and opts.on_error == "fail":
        raise MsaprError(
            f"{result.rejects[0].reason} (dataset {dataset!r}: the reader skipped "
            f"{len(result.rejects)} samples, but --on-error is fail)"
        )
    rejects = [[r.source, r.reason] for r in result.rejects]

    registry = _read_registry(root, dataset, log)
    samples, more = _keyed_samples(dataset, result.records, registry, faults)
    rejects += more
    if not samples:
        raise MsaprError(f"{result.root}: dataset {dataset!r} has no usable samples")
    _check_keys_unique_in_pack(root, dataset, samples)
    scene_ids = {s.record.scene: s.scene_id for s in samples}

    spec = opts.spec
    probed: dict[str, Encoded | str] = {}
    plan = _plan(dataset, samples, opts, pool, probed)
    stats = _StatCache()
    for shard in plan:
        shard.fingerprint = _fingerprint(shard, opts, stats)

    staging = Staging(root, dataset)
    if staging.discard_partials():
        log("discarded shards that an interrupted run left unfinished")
    committed = _committed_shards(root, dataset, log)
    before = _previous_source(root, dataset)
    here = str(Path(result.root).resolve())
    if before is not None and before.get("root") != here:
        log(
            f"dataset {dataset!r} in {root} was packed from {before.get('root')}; replacing it "
            f"with {here}"
        )
    done: dict[str, _Done] = {}
    todo: list[_Shard] = []
    for shard in plan:
        got = _reuse_committed(root, shard, committed) or _reuse_staged(staging, shard)
        if got is not None and got.rejects and opts.on_error == "fail":
            got = None  # encode it again, so that its bad sample stops the pack
        if got is None:
            todo.append(shard)
        else:
            done[shard.rel] = got
    if done:
        log(f"{dataset}: keeping {len(done)} of {len(plan)} shards whose inputs did not change")

    encoded = _encode_shards(staging, todo, spec, pool, probed, faults, done, progress)

    rows = {split: [] for split in SPLITS}
    index: dict[str, dict[str, dict]] = {split: {} for split in SPLITS}
    for shard in plan:
        d = done[shard.rel]
        fov = {s.key: s.record.hfov_deg for s in shard.samples}
        for row in d.rows:  # the reader's (or --hfov's) now, also in a kept shard's rows
            row["hfov_deg"] = fov.get(row["key"])
        rows[shard.split] += d.rows
        rejects += d.rejects
        index[shard.split][shard.rel] = {
            "fingerprint": shard.fingerprint,
            "sha256": d.sha256,
            "bytes": d.size,
            "rejects": d.rejects,
        }
    source = {"format": result.format, "root": here}
    if result.capture:
        source["capture"] = result.capture
    outcome = _Outcome(dataset, plan, done, rows, index, rejects, scene_ids, source,
                       result.renormalised)
    _commit(root, staging, outcome, registry, opts)
    return DatasetReport(
        dataset=dataset,
        format=result.format,
        root=Path(result.root),
        samples={split: len(rows[split]) for split in SPLITS},
        rejects=len(rejects),
        renormalised=dict(result.renormalised),
        shards=sum(1 for s in plan if done[s.rel].sha256 is not None),
        reused=len(plan) - len(todo),
        encoded=encoded,
        seconds=time.perf_counter() - t0,
        scene_ids={s: i for s, i in sorted(scene_ids.items())},
    )


def _keyed_samples(
    dataset: str, records: Sequence[Record], registry, faults: Faults
) -> tuple[list[_Sample], list[list[str]]]:
    """Check records, give each its key and scene id; bad ones go through ``faults``."""
    rejects = []
    good: list[Record] = []
    for r in records:
        if r.split not in SPLITS:
            raise MsaprError(f"{r.source}: split {r.split!r} (expected one of {SPLITS})")
        if r.dataset != dataset:
            raise MsaprError(f"{r.source}: record of dataset {r.dataset!r} inside {dataset!r}")
        _check_name(r.scene, "scene", f"from {r.source}")
        reason = stored_pose_fault(r.position, r.orientation)
        if reason:
            rejects.append(_reject(faults, r, reason))
        else:
            good.append(r)
    by_key: dict[str, list[Record]] = defaultdict(list)
    for r in sorted(good, key=lambda r: (r.scene, r.seq, r.frame, r.source)):
        by_key[sample.sample_key(dataset, r.scene, r.seq, r.frame)].append(r)
    keyed: list[tuple[str, Record]] = []
    for key, group in by_key.items():
        first = group[0]
        same = [
            r
            for r in group[1:]
            if (r.scene, r.seq, r.frame) == (first.scene, first.seq, first.frame)
        ]
        for r in same:
            rejects.append(_reject(
                faults, r, f"duplicate frame: {first.source} has the same scene, sequence "
                f"and frame ({r.scene}/{r.seq}/{r.frame})"))
        rest = [first] + [r for r in group[1:] if r not in same]
        if len(rest) == 1:
            keyed.append((key, first))
        else:  # distinct frames whose names sanitise alike: tell them apart by their source
            for r in rest:
                keyed.append((f"{key}-{hashlib.sha256(r.source.encode()).hexdigest()[:8]}", r))
    ids = assign_scene_ids(registry, dataset, {r.scene for _, r in keyed})
    return [_Sample(r, k, ids[r.scene]) for k, r in keyed], rejects


def _manifest_dataset(path: Path) -> str:
    """The dataset of ``manifests/<dataset>-<split>.parquet`` (dataset names may hold '-')."""
    return path.name.removesuffix(".parquet").rsplit("-", 1)[0]


def _readable_manifests(root: Path, log: Log, skip: str | None = None) -> Iterator[pa.Table]:
    """Every manifest of the pack that reads (those of dataset ``skip`` left out); a damaged
    one of another dataset is logged and passed over (repacking that dataset rebuilds it)."""
    for path in manifest_paths(root):
        if _manifest_dataset(path) == skip:
            continue
        try:
            yield read_table(path, MANIFEST_SCHEMA)
        except MsaprError as e:
            log(f"warning: {e}; dataset {_manifest_dataset(path)!r} needs repacking")


def _read_registry(root: Path, dataset: str, log: Log) -> pa.Table | None:
    """The pack's scene registry; a damaged ``scenes.parquet`` is rebuilt from the
    manifests (the scene ids are in their rows), since `pack` owns both and must be able to
    repair what it wrote. A dataset whose manifests are damaged too is left out of the
    rebuilt registry (it gets its ids back, new ones, when it is repacked)."""
    if not is_pack(root):
        return None
    try:
        return read_scenes(root)
    except MsaprError as e:
        log(f"{root / SCENES_FILE} cannot be used ({e}); rebuilding it from the manifests")
    by_dataset: dict[str, list[dict]] = defaultdict(list)
    for table in _readable_manifests(root, log):
        for row in table.to_pylist():
            by_dataset[row["dataset"]].append(row)
    rows: list[dict] = []
    for ds, ds_rows in sorted(by_dataset.items()):
        ids = {r["scene"]: r["scene_id"] for r in ds_rows}
        rows += registry_rows(ds, ids, ds_rows)
    return pa.Table.from_pylist(rows, schema=SCENES_SCHEMA).sort_by("scene_id")


def _check_keys_unique_in_pack(root: Path, dataset: str, samples: list[_Sample]) -> None:
    if not is_pack(root):
        return
    mine = {s.key for s in samples}
    for table in _readable_manifests(root, lambda _msg: None, skip=dataset):
        for key, other in zip(table.column("key").to_pylist(),
                              table.column("dataset").to_pylist(), strict=True):
            if other != dataset and key in mine:
                raise MsaprError(
                    f"sample key {key!r} of dataset {dataset!r} is already used by dataset "
                    f"{other!r} in {root} (their names sanitise alike); pack one under another "
                    "--name"
                )


def _order_key(seed: int, key: str) -> bytes:
    return hashlib.sha256(f"{seed}\0{key}".encode()).digest()


def _plan(
    dataset: str,
    samples: list[_Sample],
    opts: PackOptions,
    pool: WorkerPool,
    probed: dict[str, Encoded | str],
) -> list[_Shard]:
    """Shards per (scene, split): seeded order, ``ceil(n / shard_samples)`` shards (more if
    ``shard_bytes`` needs), counts differing by at most one."""
    groups: dict[tuple[str, str], list[_Sample]] = defaultdict(list)
    for s in samples:
        groups[(s.record.scene, s.record.split)].append(s)
    plan = []
    for (scene, split), group in sorted(groups.items()):
        group.sort(key=lambda s: _order_key(opts.seed, s.key))
        n = len(group)
        k = math.ceil(n / opts.shard_samples)
        if opts.shard_bytes is not None:
            k = max(
                k, math.ceil(n * _estimate_bytes(group, opts.spec, pool, probed) / opts.shard_bytes)
            )
        k = min(k, n)
        start = 0
        for i in range(k):
            size = n // k + (1 if i < n % k else 0)
            plan.append(
                _Shard(
                    shard_rel(dataset, scene, split, i), scene, split, group[start : start + size]
                )
            )
            start += size
    return plan


def _estimate_bytes(
    group: list[_Sample], spec: EncodeSpec, pool: WorkerPool, probed: dict[str, Encoded | str]
) -> float:
    """Mean stored bytes per sample, from the first few samples of the group (kept in
    ``probed``, so they are not encoded twice)."""
    head = group[:_PROBE]
    tasks = [(str(s.record.path), s.record.member, spec) for s in head]
    for s, enc in zip(head, pool.imap(encode_task, tasks, len(tasks)), strict=True):
        probed[s.key] = enc
    sizes = [len(probed[s.key].data) for s in head if isinstance(probed[s.key], Encoded)]
    return (sum(sizes) / len(sizes) if sizes else 0.0) + _SAMPLE_OVERHEAD


class _StatCache:
    """(size, mtime_ns) of source files, once per file (zip archives hold many records)."""

    def __init__(self) -> None:
        self._cache: dict[Path, list[int] | None] = {}

    def __call__(self, path: Path) -> list[int] | None:
        if path not in self._cache:
            try:
                st = os.stat(path)
                self._cache[path] = [st.st_size, st.st_mtime_ns]
            except OSError:
                self._cache[path] = None
        return self._cache[path]


def _fingerprint(shard: _Shard, opts: PackOptions, stat: _StatCache) -> str:
    """A hash of everything that decides a shard's bytes and rows: format version, encoding
    options, and per sample its key, labels, source file and its size/mtime. (The error
    policy only decides whether a shard with rejects may be kept: see ``_reuse``. A sample's
    field of view is in its manifest row only, set from the record whether or not the shard
    is kept.)"""
    h = hashlib.sha256()
    head = [
        PACK_FORMAT,
        opts.resize_short,
        opts.image_format,
        opts.quality,
        shard.rel,
    ]
    h.update(json.dumps(head).encode())
    for s in shard.samples:
        r = s.record
        h.update(
            json.dumps(
                [
                    s.key,
                    s.scene_id,
                    r.dataset,
                    r.scene,
                    r.split,
                    r.seq,
                    [float(v) for v in r.position],
                    [float(v) for v in r.orientation],
                    r.source,
                    str(r.path),
                    r.member,
                    stat(r.path),
                ]
            ).encode()
        )
    return h.hexdigest()


def _committed_shards(root: Path, dataset: str, log: Log) -> dict[str, tuple[dict, list[dict]]]:
    """``{shard: (index entry, manifest rows)}`` for the dataset as it is in the pack now (a
    damaged manifest keeps nothing: its split's shards are encoded again)."""
    out: dict[str, tuple[dict, list[dict]]] = {}
    for split in SPLITS:
        path = root / manifest_rel(dataset, split)
        if not path.is_file():
            continue
        try:
            index = read_shard_index(path)
            table = read_table(path, MANIFEST_SCHEMA)
        except (MsaprError, OSError, pa.ArrowException) as e:
            log(f"{path} cannot be used ({e}); rebuilding it (its shards are encoded again)")
            continue
        rows: dict[str, list[dict]] = defaultdict(list)
        for row in table.to_pylist():
            rows[row["shard"]].append(row)
        for rel, entry in index.items():
            out[rel] = (entry, rows.get(rel, []))
    return out


def _previous_source(root: Path, dataset: str) -> dict | None:
    """``{"format", "root"}`` the dataset was last packed from, if it is in the pack."""
    return read_source(root, dataset)


def _intact(path: Path, sha256: str | None, size: int) -> bool:
    if sha256 is None:
        return size == 0
    try:
        return path.stat().st_size == size and file_sha256(path) == sha256
    except OSError:
        return False


def _reuse_committed(root: Path, shard: _Shard, committed: dict) -> _Done | None:
    if shard.rel not in committed:
        return None
    entry, rows = committed[shard.rel]
    if entry.get("fingerprint") != shard.fingerprint:
        return None
    if not _intact(root / shard.rel, entry["sha256"], entry["bytes"]):
        return None
    return _Done(rows, entry["rejects"], entry["sha256"], entry["bytes"], in_place=True)


def _reuse_staged(staging: Staging, shard: _Shard) -> _Done | None:
    path = staging.shard(shard.scene, Path(shard.rel).name)
    done_path = staging.done_path(path)
    try:
        done = json.loads(done_path.read_text())
    except (OSError, ValueError):
        return None
    if done.get("fingerprint") != shard.fingerprint or not _intact(
        path, done["sha256"], done["bytes"]
    ):
        path.unlink(missing_ok=True)
        done_path.unlink(missing_ok=True)
        return None
    return _Done(done["rows"], done["rejects"], done["sha256"], done["bytes"])


def _encode_shards(
    staging: Staging,
    todo: list[_Shard],
    spec: EncodeSpec,
    pool: WorkerPool,
    probed: dict[str, Encoded | str],
    faults: Faults,
    done: dict[str, _Done],
    progress: EncodeProgress | None,
) -> int:
    """Encode and write the shards in ``todo`` into the staging area, in order; returns the
    number of images encoded."""
    pending = [s.record for shard in todo for s in shard.samples if s.key not in probed]
    tasks = ((str(r.path), r.member, spec) for r in pending)
    results: Iterator[Encoded | str] = pool.imap(encode_task, tasks, len(pending))
    total = sum(len(shard.samples) for shard in todo)
    dataset = faults.dataset
    n = 0
    for shard in todo:
        path = staging.shard(shard.scene, Path(shard.rel).name)
        rows, rejects = [], []
        with ShardWriter(path) as writer:
            for s in shard.samples:
                enc = probed.pop(s.key) if s.key in probed else next(results)
                n += 1
                if progress is not None:
                    progress(dataset, n, total)
                if isinstance(enc, str):
                    rejects.append(_reject(faults, s.record, enc))
                    continue
                r = s.record
                lab = sample.label(dataset=r.dataset, scene=r.scene, scene_id=s.scene_id,
                                   split=r.split, seq=r.seq, position=r.position,
                                   orientation=r.orientation, width=enc.width,
                                   height=enc.height, source=r.source)
                writer.add(s.key, [(spec.image_format, enc.data),
                                   (sample.LABEL_EXT, sample.label_bytes(lab))])
                offset, size = writer.last[spec.image_format]
                rows.append({"key": s.key, "shard": shard.rel, "offset": offset, "size": size,
                             **lab, "hfov_deg": r.hfov_deg, "sha256": enc.sha256})
            if writer.samples:
                sha, size = writer.commit()
            else:
                writer.abort()
                sha, size = None, 0
        d = _Done(rows, rejects, sha, size)
        atomic.write_json(
            staging.done_path(path),
            {
                "fingerprint": shard.fingerprint,
                "sha256": sha,
                "bytes": size,
                "rows": rows,
                "rejects": rejects,
            },
            sort_keys=True,
            compact=True,
        )
        done[shard.rel] = d
    return n


@dataclass
class _Outcome:
    """Everything one dataset's pack produced, ready to be committed."""

    dataset: str
    plan: list[_Shard]
    done: dict[str, _Done]  # per shard
    rows: dict[str, list[dict]]  # manifest rows per split
    index: dict[str, dict[str, dict]]  # shard index per split
    rejects: list[list[str]]  # [source, reason]
    scene_ids: dict[str, int]
    source: dict  # {"format", "root"} (and "capture": a mapped capture's units and scale)
    renormalised: dict[tuple[str, str], int]


def _commit(root: Path, staging: Staging, outcome: _Outcome, registry,
            opts: PackOptions) -> None:
    """Stage the tables, then publish shards, manifests, rejects and registry (last)."""
    dataset, plan, done, rows = outcome.dataset, outcome.plan, outcome.done, outcome.rows
    moves: list[tuple[str, str]] = []
    for shard in plan:
        if not done[shard.rel].in_place and done[shard.rel].sha256 is not None:
            staged = staging.shard(shard.scene, Path(shard.rel).name)
            moves.append((staged.relative_to(root).as_posix(), shard.rel))
    for split in SPLITS:
        rel = manifest_rel(dataset, split)
        meta = {
            SHARD_INDEX_KEY: json.dumps(outcome.index[split], sort_keys=True).encode(),
            SOURCE_KEY: json.dumps(outcome.source, sort_keys=True).encode(),
            RENORMALISED_KEY: json.dumps({s: n for (s, sp), n in sorted(
                outcome.renormalised.items()) if sp == split}, sort_keys=True).encode(),
        }
        write_table(staging.file(rel), rows[split], MANIFEST_SCHEMA, meta)
        moves.append((staging.file(rel).relative_to(root).as_posix(), rel))
    deletes: list[str] = []
    rel = rejects_rel(dataset)
    if opts.on_error == "skip":
        table = [{"dataset": dataset, "source": s, "reason": why}
                 for s, why in sorted(outcome.rejects)]
        write_table(staging.file(rel), table, REJECTS_SCHEMA)
        moves.append((staging.file(rel).relative_to(root).as_posix(), rel))
    else:
        deletes.append(rel)
    all_rows = rows["train"] + rows["test"]
    new_registry = replace_dataset(registry, dataset,
                                   registry_rows(dataset, outcome.scene_ids, all_rows))
    write_table(staging.file(SCENES_FILE), new_registry, SCENES_SCHEMA)
    moves.append((staging.file(SCENES_FILE).relative_to(root).as_posix(), SCENES_FILE))
    keep = {s.rel for s in plan if done[s.rel].sha256 is not None}
    old = root / SHARDS_DIR / dataset
    if old.is_dir():
        for p in sorted(old.rglob("*")):
            rel_p = p.relative_to(root).as_posix()
            if p.is_file() and rel_p not in keep:
                deletes.append(rel_p)
    staging.commit(moves, deletes)
