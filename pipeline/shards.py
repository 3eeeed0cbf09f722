"""Deterministic webdataset shards: tar files whose bytes depend only on the samples in them.

Every member gets the same metadata (mtime 0, mode 0644, uid/gid 0, no user or group
names) and GNU tar headers (long names without PAX timestamps), so the same samples in the
same order always give the same file, byte for byte. A sample is the adjacent members
``<key>.<ext>`` that share a key; webdataset splits a member name at the first dot of its
base name, so keys never contain one.
"""

from __future__ import annotations

import hashlib
import os
import tarfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import BinaryIO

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
    """Writes one shard to ``path`` through ``path.partial``, renamed into place by
    :meth:`commit` after an fsync, so ``path`` never names a half-written shard.

    Also computes the file's sha256 and size while writing (no second read).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._file = open(self._partial, "wb")
        self._hash = hashlib.sha256()
        self.size = 0
        self.samples = 0

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self._hash.update(data)
        self.size += len(data)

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
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._partial, self.path)
        return self._hash.hexdigest(), self.size

    def abort(self) -> None:
        self._file.close()
        self._partial.unlink(missing_ok=True)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, *exc: object) -> None:
        if exc_type is not None and not self._file.closed:
            self.abort()


class ShardReadError(Exception):
    """A shard that is not a readable tar file."""


def read_shard(src: Path | BinaryIO) -> Iterator[tuple[str, dict[str, bytes]]]:
    """Yield ``(key, {extension: bytes})`` for each run of adjacent members sharing a key,
    from a shard file or an open binary file.

    A key that reappears later in the file, or a member repeated within a sample, starts a
    new sample with the same key (the caller reports it), as webdataset would see it.
    """
    try:
        is_file = hasattr(src, "read")
        opened = tarfile.open(fileobj=src, mode="r:") if is_file else tarfile.open(src, "r:")
        with opened as tar:
            key, members = None, {}
            for info in tar:
                if not info.isfile():
                    continue
                base = info.name.rsplit("/", 1)[-1]
                k, _, ext = base.partition(".")
                if members and (k != key or ext in members):  # a repeated member: new sample
                    yield key, members
                    members = {}
                key = k
                f = tar.extractfile(info)
                members[ext] = f.read() if f is not None else b""
            if members:
                yield key, members
    except (tarfile.TarError, OSError, EOFError) as e:
        raise ShardReadError(f"not a readable tar file ({e})") from None


def file_sha256(path: Path) -> str:
    """The sha256 (hex) of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()
