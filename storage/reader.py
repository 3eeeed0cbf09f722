"""Reading byte ranges of one file, local or remote, the same way: :class:`LocalSource`
(``pread`` on an open file) and :class:`RangeSource` (range requests of up to ``chunk``
bytes, each retried as a whole on a transient error, so a read that breaks resumes at the
range the caller asked for and nothing is delivered twice or lost).

:func:`open_source` picks one for a file whose sha256 and size are known (a pack's shard):
local files are read in place; remote ones through the node's :class:`~msapr.storage.cache.
ShardCache` when there is one (downloaded whole, checked, then read locally), else streamed.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

from msapr.storage.regular import open_regular
from msapr.storage.remote import DEFAULT_RETRY, RemotePath, Retry

CHUNK = 16 << 20  # bytes per range request when streaming without a cache


class ByteSource(Protocol):
    """``read(start, n)``: up to ``n`` bytes at ``start`` (fewer only at the end of the
    file); ``where``: the file's path or URL for messages; ``remote``: whether reads go
    over the network uncached (the caller then checks what it reads against its digests);
    ``size``: the file's size in bytes, None when unknown."""

    where: str
    remote: bool
    size: int | None

    def read(self, start: int, n: int) -> bytes: ...

    def close(self) -> None: ...


class LocalSource:
    """A local file (or an already open descriptor of one), read with ``pread``; a read
    never asks for more than the file holds (a size from a damaged manifest or header
    allocates nothing)."""

    remote = False

    def __init__(self, path: Path | str, fd: int | None = None, where: str | None = None):
        self.where, self._fd = where or str(path), -1  # nothing to close if the open fails
        self._fd = open_regular(path) if fd is None else fd
        self.size = os.fstat(self._fd).st_size

    def read(self, start: int, n: int) -> bytes:
        return os.pread(self._fd, max(0, min(n, self.size - start)), start)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:
        self.close()


class RangeSource:
    """A remote file read forward in ranges of ``chunk`` bytes; reads inside the last range
    fetched cost nothing. ``size``: the file's size when known (from the pack), which also
    lets a server that ignores range requests be handled."""

    remote = True

    def __init__(self, remote: RemotePath, size: int | None = None, *, chunk: int = CHUNK,
                 retry: Retry = DEFAULT_RETRY):
        self.where, self.size = remote.url, size
        self._remote, self._size, self._chunk, self._retry = remote, size, chunk, retry
        self._start, self._buf = 0, b""
        self.requests = 0

    def read(self, start: int, n: int) -> bytes:
        end = start + n
        if self._size is not None:
            end = min(end, self._size)
        if start >= end:
            return b""
        if not (self._start <= start and end <= self._start + len(self._buf)):
            stop = max(end, start + self._chunk)
            if self._size is not None:
                stop = min(stop, self._size)
            self._buf = self._remote.read_range(start, stop, self._size, self._retry)
            self._start = start
            self.requests += 1
        return self._buf[start - self._start:end - self._start]

    def close(self) -> None:
        self._buf = b""


def open_source(loc: Path | RemotePath, *, sha256: str | None, size: int | None,
                cache: object | None = None, retry: Retry = DEFAULT_RETRY) -> ByteSource:
    """A :class:`ByteSource` over the file ``loc``: a local one in place; a remote one
    through ``cache`` (a :class:`~msapr.storage.cache.ShardCache`, which checks ``sha256``
    and ``size`` when it downloads) or, without a cache, streamed."""
    if isinstance(loc, RemotePath):
        if cache is not None and sha256:
            return cache.open(loc, sha256, size, retry)
        return RangeSource(loc, size, retry=retry)
    return LocalSource(loc)
