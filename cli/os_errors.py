"""A file-system error that reaches the command line (a folder that cannot be written, a path
below a file, a read-only file system) as one ``error:`` line naming the path and what to do,
instead of a traceback: :func:`os_error_line`, called by :func:`msapr.cli.app.main`."""

from __future__ import annotations

import errno

# What to do about each errno, after the system's own words.
_HINTS = {
    errno.EACCES: "make it writable, or choose another place",
    errno.EPERM: "it may be immutable or protected; choose another place",
    errno.EROFS: "choose a place on a writable file system",
    errno.ENOTDIR: "a part of this path is a file, not a folder; choose another place",
    errno.EEXIST: "a file is in the way of a folder of this name; choose another place",
    errno.EISDIR: "it is a folder where a file is needed; give a file name",
}


def os_error_line(e: OSError) -> str | None:
    """The message for ``e`` if it names a path and is one of the errors above, else None
    (anything else is a bug and keeps its traceback)."""
    hint = _HINTS.get(e.errno)
    if hint is None or not e.filename:
        return None
    return f"{e.filename}: {e.strerror}; {hint}"
