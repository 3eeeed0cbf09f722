"""The node-local shard cache (``data.cache_dir``): remote shards downloaded once, checked,
then read from local disk by every loader worker and every rank of the node.

Layout: ``CACHE/shards/<sha256>.tar`` (a file is named by the sha256 the pack records for
it, so a changed object can never be served from a stale copy, and packs that share a shard
share its copy), ``CACHE/locks/<sha256>.lock``, ``CACHE/.evict.lock``.

* A download happens under an exclusive ``flock`` on the shard's lock file: one process
  writes, the others wait and then read the finished file. It goes to a temporary name
  (:mod:`msapr.storage.atomic`), in ranges retried on transient errors (a cut connection
  resumes at the byte where it broke), hashed while written; only a file whose size and
  sha256 are the pack's is fsync'ed and renamed into place, so no partial or wrong file is
  ever read. A mismatch is a :class:`~msapr.storage.remote.StorageError` naming the URL.
* A hit touches the file (its mtime is the last use) and makes no request; a cached file
  whose size is not the pack's (truncated or damaged on local disk) is dropped and fetched
  again. When a sample of a cached file reads as malformed, :meth:`ShardCache.repair`
  hashes the file: one that is not the pack's is fetched again, once, and the reader goes
  on; one that is, is the pack's own fault. A copy that cannot be replaced, and a cache folder
  that cannot be used (a file in its place, no permission), is a :class:`CacheError` naming
  the cache (never a skipped sample); a remote object whose bytes are wrong one naming the
  URL.
* After each download, files are evicted least recently used first until the cache holds at
  most ``max_bytes`` (``data.cache_max_gb``; 0: no limit), never the file just fetched. An
  evicted file that another process has open stays readable to it (POSIX); one that
  vanishes between the check and the open is simply fetched again.

Put the cache on node-local disk: ``flock`` is not reliable on every network file system.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import time
from pathlib import Path

from msapr.storage import atomic
from msapr.storage.reader import LocalSource
from msapr.storage.remote import DEFAULT_RETRY, RemotePath, Retry, StorageError

DOWNLOAD_CHUNK = 8 << 20
STALE_TEMP_S = 3600.0


class CacheError(StorageError):
    """The cache folder cannot be used (not the remote's fault: never a skipped sample)."""


class ShardCache:
    """Shards of remote packs on local disk, checked against their sha256 (plain data:
    loader workers get a copy and share the folder)."""

    def __init__(self, root: Path | str, max_bytes: int = 0):
        self.root = Path(root)
        self.max_bytes = int(max_bytes)

    def __reduce__(self):
        return (ShardCache, (self.root, self.max_bytes))

    def path(self, sha256: str) -> Path:
        return self.root / "shards" / f"{sha256}.tar"

    def open(self, remote: RemotePath, sha256: str, size: int | None,
             retry: Retry = DEFAULT_RETRY) -> LocalSource:
        """A source over the cached copy of ``remote``, downloading it first if needed."""
        with self._usable(remote):
            return self._open(remote, sha256, size, retry)

    @contextlib.contextmanager
    def _usable(self, remote: RemotePath):
        """The cache folder's own faults (a file in its place, no permission, a read-only
        disk) as a :class:`CacheError`: the remote is fine, so no sample is skipped for it."""
        try:
            yield
        except OSError as e:
            raise CacheError(
                f"data.cache_dir {self.root}: cannot keep {remote.url} there "
                f"({e.filename or self.root}: {e.strerror}); set data.cache_dir to a writable "
                "folder on local disk") from None

    def _open(self, remote: RemotePath, sha256: str, size: int | None,
              retry: Retry) -> LocalSource:
        final = self.path(sha256)
        for _ in range(3):
            src = self._open_existing(final, remote, size)
            if src is not None:
                return src
            with self._locked(self.root / "locks" / f"{sha256}.lock"):
                src = self._open_existing(final, remote, size)
                if src is not None:
                    return src
                self._download(remote, sha256, size, final, retry)
                src = self._open_existing(final, remote, size)
            self._evict(keep=final)
            if src is not None:
                return src
        raise StorageError(f"{remote.url}: its cached copy {final} keeps disappearing; is "
                           "another job evicting the same data.cache_dir with a smaller cap?")

    def repair(self, remote: RemotePath, sha256: str, size: int | None,
               retry: Retry = DEFAULT_RETRY) -> LocalSource | None:
        """After a sample of the cached copy read as malformed: a source over a fresh copy
        if the cached one's sha256 is not ``sha256`` (damaged on local disk), else None
        (the copy is the pack's: the shard itself is malformed). A remote object that is
        wrong itself is a :class:`StorageError` naming its URL, as on a first download."""
        final = self.path(sha256)
        with self._usable(remote), self._locked(self.root / "locks" / f"{sha256}.lock"):
            if _sha256_of(final) == sha256:
                return None
            self._drop(final, remote)
            self._download(remote, sha256, size, final, retry)
        return self.open(remote, sha256, size, retry)

    def _drop(self, final: Path, remote: RemotePath) -> None:
        """Remove a damaged cached copy; one that cannot be removed is the cache's fault."""
        try:
            final.unlink(missing_ok=True)
        except OSError as e:
            raise CacheError(
                f"{remote.url}: its cached copy {final} is damaged and cannot be replaced "
                f"({e.strerror}); remove it, or set data.cache_dir to another folder") from None

    def _open_existing(self, final: Path, remote: RemotePath,
                       size: int | None = None) -> LocalSource | None:
        """The cached copy, or None when there is none or its size is not ``size`` (a
        truncated or damaged copy: it is dropped and fetched again)."""
        try:
            fd = os.open(final, os.O_RDONLY)
        except FileNotFoundError:
            return None
        if size is not None and os.fstat(fd).st_size != size:
            os.close(fd)
            self._drop(final, remote)
            return None
        with contextlib.suppress(OSError):
            now = time.time_ns()  # the clock's resolution, not the file system's coarser one
            os.utime(fd, ns=(now, now))  # last use, for the LRU order
        return LocalSource(final, fd, where=f"{remote.url} (cached as {final})")

    @contextlib.contextmanager
    def _locked(self, lock: Path):
        lock.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    def _download(self, remote: RemotePath, sha256: str, size: int | None, final: Path,
                  retry: Retry) -> None:
        final.parent.mkdir(parents=True, exist_ok=True)
        if size is None:
            size = remote.size(retry)
        h = hashlib.sha256()
        got = 0
        with atomic.replacing(final) as tmp, open(tmp, "wb") as f:
            while got < size:
                data = remote.read_range(got, min(size, got + DOWNLOAD_CHUNK), size, retry)
                f.write(data)
                h.update(data)
                got += len(data)
            f.flush()
            if h.hexdigest() != sha256:
                raise StorageError(
                    f"{remote.url}: its sha256 is {h.hexdigest()}, the pack's shard index "
                    f"says {sha256}: the object was changed or corrupted after packing; "
                    "upload it again with `msapr pack SOURCE --out URL --check-remote` "
                    "(which hashes what the bucket holds), or check it with "
                    "`msapr verify URL`")

    def _evict(self, keep: Path) -> None:
        """Drop the least recently used files beyond ``max_bytes``, and temporary files that
        a killed download left (older than an hour)."""
        with self._locked(self.root / ".evict.lock"):
            files = []
            now = time.time()
            for entry in os.scandir(self.root / "shards"):
                with contextlib.suppress(FileNotFoundError):
                    st = entry.stat()
                    if atomic.is_temp(Path(entry.path)):
                        if now - st.st_mtime > STALE_TEMP_S:
                            os.unlink(entry.path)
                    elif entry.name.endswith(".tar"):
                        files.append((st.st_mtime_ns, st.st_size, Path(entry.path)))
            if self.max_bytes <= 0:
                return
            total = sum(s for _, s, _ in files)
            for _, s, p in sorted(files):
                if total <= self.max_bytes:
                    break
                if p == keep:
                    continue
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                total -= s


def _sha256_of(path: Path) -> str | None:
    """The sha256 of a file, None when it is missing."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(DOWNLOAD_CHUNK), b""):
                h.update(block)
    except FileNotFoundError:
        return None
    return h.hexdigest()
