"""Atomic outputs: a reader sees the old file or the new one, never half of one.

Every file msapr writes is written to a temporary name beside its final one (hidden:
``.<name>.tmp-<pid>``), flushed and fsync'ed, renamed over the final name, and the folder is
fsync'ed so that the rename itself survives a crash. On any error the temporary file is
removed. A process killed in the middle can leave a temporary file behind (never a final
name): :func:`temp_files` finds them.

* :func:`atomic_open` -- a file object for code that writes into one (Parquet, JSON, tar);
* :func:`replacing` -- a temporary *path* for writers that want a file name (``torch.save``,
  ``torch.export.save``, ONNX, PIL);
* :func:`write_bytes`, :func:`write_text`, :func:`write_json` -- whole contents at once;
* :func:`link` -- make ``dst`` the same file as ``src`` (hard link, else copy);
* :func:`staged_dir` -- a whole folder, built aside and swapped in.

A write that fails for want of room (a full disk, a quota, a file-size limit) raises
:class:`DiskFullError` naming the file and the free space, after the temporary file is
removed; the final name still holds its previous content. :func:`json_safe` makes any value
strict JSON (non-finite floats become ``null``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from msapr.config.errors import MsaprError

TMP_TAG = ".tmp-"
# Errors that mean "no room to write": a full device, a quota, a file-size limit.
NO_ROOM = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


class DiskFullError(MsaprError):
    """A write that failed for want of room; the message names the file and what is intact."""


def _free(folder: Path) -> str:
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return "unknown space"
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB"):
        if free < 1024 or unit == "TiB":
            return f"{free:.0f} {unit}" if unit == "bytes" else f"{free:.1f} {unit}"
        free /= 1024
    return "?"  # pragma: no cover


def disk_full(e: BaseException, path: Path, intact: str | None = None) -> DiskFullError | None:
    """The :class:`DiskFullError` for ``e`` if it is an out-of-room error writing ``path``,
    else None. ``intact`` says what is unharmed (default: the file's previous version)."""
    if not isinstance(e, OSError) or e.errno not in NO_ROOM:
        return None
    path = Path(path)
    intact = intact or (f"{path.name} keeps its previous content" if path.exists()
                        else f"nothing named {path.name} was written")
    return DiskFullError(
        f"cannot write {path}: {e.strerror} (errno {e.errno}; {_free(path.parent)} free in "
        f"{path.parent}); {intact}, nothing already written was lost. Free some space there "
        "(or raise the quota) and run the command again")


def _existing_ancestor(path: Path) -> Path:
    p = path.parent
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_parent(path: Path, option: str) -> None:
    folder = _existing_ancestor(path)
    if not folder.is_dir():
        raise MsaprError(f"{option} {path}: {folder} is a file, not a folder; choose another "
                         "place")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise MsaprError(f"{option} {path}: cannot write into {folder} (permission denied); "
                         "choose another place")


def check_output_file(path: Path, option: str, example: str = "") -> None:
    """Refuse, before any work starts, an output file that cannot be written: an existing
    folder, a path below a file, a folder without write permission. ``option`` names the
    command-line option in the message, ``example`` a file name to suggest."""
    path = Path(path)
    if path.is_dir():
        hint = f" (e.g. {path / example})" if example else ""
        raise MsaprError(f"{option} {path}: is a folder; give a file name inside it{hint}")
    _check_parent(path, option)


def check_output_dir(path: Path, option: str) -> None:
    """Like :func:`check_output_file` for an output folder: ``path`` must be a folder or
    absent (then made later), with a writable place above it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise MsaprError(f"{option} {path}: is a file, not a folder; give a folder (new or "
                         "empty, or one this command wrote before)")
    _check_parent(path, option)


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, infinities) replaced by ``None``, so that it
    is strict JSON (Python's ``json`` would write ``NaN``, which other readers refuse)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def temp_path(path: Path, keep_suffix: bool = False) -> Path:
    """The temporary name this process writes ``path`` under (``keep_suffix``: end it with
    the final name's suffix, for writers that check it, e.g. ``.pt2``)."""
    path = Path(path)
    if keep_suffix:
        return path.with_name(f".{path.stem}{TMP_TAG}{os.getpid()}{path.suffix}")
    return path.with_name(f".{path.name}{TMP_TAG}{os.getpid()}")


def is_temp(path: Path) -> bool:
    """Whether ``path`` is named like a temporary file of this module."""
    name = Path(path).name
    return name.startswith(".") and TMP_TAG in name


def temp_files(folder: Path) -> list[Path]:
    """Temporary files left in ``folder`` (not recursive) by writers that were killed."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if is_temp(p)) if folder.is_dir() else []


def fsync_dir(folder: Path) -> None:
    """Make a rename or a new entry in ``folder`` durable (a no-op where unsupported)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit(tmp: Path, path: Path) -> None:
    """Rename the finished, fsync'ed ``tmp`` over ``path`` and make the rename durable."""
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)


@contextlib.contextmanager
def replacing(path: Path, *, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path to write ``path``'s new content to; on leaving the block without an
    error it is fsync'ed and renamed over ``path``, otherwise removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path, keep_suffix)
    tmp.unlink(missing_ok=True)
    try:
        yield tmp
        _fsync_file(tmp)
        commit(tmp, path)
    except OSError as e:
        full = disk_full(e, path)
        if full is not None:
            raise full from None
        if e.filename != str(tmp):
            raise
        raise OSError(e.errno, e.strerror, str(path)) from None  # the name the user gave
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "wb", encoding: str | None = None) -> Iterator[IO[Any]]:
    """``open(path, mode)`` that takes effect only when the block ends without an error."""
    if "w" not in mode:
        raise ValueError(f"atomic_open writes a new file; mode {mode!r} has no 'w'")
    if "b" not in mode and encoding is None:
        encoding = "utf-8"
    with replacing(path) as tmp, open(tmp, mode, encoding=encoding) as f:
        yield f
        f.flush()


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: Path, obj: Any, *, indent: int | None = None, sort_keys: bool = False,
               compact: bool = False) -> None:
    """``obj`` as strict JSON (NaN and infinities refused); ``compact``: no spaces."""
    seps = (",", ":") if compact else None
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, separators=seps,
                      allow_nan=False)
    write_text(path, text + ("\n" if indent is not None else ""))


def link(src: Path, dst: Path) -> None:
    """Make ``dst`` the same file as ``src`` (a hard link, else a copy), atomically."""
    dst = Path(dst)
    with replacing(dst) as tmp:
        try:
            os.link(src, tmp)
        except OSError:  # file systems without hard links
            shutil.copyfile(src, tmp)


@contextlib.contextmanager
def staged_dir(out: Path, *, replace: bool = False) -> Iterator[Path]:
    """A fresh hidden folder beside ``out`` to build ``out``'s content in; when the block
    ends without an error it takes ``out``'s place (an existing ``out`` is removed only
    after the new one is in place when ``replace``; otherwise ``out`` must be absent or
    empty). On an error the folder is removed and ``out`` stays as it was."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(out)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
        old = None
        if out.exists():
            if replace:
                old = out.with_name(f".{out.name}.old-{os.getpid()}")
                os.replace(out, old)
            else:
                out.rmdir()  # empty (checked by the caller); fails loudly otherwise
        os.replace(tmp, out)
        fsync_dir(out.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
