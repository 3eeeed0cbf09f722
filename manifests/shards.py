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
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Protocol

from msapr.manifests.images import IMAGE_FORMATS, has_signature
from msapr.manifests.sample import LABEL_EXT
from msapr.storage import atomic
from msapr.storage.regular import open_regular_file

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
        self.last: dict[str, tuple[int, int]] = {}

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

    def add(self, key: str, members: Sequence[tuple[str, bytes]]) -> dict[str, tuple[int, int]]:
        """Append one sample: ``members`` are ``(extension, bytes)`` pairs, written in order.
        Returns ``{extension: (offset, size)}``, where each member's bytes lie in the file
        (also kept as :attr:`last`)."""
        if "." in key or "/" in key:
            raise ValueError(f"shard key {key!r} contains '.' or '/'")
        where = self.last = {}
        for ext, data in members:
            self._write(_header(f"{key}.{ext}", len(data)))
            where[ext] = (self.size, len(data))
            self._write(data)
            pad = -len(data) % _BLOCK
            if pad:
                self._write(b"\0" * pad)
        self.samples += 1
        return where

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


class ShardTruncated(ShardReadError):
    """A shard that ends before a sample its manifest places in it does."""


@dataclass(slots=True)
class TarSample:
    """One sample as found in a shard: a run of adjacent members sharing ``key``.

    ``fields`` maps each member's extension (lower case, after the first dot) to its bytes.
    ``repeated``: the key appeared earlier in the file (its members are not adjacent), or one
    extension appears twice in the run; the caller reports it.
    """

    key: str
    fields: dict[str, bytes]
    repeated: bool = False
    offsets: dict[str, int] = field(default_factory=dict)  # extension -> byte offset of data


def iter_samples(src: str | Path | BinaryIO) -> Iterator[TarSample]:
    """The samples of a shard file (or an open binary file), in tar order, not decoded.

    The one reader of shards: the stream and `verify` both use it, so a sample means the
    same thing to both. Only regular members count. A member name whose base has no dot
    gets the extension ``""``; a ``/`` stays in the key (both fail the sample format's key
    check). Raises :class:`ShardReadError` where the archive cannot be read further (the
    samples before it are yielded first); ``FileNotFoundError`` for a missing file.
    """
    own = not hasattr(src, "read")
    f = open_regular_file(src) if own else src
    try:
        key: str | None = None
        fields: dict[str, bytes] = {}
        offsets: dict[str, int] = {}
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
                            yield TarSample(key, fields, repeated, offsets)
                        repeated = base in seen
                        seen.add(base)
                        key, fields, offsets = base, {}, {}
                    if ext in fields:
                        repeated = True
                    fields[ext] = data
                    offsets[ext] = info.offset_data
        except FileNotFoundError:
            raise
        except Exception as e:  # tarfile's errors for a truncated or corrupt archive
            raise ShardReadError(f"not a readable tar file ({type(e).__name__}: {e})") from None
        if key is not None:
            yield TarSample(key, fields, repeated, offsets)
    finally:
        if own:
            f.close()


class _Source(Protocol):
    where: str
    size: int | None

    def read(self, start: int, n: int) -> bytes: ...


_NUL_BLOCK = bytes(_BLOCK)
_REGULAR = (b"0", b"\0", b"7")
_MAX_LABEL = 1 << 20  # a label member larger than this is not read (it is malformed)


def _padded(n: int) -> int:
    return n + (-n % _BLOCK)


def _parse_header(block: bytes, at: int) -> tuple[str, int, bytes]:
    """``(name, size, type)`` of the tar header ``block`` found at byte ``at``."""
    try:
        field = block[124:136]
        size = (int.from_bytes(field[1:], "big") if field[0] & 0x80
                else int(field.replace(b"\0", b" ").strip() or b"0", 8))
    except (ValueError, IndexError):
        raise ShardReadError(f"no tar member header at byte {at}") from None
    name = block[:100].split(b"\0", 1)[0]
    if block[257:263] == b"ustar\0":  # POSIX ustar: leading folders may be in the prefix
        prefix = block[345:500].split(b"\0", 1)[0]
        if prefix:
            name = prefix + b"/" + name
    return name.decode("utf-8", "surrogateescape"), size, block[156:157]


class _Window:
    """Bytes of a source around a position, fetched in as few reads as the layout allows."""

    def __init__(self, src: _Source, start: int, n: int):
        self.src, self.start = src, start
        self.buf = src.read(start, n)

    def get(self, at: int, n: int) -> bytes:
        if at < self.start or at + n > self.start + len(self.buf):
            self.start, self.buf = at, self.src.read(at, max(n, 4 * _BLOCK))
        return self.buf[at - self.start:at - self.start + n]


def _image_header(block: bytes, key: str, offset: int, size: int) -> tuple[str, str]:
    """``(base, ext)`` of the image member header ``block`` (at ``offset - 512``) that must
    name sample ``key``'s image with ``size`` bytes; raises :class:`ShardReadError` when it
    does not, :class:`ShardTruncated` when the file ended before it."""
    start = offset - _BLOCK
    if len(block) < _BLOCK:
        raise ShardTruncated(f"the file ends before sample {key!r} (at byte {start}: "
                             "truncated?)")
    name, found, kind = _parse_header(block, start)
    base, _, ext = name.partition(".")
    # A name longer than the header holds (GNU long names) is cut at 100 bytes.
    cut = len(name) >= 99 and (key + ".").startswith(name[:len(key) + 1])
    if kind not in _REGULAR or found != size or not (base == key or cut):
        raise ShardReadError(
            f"the manifest places sample {key!r} ({size} bytes) at byte {offset}, but the "
            f"tar member there is {name!r} ({found} bytes): the shard and its manifest "
            "disagree")
    return base, ext


