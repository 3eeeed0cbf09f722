"""`verify`: re-read every shard of a pack and check each sample against its manifest row.

Checked, per pack: manifests and registry readable with their schemas; manifest file names
match their rows; keys valid (``[A-Za-z0-9_-]``) and unique; every row's scene registered
under its ``scene_id``; registry counts equal the manifests'; no interrupted commit; no
shard file on disk that no manifest names. Per shard (in parallel): the file's sha256 and
size against the manifest's shard index; per sample: present, exactly one image and one
JSON member, adjacent, the image first; the image's bytes where the manifest's ``offset``
and ``size`` say; image bytes' sha256; the image decodes at the stored width x height; every
JSON label equal to the manifest row (poses bit for bit); no sample the manifest lacks.

A pack at a URL is checked the same way, each shard downloaded once (with retries); the
check for files no manifest names needs a listing, which ``pipe:`` and most web servers do
not give: the manifests are then those the registry's datasets name, and that check is
reported as skipped (:attr:`VerifyReport.skipped`), not as a problem.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from msapr.config.errors import MsaprError
from msapr.manifests import sample
from msapr.manifests.confine import PackPathError, pack_member
from msapr.manifests.images import ImageFault, decode_image
from msapr.manifests.io import (
    SCENES_FILE,
    SHARDS_DIR,
    NotAPackError,
    is_pack,
    manifest_paths,
    read_table,
    shard_index,
)
from msapr.manifests.schema import MANIFEST_SCHEMA, SCENES_SCHEMA, SPLITS, registry_problems
from msapr.manifests.shards import ShardReadError, iter_samples
from msapr.manifests.staging import pending_commits
from msapr.manifests.workers import WorkerPool, default_workers
from msapr.storage.regular import NotARegularFile, read_regular
from msapr.storage.remote import RemotePath, location


@dataclass(frozen=True)
class Problem:
    """One thing wrong: ``where`` is a file relative to the pack, ``key`` a sample key or ""."""

    where: str
    key: str
    what: str

    def __str__(self) -> str:
        return f"{self.where}: {self.key + ': ' if self.key else ''}{self.what}"


@dataclass
class VerifyReport:
    root: Path
    shards: int = 0
    samples: int = 0  # samples read back from shards and checked
    problems: list[Problem] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # checks the location cannot give

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_pack(
    root: Path | RemotePath | str,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    storage_options: dict | None = None,
) -> VerifyReport:
    """Check the pack at ``root`` (a folder or a URL read with ``storage_options``; see the
    module docstring); never raises for a fault in the pack, only for a location that is not
    a pack at all. ``progress(done, total)`` is called per shard."""
    root = location(root, storage_options)
    # The pool first, while this process has no other threads (its workers are forked).
    with WorkerPool(default_workers() if workers is None else workers) as pool:
        report = VerifyReport(root)
        shards = _check_tables(root, report)
        tasks = [(root / rel, rel, rows, entry) for rel, (rows, entry) in
                 sorted(shards.items())]
        for i, (problems, n) in enumerate(pool.imap(check_shard, tasks, len(tasks))):
            report.problems += problems
            report.samples += n
            report.shards += 1
            if progress is not None:
                progress(i + 1, len(tasks))
    return report


def _check_tables(root: Path | RemotePath, report: VerifyReport
                  ) -> dict[str, tuple[list[dict], dict]]:
    """Table-level checks; returns ``{shard: (manifest rows, shard index entry)}``."""
    bad = report.problems.append
    for dataset in ([] if isinstance(root, RemotePath) else pending_commits(root)):
        bad(Problem(".staging", "", f"the commit of dataset {dataset!r} was interrupted; run "
                    "any `msapr pack` into this directory to finish it"))
    if not is_pack(root):
        raise NotAPackError(f"{root}: not a msapr pack (no {SCENES_FILE}); nothing to verify")
    try:
        registry = read_table(root / SCENES_FILE, SCENES_SCHEMA).to_pylist()
    except MsaprError as e:
        bad(Problem(SCENES_FILE, "", str(e)))
        registry = []
    for what in registry_problems(registry):
        bad(Problem(SCENES_FILE, "", what))
    scenes = {(r["dataset"], r["scene"]): r for r in registry}

    shards: dict[str, tuple[list[dict], dict]] = {}
    counts: Counter = Counter()
    keys: dict[str, str] = {}
    for path in manifest_paths(root):
        rel = path.relative_to(root).as_posix()
        try:
            table = read_table(path, MANIFEST_SCHEMA)
            rows, index = table.to_pylist(), shard_index(table, path)
        except NotAPackError:  # named by the registry, not listed: the counts tell
            continue
        except MsaprError as e:
            bad(Problem(rel, "", str(e)))
            continue
        by_shard = defaultdict(list)
        for row in rows:
            expected = f"{row['dataset']}-{row['split']}.parquet"
            if path.name != expected:
                bad(Problem(rel, row["key"], f"row of {row['dataset']}/{row['split']} in a "
                            f"file that should be named {expected}"))
            if not sample.is_key(row["key"]):
                bad(Problem(rel, row["key"], "key has characters outside [A-Za-z0-9_-]"))
            if row["key"] in keys:
                bad(Problem(rel, row["key"], f"key also in {keys[row['key']]}"))
            keys[row["key"]] = rel
            reg = scenes.get((row["dataset"], row["scene"]))
            if reg is None:
                bad(Problem(rel, row["key"], f"scene {row['dataset']}/{row['scene']} is not in "
                            f"{SCENES_FILE}"))
            elif reg["scene_id"] != row["scene_id"]:
                bad(Problem(rel, row["key"], f"scene_id {row['scene_id']}, {SCENES_FILE} says "
                            f"{reg['scene_id']}"))
            counts[(row["dataset"], row["scene"], row["split"])] += 1
            by_shard[row["shard"]].append(row)
        for shard, shard_rows in by_shard.items():
            try:  # a path out of the pack is never opened
                pack_member(root, shard, manifest=path, key=shard_rows[0]["key"])
            except PackPathError as e:
                bad(Problem(rel, shard_rows[0]["key"], str(e)))
                continue
            if shard in shards:
                bad(Problem(rel, "", f"shard {shard} is also listed by another manifest"))
            shards[shard] = (shard_rows, index.get(shard, {}))
        for shard, entry in index.items():
            if shard not in by_shard and entry.get("sha256"):
                bad(Problem(rel, "", f"shard index lists {shard}, which has no rows"))
    for (dataset, scene), reg in scenes.items():
        for split in SPLITS:
            n = counts[(dataset, scene, split)]
            if reg[f"n_{split}"] != n:
                bad(Problem(SCENES_FILE, "", f"{dataset}/{scene}: n_{split} = "
                            f"{reg[f'n_{split}']}, the manifests hold {n}"))
    on_disk = root / SHARDS_DIR
    if isinstance(on_disk, RemotePath):
        listed = on_disk.files()
        if listed is None:
            report.skipped.append(f"files under {SHARDS_DIR}/ that no manifest lists: "
                                  f"{on_disk} cannot be listed (the shards the manifests "
                                  "name were checked)")
        for p in listed or []:
            rel = p.relative_to(root).as_posix()
            if rel not in shards:
                bad(Problem(rel, "", "file under shards/ that no manifest lists"))
    elif on_disk.is_dir():
        for p in sorted(on_disk.rglob("*")):
            rel = p.relative_to(root).as_posix()
            if p.is_file() and rel not in shards:
                bad(Problem(rel, "", "file under shards/ that no manifest lists"))
    return shards


def check_shard(task: tuple[Path | RemotePath | str, str, list[dict], dict]
                ) -> tuple[list[Problem], int]:
    """Check one shard against its manifest rows; returns (problems, samples read).

    ``task`` is ``(the file's path or URL, path relative to the pack, rows, shard index
    entry)``.
    """
    path, rel, rows, entry = task
    path = location(path)
    problems: list[Problem] = []
    bad = problems.append
    try:
        data = path.read_bytes() if isinstance(path, RemotePath) else read_regular(path)
    except FileNotFoundError:
        return [Problem(rel, "", f"shard file is missing ({len(rows)} samples)")], 0
    except NotARegularFile as e:
        return [Problem(rel, "", f"shard file is {e.what}, not a regular file")], 0
    except MsaprError as e:  # a remote file (after retries)
        return [Problem(rel, "", f"shard file cannot be read ({e})")], 0
    if entry.get("sha256") and hashlib.sha256(data).hexdigest() != entry["sha256"]:
        bad(Problem(rel, "", "file sha256 differs from the manifest's shard index"))
    if entry.get("bytes") is not None and len(data) != entry["bytes"]:
        bad(Problem(rel, "", f"file is {len(data)} bytes, the manifest's shard index says "
                    f"{entry['bytes']}"))
    expected = {r["key"]: r for r in rows}
    seen: set[str] = set()
    n = 0
    try:
        for found in iter_samples(io.BytesIO(data)):
            n += 1
            key = found.key
            if found.repeated:
                bad(Problem(rel, key, "appears twice (its members are not adjacent, or one is "
                            "repeated)"))
            if key in seen:
                continue
            seen.add(key)
            row = expected.get(key)
            if row is None:
                bad(Problem(rel, key, "sample in the shard but not in the manifest"))
                continue
            for what in _check_sample(row, key, found.fields) + _check_place(row, found):
                bad(Problem(rel, key, what))
    except ShardReadError as e:
        bad(Problem(rel, "", str(e)))
    for key in sorted(set(expected) - seen):
        bad(Problem(rel, key, "in the manifest but not in the shard"))
    return problems, n


def _check_place(row: dict, found) -> list[str]:
    """The manifest's offset and size of the image against where its bytes are, and the
    member order readers rely on (the image first, the label after it)."""
    if sample.check_members(found.key, found.fields):
        return []  # reported by _check_sample
    ext = sample.image_ext(found.fields)
    at, size = found.offsets[ext], len(found.fields[ext])
    out = []
    if (row["offset"], row["size"]) != (at, size):
        out.append(f"the manifest places the image at offset {row['offset']}, size "
                   f"{row['size']}; its bytes are at offset {at}, size {size}")
    if found.offsets[sample.LABEL_EXT] < at:
        out.append("the label member comes before the image (readers expect the image first)")
    return out


def _check_sample(row: dict, key: str, fields: dict[str, bytes]) -> list[str]:
    why = sample.check_members(key, fields)
    if why:
        return [why]
    out = []
    ext = sample.image_ext(fields)
    img = fields[ext]
    if hashlib.sha256(img).hexdigest() != row["sha256"]:
        out.append("image sha256 differs from the manifest")
    try:
        h, w = decode_image(img, ext).shape[:2]
        if (w, h) != (row["width"], row["height"]):
            out.append(f"image is {w}x{h}, the manifest says {row['width']}x{row['height']}")
    except ImageFault as e:
        out.append(f"image does not decode ({e})")
    try:
        label = json.loads(fields[sample.LABEL_EXT])
    except (ValueError, UnicodeDecodeError) as e:
        return [*out, f"JSON member does not parse ({e})"]
    if not isinstance(label, dict):
        return [*out, "JSON member is not an object"]
    for name in sample.LABEL_FIELDS:
        if name not in label:
            out.append(f"JSON lacks {name!r}")
        elif label[name] != row[name]:
            out.append(f"JSON {name} = {label[name]!r}, the manifest says {row[name]!r}")
    return out
