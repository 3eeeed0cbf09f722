"""Crash safety for `pack`: the pack lock, the per-dataset staging area and the commit journal.

* ``DIR/.lock``: held by the one `pack` writing into DIR (:mod:`msapr.storage.lock`, the
  lock `train` takes on its run folder too); it holds that process's PID for the refusal
  message. The kernel drops the lock when its holder dies, so a lock file left by a killed
  process is simply taken over.
* ``DIR/.staging/<dataset>/``: everything a pack of ``<dataset>`` writes before it is
  complete: shards (``shards/<scene>/<split>-NNNNNN.tar``, each with a ``.done.json``
  sidecar written after the shard is durable), then the new manifests, rejects and registry.
  Readers never look here, so with ``--on-error fail`` nothing of a dataset is visible in DIR
  until it is complete.
* ``DIR/.staging/<dataset>/commit.json``: written atomically once the dataset is fully
  staged; it lists the renames and deletions that publish it. Applying it is idempotent, so
  a commit interrupted at any point is finished by the next `pack` (:func:`recover`).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from msapr.config.errors import MsaprError
from msapr.storage import atomic
from msapr.storage.lock import FolderLock, FolderLockedError

STAGING_NAME = ".staging"
JOURNAL_NAME = "commit.json"


class PackLockedError(FolderLockedError):
    """Another `pack` is writing into the same directory."""


class PackLock(FolderLock):
    """Exclusive right to write into a pack directory, for the life of a ``with`` block
    (:mod:`msapr.storage.lock`)."""

    def __init__(self, root: Path, log: Callable[[str], None] | None = None) -> None:
        root = Path(root)

        def busy(holder: str) -> str:
            return (f"{root}: another `msapr pack` is writing into this directory ({holder}); "
                    "wait for it to finish (two packs into one directory would corrupt its "
                    "registry), or pack into another --out")

        super().__init__(root, busy, error=PackLockedError, log=log)


class Staging:
    """The staging area of one dataset in a pack directory."""

    def __init__(self, root: Path, dataset: str) -> None:
        self.root = Path(root)
        self.dir = self.root / STAGING_NAME / dataset

    def shard(self, scene: str, name: str) -> Path:
        return self.dir / "shards" / scene / name

    @staticmethod
    def done_path(shard: Path) -> Path:
        return shard.with_name(shard.name + ".done.json")

    def file(self, rel: str) -> Path:
        """Where a pack file (a path relative to DIR, e.g. ``manifests/x-train.parquet``)
        is staged."""
        return self.dir / "files" / rel

    def discard_partials(self) -> int:
        """Delete shards that were being written when a previous run died, and shards whose
        completion record is missing; returns how many were deleted."""
        n = 0
        shards = self.dir / "shards"
        if not shards.is_dir():
            return 0
        for p in sorted(shards.rglob("*")):
            if atomic.is_temp(p):
                p.unlink()
                n += 1
            elif p.suffix == ".tar" and not self.done_path(p).exists():
                p.unlink()
                n += 1
        return n

    def commit(self, moves: list[tuple[str, str]], deletes: list[str]) -> None:
        """Publish the staged dataset: write the journal, then apply it.

        ``moves``: ``(staged path, final path)`` pairs, relative to DIR, applied in order
        (shards first, the registry last); ``deletes``: files relative to DIR to remove.
        """
        atomic.write_json(self.dir / JOURNAL_NAME, {"moves": moves, "deletes": deletes},
                          sort_keys=True, compact=True)
        apply_journal(self.root, self.dir)


def apply_journal(root: Path, staging_dir: Path) -> None:
    """Apply (or finish applying) the commit journal in ``staging_dir``, then remove it."""
    journal = json.loads((staging_dir / JOURNAL_NAME).read_text())
    for src, dst in journal["moves"]:
        s, d = root / src, root / dst
        if s.exists():
            d.parent.mkdir(parents=True, exist_ok=True)
            os.replace(s, d)
        elif not d.exists():
            raise MsaprError(
                f"{staging_dir / JOURNAL_NAME}: cannot finish an interrupted commit, "
                f"{src} and {dst} are both missing; delete {staging_dir} and pack again"
            )
    for rel in journal["deletes"]:
        p = root / rel
        p.unlink(missing_ok=True)
        _prune_empty_dirs(p.parent, stop=root)
    shutil.rmtree(staging_dir)
    _prune_empty_dirs(staging_dir.parent, stop=root)


def _prune_empty_dirs(d: Path, stop: Path) -> None:
    while d != stop and d.is_dir() and not any(d.iterdir()):
        d.rmdir()
        d = d.parent


def recover(root: Path, log: Callable[[str], None] | None = None) -> list[str]:
    """Finish every commit that a killed `pack` left half-applied; returns their datasets."""
    done = []
    staging = Path(root) / STAGING_NAME
    if not staging.is_dir():
        return done
    for d in sorted(staging.iterdir()):
        if (d / JOURNAL_NAME).exists():
            if log:
                log(f"finishing the interrupted commit of dataset {d.name!r}")
            apply_journal(Path(root), d)
            done.append(d.name)
    return done


def pending_commits(root: Path) -> list[str]:
    """Datasets whose commit was interrupted (for `inspect` and `verify` to warn about)."""
    staging = Path(root) / STAGING_NAME
    if not staging.is_dir():
        return []
    return sorted(d.name for d in staging.iterdir() if (d / JOURNAL_NAME).exists())