def _image_ext(image: bytes, key: str, offset: int, size: int, base: str, ext: str) -> str:
    """The extension of sample ``key``'s image bytes read at ``offset`` (``ext`` from its
    header, or its signature's when the name was cut); raises :class:`ShardTruncated` when
    fewer than ``size`` bytes were there."""
    if len(image) < size:
        raise ShardTruncated(f"the file ends inside sample {key!r} (at byte "
                             f"{offset + len(image)}: truncated?)")
    return ext.lower() if base == key else _sniff(image)


def _first_member_at(src: _Source, key: str, offset: int, size: int) -> int:
    """Where sample ``key``'s image header lies, refused before anything is read when the
    manifest's ``offset`` and ``size`` do not fit in the shard."""
    start = offset - _BLOCK
    if start < 0:
        raise ShardReadError(f"the manifest places sample {key!r} at byte {offset}, before "
                             "any tar member")
    if src.size is not None and offset + size > src.size:
        where = "before" if offset > src.size else "inside"
        raise ShardTruncated(
            f"the file ends {where} sample {key!r} (at byte {src.size}, short of the {size} "
            f"bytes the manifest places at byte {offset}: truncated, or the manifest was "
            "edited?)")
    return start


def read_image_at(src: _Source, key: str, offset: int, size: int) -> TarSample:
    """Only the image of sample ``key`` (``size`` bytes at ``offset``, the manifest's), in one
    read: its tar header is checked as :func:`read_sample_at` checks it, the members after it
    are not read (a stream that has checked them already: ``data.verify``)."""
    start = _first_member_at(src, key, offset, size)
    buf = src.read(start, _BLOCK + size)
    base, ext = _image_header(buf[:_BLOCK], key, offset, size)
    image = buf[_BLOCK:]
    ext = _image_ext(image, key, offset, size, base, ext)
    return TarSample(key, {ext: image}, False, {ext: offset})


def read_sample_at(src: _Source, key: str, offset: int, size: int) -> TarSample:
    """The sample ``key`` whose image member has its ``size`` bytes at ``offset`` of the
    shard ``src`` (the manifest's ``offset``/``size``), without parsing the tar from its
    start: the image, then the members that follow it under the same key (their extensions,
    and the bytes of the label member; other members are never read).

    Raises :class:`ShardReadError` when the bytes there are not that sample: a header that
    names another member or size (the manifest and the shard disagree), or a shard that
    ends before the sample does (truncated).
    """
    start = _first_member_at(src, key, offset, size)
    win = _Window(src, start, _BLOCK + _padded(size) + 4 * _BLOCK)
    base, ext = _image_header(win.get(start, _BLOCK), key, offset, size)
    image = win.get(offset, size)
    ext = _image_ext(image, key, offset, size, base, ext)
    fields, offsets = {ext: image}, {ext: offset}
    repeated = False
    pos = offset + _padded(size)
    long_name: str | None = None
    pax: dict[str, str] = {}
    while True:
        block = win.get(pos, _BLOCK)
        if len(block) < _BLOCK or block == _NUL_BLOCK:
            break  # the end of the archive (a truncated end is `verify`'s to report)
        name, n, kind = _parse_header(block, pos)
        data_at = pos + _BLOCK
        pos = data_at + _padded(n)
        if kind == b"L":  # GNU long name of the next member
            long_name = win.get(data_at, n).split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            continue
        if kind == b"x":  # POSIX extended header of the next member
            pax = _pax_records(win.get(data_at, n))
            continue
        if kind == b"g":
            continue
        name = pax.get("path", long_name or name)
        if "size" in pax:
            n = int(pax["size"])
            pos = data_at + _padded(n)
        long_name, pax = None, {}
        base, _, member_ext = name.partition(".")
        if base != key:
            break  # the next sample
        if kind not in _REGULAR:
            continue
        member_ext = member_ext.lower()
        if member_ext in fields:
            repeated = True
        data = b""
        if member_ext == LABEL_EXT and n <= _MAX_LABEL:
            data = win.get(data_at, n)
            if len(data) < n:
                raise ShardTruncated(f"the file ends inside sample {key!r} (at byte "
                                     f"{data_at + len(data)}: truncated?)")
        fields[member_ext] = data
        offsets[member_ext] = data_at
    return TarSample(key, fields, repeated, offsets)


def _sniff(image: bytes) -> str:
    """The image extension of bytes whose member name was cut (their signature's)."""
    return next((e for e in IMAGE_FORMATS if has_signature(image, e)), "")


def _pax_records(data: bytes) -> dict[str, str]:
    out, i = {}, 0
    while i < len(data):
        sp = data.find(b" ", i)
        if sp < 0:
            break
        try:
            length = int(data[i:sp])
        except ValueError:
            break
        if length <= 0:
            break
        rec = data[sp + 1:i + length - 1].decode("utf-8", "surrogateescape")
        k, _, v = rec.partition("=")
        out[k] = v
        i += length
    return out


def file_sha256(path: Path) -> str:
    """The sha256 (hex) of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open_regular_file(path) as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()
