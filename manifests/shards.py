"""Deterministic webdataset shards: tar files whose bytes depend only on the samples in them.

Every member gets the same metadata (mtime 0, mode 0644, uid/gid 0, no user or group
names) and GNU tar headers (long names without PAX timestamps), so the same samples in the
same order always give the same file, byte for byte. A sample is the adjacent members
``<key>.<ext>`` that share a key; webdataset splits a member name at the first dot of its
base name, so keys never contain one.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tarfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from msapr.storage import atomic

_BLOCK = tarfile.BLOCKSIZE  # 512
_RECORD = tarfile.RECORDSIZE  # 10240: tar files are padded to a whole record


def _header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = 0
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info.tobuf(tarfile.GNU_FORMAT, "utf-8", "strict")


class ShardWriter:
    """Writes one shard to ``path`` through a temporary name (:mod:`msapr.storage.atomic`),
    renamed into place by :meth:`commit` after an fsync, so ``path`` never names a
    half-written shard.

    Also computes the file's sha256 and size while writing (no second read).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._partial = atomic.temp_path(self.path)
        self._file = open(self._partial, "wb")
        self._hash = hashlib.sha256()
        self.size = 0
        self.samples = 0

    def _write(self, data: bytes) -> None:
        try:
            self._file.write(data)
        except OSError as e:
            self._fail(e)
        self._hash.update(data)
        self.size += len(data)

    def _fail(self, e: OSError) -> None:
        """Remove the partial file and raise ``e`` (a full disk as DiskFullError)."""
        self.abort()
        full = atomic.disk_full(e, self.path, intact="no shard was published half-written")
        if full is None:
            raise e
        raise full from None

    def add(self, key: str, members: Sequence[tuple[str, bytes]]) -> None:
        """Append one sample: ``members`` are ``(extension, bytes)`` pairs, written in order."""
        if "." in key or "/" in key:
            raise ValueError(f"shard key {key!r} contains '.' or '/'")
        for ext, data in members:
            self._write(_header(f"{key}.{ext}", len(data)))
            self._write(data)
            pad = -len(data) % _BLOCK
            if pad:
                self._write(b"\0" * pad)
        self.samples += 1

    def commit(self) -> tuple[str, int]:
        """Finish the archive, make it durable, move it into place; returns (sha256, size)."""
        self._write(b"\0" * (2 * _BLOCK))  # end-of-archive marker
        pad = -self.size % _RECORD
        if pad:
            self._write(b"\0" * pad)
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
        except OSError as e:
            self._fail(e)
        atomic.commit(self._partial, self.path)
        return self._hash.hexdigest(), self.size

    def abort(self) -> None:
        # Closing flushes the buffer, which fails again on a full disk: that second error
        # must not hide the first (the caller's), and the partial file must go either way.
        with contextlib.suppress(OSError):
            self._file.close()
        self._partial.unlink(missing_ok=True)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, *exc: object) -> None:
        if exc_type is not None and not self._file.closed:
            self.abort()


class ShardReadError(Exception):
    """A shard that is not a readable tar file (truncated, corrupt)."""


@dataclass
class TarSample:
    """One sample as found in a shard: a run of adjacent members sharing ``key``.

    ``fields`` maps each member's extension (lower case, after the first dot) to its bytes.
    ``repeated``: the key appeared earlier in the file (its members are not adjacent), or one
    extension appears twice in the run; the caller reports it.
    """

    key: str
    fields: dict[str, bytes]
    repeated: bool = False


def iter_samples(src: str | Path | BinaryIO) -> Iterator[TarSample]:
    """The samples of a shard file (or an open binary file), in tar order, not decoded.

    The one reader of shards: the stream and `verify` both use it, so a sample means the
    same thing to both. Only regular members count. A member name whose base has no dot
    gets the extension ``""``; a ``/`` stays in the key (both fail the sample format's key
    check). Raises :class:`ShardReadError` where the archive cannot be read further (the
    samples before it are yielded first); ``FileNotFoundError`` for a missing file.
    """
    own = not hasattr(src, "read")
    f = open(src, "rb") if own else src
    try:
        key: str | None = None
        fields: dict[str, bytes] = {}
        repeated = False
        seen: set[str] = set()
        try:
            with tarfile.open(fileobj=f, mode="r|") as tar:
                for info in tar:
                    if not info.isfile():
                        continue
                    member = tar.extractfile(info)
                    data = member.read() if member is not None else b""
                    base, _, ext = info.name.partition(".")
                    ext = ext.lower()
                    if base != key:
                        if key is not None:
                            yield TarSample(key, fields, repeated)
                        repeated = base in seen
                        seen.add(base)
                        key, fields = base, {}
                    if ext in fields:
                        repeated = True
                    fields[ext] = data
        except FileNotFoundError:
            raise
        except Exception as e:  # tarfile's errors for a truncated or corrupt archive
            raise ShardReadError(f"not a readable tar file ({type(e).__name__}: {e})") from None
        if key is not None:
            yield TarSample(key, fields, repeated)
    finally:
        if own:
            f.close()


def file_sha256(path: Path) -> str:
    """The sha256 (hex) of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()
