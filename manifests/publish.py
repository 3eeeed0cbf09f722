"""A pack in object storage (``msapr pack ... --out s3://bucket/pack``): built in a local
staging folder, then uploaded.

1. :func:`pull_tables`: the staging folder's registry, manifests and rejects become the
   bucket's (a pack there keeps its scene ids, and its shards' index tells what is already
   uploaded); shards are not downloaded. The staging folder mirrors one URL (by default one
   folder per URL: :func:`default_stage`).
2. `pack` runs on the staging folder as on any local pack (fingerprints decide which
   shards are encoded again; the staging folder keeps shards between runs).
3. :func:`publish`: shards first, each one missing from the bucket or changed (by its
   sha256 in the shard index), or whose object no longer matches the index (its listed
   size; with ``--check-remote`` also its bytes, hashed: a tampered object), then rejects
   and manifests that differ, the registry last, then the deletion of objects the new
   pack no longer names. A reader that opens the pack before the registry is replaced
   sees the old pack, and a dataset added next to others becomes visible at once, with
   the registry. (Object stores have no multi-object
   commit: a dataset *replaced* in place while jobs read it can show them a changed shard
   before its new manifest; pack to a new prefix for that.)

Rerunning uploads only what is missing or changed. Two packs into one URL at once are not
detected across machines (one machine: the staging folder's lock).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from msapr.config.errors import MsaprError
from msapr.manifests.confine import pack_member
from msapr.manifests.io import (
    MANIFESTS_DIR,
    REJECTS_DIR,
    SCENES_FILE,
    SHARDS_DIR,
    is_pack,
    manifest_paths,
    read_shard_index,
)
from msapr.storage import atomic
from msapr.storage.remote import RemotePath

Log = Callable[[str], None]


def default_stage(url: str) -> Path:
    """Where ``pack --out URL`` stages by default: ``$XDG_CACHE_HOME/msapr/stage/<hash>``
    (``~/.cache`` without it), one folder per URL, kept so that a rerun reuses its shards."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "msapr" / "stage" / hashlib.blake2b(url.encode(), digest_size=8).hexdigest()


@dataclass
class Pulled:
    """What the bucket held before packing: its tables' bytes and its shard index."""

    tables: dict[str, bytes]  # path relative to the pack -> bytes
    shards: dict[str, str]  # shard -> sha256, as the bucket's manifests record them


def _tables(root: Path) -> list[str]:
    """The registry, manifest and rejects files of a local pack, relative to it."""
    out = [SCENES_FILE] if (root / SCENES_FILE).is_file() else []
    for sub in (MANIFESTS_DIR, REJECTS_DIR):
        d = root / sub
        if d.is_dir():
            out += sorted(p.relative_to(root).as_posix() for p in d.glob("*.parquet"))
    return out


def pull_tables(remote: RemotePath, stage: Path, log: Log, check: bool = False) -> Pulled:
    """Make the staging folder's tables those of the pack at ``remote`` (none if there is
    no pack there yet; a location that holds something else is refused). A shard counts as
    uploaded when its object's listed size is the shard index's and, with ``check``
    (``--check-remote``), when its bytes hash to the index's sha256 too."""
    files = remote.sizes()
    if files is None:
        raise MsaprError(f"--out {remote}: cannot list it; pack into an object store "
                         "(s3://, gs://, az://) or a local folder")
    rels = {f.relative_to(remote).as_posix(): size for f, size in files.items()}
    if SCENES_FILE not in rels:
        # No pack yet, or the first upload of one was interrupted before its registry
        # (then the staging folder still holds that pack, and is uploaded again).
        other = sorted(r for r in rels if r.split("/")[0] not in (SHARDS_DIR, MANIFESTS_DIR,
                                                                  REJECTS_DIR))
        if other:
            raise MsaprError(f"--out {remote}: not empty and not a msapr pack (it holds "
                             f"{', '.join(other[:5])}); pack into a new prefix, or into an "
                             "existing pack")
        return Pulled({}, {})
    wanted = sorted(r for r in rels if r == SCENES_FILE or (
        r.endswith(".parquet") and r.split("/")[0] in (MANIFESTS_DIR, REJECTS_DIR)
        and r.count("/") == 1))
    tables = {rel: (remote / rel).read_bytes() for rel in wanted}
    for rel in _tables(stage):
        if rel not in tables:
            (stage / rel).unlink()
    changed = 0
    for rel, data in tables.items():
        p = stage / rel
        if not p.is_file() or p.read_bytes() != data:
            atomic.write_bytes(p, data)
            changed += 1
    if changed:
        log(f"{remote}: staged its registry and manifests ({changed} files) in {stage}")
    index = _bucket_index(stage, [r for r in wanted if r.startswith(MANIFESTS_DIR + "/")],
                          log)
    return Pulled(tables, _uploaded(remote, index, rels, check, log))


