"""Reading the official downloads as they ship: zip archives, and zips inside zips.

7Scenes ships one zip per scene (``chess.zip``) holding one zip per sequence
(``chess/seq-01.zip``); Cambridge Landmarks ships one zip per scene. Records of such a
dataset point into the archive: :attr:`Record.path` is the zip on disk and
:attr:`Record.member` the entry; an entry of a zip inside that zip is written
``"chess/seq-01.zip!/seq-01/frame-000000.color.png"`` (``!/`` separates the levels, as in
jar URLs).

How a nested zip is opened:

* stored (not compressed) inside the outer zip: its bytes are one contiguous range of the
  outer file, so it is opened in place through a window onto that range: no copy;
* compressed: reading it in place would mean re-inflating from its start for every
  backwards seek, so it is extracted once into ``<outer>.msapr-cache/`` next to the
  outer zip (written to a temporary name, then renamed; reused while the outer zip's size
  and mtime and the entry's CRC are unchanged).

Open archives are kept in a small per-process cache, so reading records one by one (as the
packer's workers do) never re-parses a central directory; a forked worker opens its own.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import threading
import zipfile
from collections import OrderedDict
from pathlib import Path

from msapr.pipeline.sources.errors import SourceError
from msapr.storage import atomic

SEP = "!/"
CACHE_SUFFIX = ".msapr-cache"
_MAX_OPEN = 32

_lock = threading.Lock()
_open: OrderedDict[tuple[str, str | None], zipfile.ZipFile] = OrderedDict()
_pid = os.getpid()


class _Window(io.RawIOBase):
    """A read-only, seekable view of the byte range ``[start, start + size)`` of a file."""

    def __init__(self, path: Path, start: int, size: int):
        super().__init__()
        self._f = open(path, "rb")  # own handle: windows never share a file offset
        self._start, self._size, self._pos = start, size, 0
        self._io_lock = threading.Lock()

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def readinto(self, buffer) -> int:
        n = max(0, min(len(buffer), self._size - self._pos))
        with self._io_lock:
            self._f.seek(self._start + self._pos)
            got = self._f.readinto(memoryview(buffer)[:n])
        self._pos += got
        return got

    def close(self) -> None:
        self._f.close()
        super().close()


def split_member(member: str) -> tuple[str | None, str]:
    """``"a.zip!/b/c.png"`` -> ``("a.zip", "b/c.png")``; a plain entry -> ``(None, entry)``."""
    if SEP in member:
        nested, entry = member.split(SEP, 1)
        return nested, entry
    return None, member


def display(path: Path, member: str | None = None) -> str:
    """How messages name a file inside an archive: ``/d/chess.zip!/chess/seq-01.zip!/...``."""
    return str(path) if member is None else f"{path}{SEP}{member}"


def _open_zip_file(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise SourceError(f"{path}: cannot open as a zip archive ({e}); download it again") from e


def _data_offset(path: Path, info: zipfile.ZipInfo) -> int:
    # The local header's name and extra lengths may differ from the central directory's.
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        header = f.read(30)
    if len(header) < 30 or header[:4] != b"PK\x03\x04":
        raise SourceError(f"{display(path, info.filename)}: damaged zip entry header")
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return info.header_offset + 30 + name_len + extra_len


def _extract_nested(outer: zipfile.ZipFile, path: Path, info: zipfile.ZipInfo) -> Path:
    cache = path.parent / (path.name + CACHE_SUFFIX)
    target = cache / info.filename
    stamp_path = target.with_name(target.name + ".stamp")
    st = path.stat()
    stamp = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "crc": info.CRC}
    try:
        if json.loads(stamp_path.read_text()) == stamp and target.stat().st_size == info.file_size:
            return target
    except (OSError, ValueError):
        pass
    try:
        with outer.open(info) as src, atomic.atomic_open(target) as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
        atomic.write_json(stamp_path, stamp)
    except OSError as e:
        raise SourceError(
            f"{display(path, info.filename)}: this compressed zip inside a zip must be "
            f"extracted to {cache}, which failed ({e}); make room there or unpack the "
            "archives first (see docs/sources.md)"
        ) from e
    return target


def _open_nested(path: Path, nested: str) -> zipfile.ZipFile:
    outer = open_zip(path)
    try:
        info = outer.getinfo(nested)
    except KeyError:
        raise SourceError(f"{display(path, nested)}: no such entry in the archive") from None
    try:
        if info.compress_type == zipfile.ZIP_STORED:
            return zipfile.ZipFile(_Window(path, _data_offset(path, info), info.file_size))
        return zipfile.ZipFile(_extract_nested(outer, path, info))
    except zipfile.BadZipFile as e:
        raise SourceError(f"{display(path, nested)}: not a readable zip archive ({e})") from e


def open_zip(path: Path, nested: str | None = None) -> zipfile.ZipFile:
    """The (cached, per-process) open archive ``path``, or the zip entry ``nested`` inside it."""
    global _pid
    key = (str(path), nested)
    with _lock:
        if os.getpid() != _pid:  # forked: the parent's handles share its file offsets
            _open.clear()
            _pid = os.getpid()
        z = _open.get(key)
        if z is not None:
            _open.move_to_end(key)
            return z
    z = _open_zip_file(path) if nested is None else _open_nested(path, nested)
    with _lock:
        _open[key] = z
        while len(_open) > _MAX_OPEN:
            # Dropped, not closed: another thread may still be reading from it.
            _open.popitem(last=False)
    return z


def read_member(path: Path, member: str) -> bytes:
    """The bytes of ``member`` (possibly ``"inner.zip!/entry"``) of the zip ``path``."""
    nested, entry = split_member(member)
    z = open_zip(path, nested)
    try:
        return z.read(entry)
    except KeyError:
        raise SourceError(f"{display(path, member)}: no such entry in the archive") from None
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise SourceError(f"{display(path, member)}: cannot read ({e})") from e
