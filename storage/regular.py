"""Local files opened for reading only when they are regular files: a FIFO, a device, a
socket or a folder named where a file's bytes are wanted (an image, a shard) is refused
with a message naming what it is, never opened in a way that blocks or reads without end.

The file is opened without blocking and checked on its descriptor, so a path swapped for a
FIFO between a look and the open cannot block either.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

from msapr.config.errors import MsaprError

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


class NotARegularFile(MsaprError):
    """A path that names something other than a regular file (``what`` says which)."""

    def __init__(self, path: str | os.PathLike, what: str):
        super().__init__(f"{path}: {what}, not a regular file")
        self.what = what


def _kind(mode: int) -> str | None:
    """What a file of ``mode`` is when it is not a regular file, else None."""
    if stat.S_ISREG(mode):
        return None
    return next((name for test, name in _KINDS if test(mode)), "a special file")


def open_regular(path: str | os.PathLike) -> int:
    """A read-only descriptor of the regular file ``path`` (links followed), or a
    :class:`NotARegularFile`; ``FileNotFoundError`` and other ``OSError`` as ``os.open``."""
    what = _kind(os.stat(path).st_mode)  # a socket cannot be opened at all: named first
    if what is None:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        try:
            what = _kind(os.fstat(fd).st_mode)
            if what is None:
                os.set_blocking(fd, True)
                return fd
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    raise NotARegularFile(path, what)


def open_regular_file(path: str | os.PathLike) -> BinaryIO:
    """:func:`open_regular` as a binary file object (closing it closes the descriptor)."""
    return open(open_regular(path), "rb", closefd=True)


def read_regular(path: str | os.PathLike) -> bytes:
    """The bytes of the regular file ``path`` (:func:`open_regular`'s errors)."""
    with open_regular_file(Path(path)) as f:
        return f.read()