def _bucket_index(stage: Path, manifests: list[str], log: Log) -> dict[str, dict]:
    """The shard index of the bucket's manifests (staged); one that is damaged names no
    shard, so its shards are uploaded again."""
    out: dict[str, dict] = {}
    for rel in manifests:
        try:
            out.update(read_shard_index(stage / rel))
        except MsaprError as e:
            log(f"warning: {e}; its shards are uploaded again")
    return out


def _uploaded(remote: RemotePath, index: dict[str, dict], listed: dict[str, int | None],
              check: bool, log: Log) -> dict[str, str]:
    """``{shard: sha256}`` of the shards the bucket holds as its index records them: the
    listed size (where the store gives one) and, with ``check``, the bytes' sha256."""
    out: dict[str, str] = {}
    for shard, entry in sorted(index.items()):
        sha = entry.get("sha256")
        if not sha or shard not in listed:
            continue
        size, recorded = listed[shard], entry.get("bytes")
        if size is not None and recorded is not None and size != recorded:
            log(f"{remote / shard}: {size} bytes, its shard index says {recorded}; "
                "uploading it again")
            continue
        if check and hashlib.sha256((remote / shard).read_bytes()).hexdigest() != sha:
            log(f"{remote / shard}: its sha256 is not its shard index's; uploading it again")
            continue
        out[shard] = sha
    return out


@dataclass
class Published:
    uploaded: int = 0  # files uploaded (shards and tables)
    bytes: int = 0
    kept: int = 0  # shards already in the bucket, unchanged
    deleted: int = 0


def publish(stage: Path, remote: RemotePath, before: Pulled, log: Log) -> Published:
    """Upload the local pack ``stage`` to ``remote`` (see the module docstring)."""
    if not is_pack(stage):
        raise MsaprError(f"{stage}: no pack to upload")
    out = Published()
    wanted: dict[str, str] = {}  # shard -> sha256
    for path in manifest_paths(stage):
        for shard, entry in read_shard_index(path).items():
            if entry.get("sha256"):
                wanted[shard] = entry["sha256"]
    for shard, sha in sorted(wanted.items()):
        if before.shards.get(shard) == sha:
            out.kept += 1
            continue
        local = pack_member(stage, shard, manifest=stage)
        if not local.is_file():
            raise MsaprError(
                f"{stage}: shard {shard} is neither staged here nor in {remote} with the same "
                "sha256; pack its dataset again")
        (remote / shard).put_file(local)
        out.uploaded += 1
        out.bytes += local.stat().st_size
    tables = _tables(stage)
    for rel in sorted(tables, key=lambda r: r == SCENES_FILE):  # the registry last
        data = (stage / rel).read_bytes()
        if before.tables.get(rel) != data:
            (remote / rel).put_file(stage / rel)
            out.uploaded += 1
            out.bytes += len(data)
    for rel in sorted(set(before.tables) - set(tables)):
        (remote / rel).delete()
        out.deleted += 1
    for f in (remote / SHARDS_DIR).files() or []:
        rel = f.relative_to(remote).as_posix()
        if rel not in wanted:
            f.delete()
            out.deleted += 1
    log(f"{remote}: uploaded {out.uploaded} files ({out.bytes / 1e6:.1f} MB), kept "
        f"{out.kept} unchanged shards, deleted {out.deleted} objects")
    return out
