"""Exclusive use of a folder by one process: the lock of `pack` (``DIR/.lock``) and of
`train` (``RUN/.lock``).

A lock is a POSIX record lock (``fcntl.lockf``) on a small file in the folder that holds
its holder's PID and host, for the refusal message. The kernel drops the lock when its
holder dies (``kill -9`` included), so a lock file left behind is simply taken over. Record
locks are not inherited by forked children, so a DataLoader or pool worker that outlives
its parent never holds the folder; a second acquisition within one process is refused
too (record locks alone would not see it). The holder unlinks the file while it still
holds the lock; a waiter that had opened the old file notices (inode check) and retries.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import threading
from collections.abc import Callable
from pathlib import Path

from msapr.config.errors import MsaprError

LOCK_NAME = ".lock"

_held: set[str] = set()  # lock files this process holds (record locks are per process)
_held_lock = threading.Lock()


class FolderLockedError(MsaprError):
    """Another process (or another part of this one) holds the folder's lock."""


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class FolderLock:
    """Exclusive right to write into ``folder`` for the life of a ``with`` block.

    ``busy(holder)`` makes the refusal's message from the holder's ``"pid N on HOST"``;
    ``error`` is the exception class raised with it. ``log`` hears about a stale lock
    taken over. ``create``: make ``folder`` if needed, and remove it again on exit when it
    was made here and is still empty (a refused or failed command leaves nothing behind).
    """

    def __init__(self, folder: Path, busy: Callable[[str], str], *,
                 error: type[MsaprError] = FolderLockedError,
                 log: Callable[[str], None] | None = None, create: bool = False) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._busy, self._error = busy, error
        self._log = log or (lambda _msg: None)
        self._create = create
        self._made_folder = False
        self._fd: int | None = None
        self._key = ""

    def _refuse(self, holder: str) -> None:
        raise self._error(self._busy(holder or "unknown")) from None

    def __enter__(self) -> FolderLock:
        if self._create and not self.folder.is_dir():
            self.folder.mkdir(parents=True)
            self._made_folder = True
        try:
            self._acquire()
        except BaseException:
            self._remove_folder_if_made()
            raise
        return self

    def _acquire(self) -> None:
        self._key = os.path.realpath(self.path)
        with _held_lock:
            if self._key in _held:
                self._refuse(f"pid {os.getpid()} on {socket.gethostname()}, this process")
            _held.add(self._key)
        try:
            while True:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
                try:
                    fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:  # EACCES or EAGAIN: held by another process
                    holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
                    os.close(fd)
                    self._refuse(holder)
                # The holder we raced with may have unlinked the file after we opened it:
                # only a lock on the inode that the path still names counts.
                try:
                    same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
                except FileNotFoundError:
                    same = False
                if same:
                    break
                os.close(fd)
        except BaseException:
            with _held_lock:
                _held.discard(self._key)
            raise
        previous = os.pread(fd, 200, 0).decode(errors="replace").strip()
        if previous:
            pid = previous.split()[1] if previous.startswith("pid ") else ""
            if pid.isdigit() and not pid_alive(int(pid)):
                self._log(f"taking over a stale lock left by a process that died ({previous})")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        self._fd = fd

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            # Unlink while still holding the lock (see the module docstring).
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            os.close(self._fd)
            self._fd = None
            with _held_lock:
                _held.discard(self._key)
        self._remove_folder_if_made()

    def _remove_folder_if_made(self) -> None:
        if self._made_folder:
            with contextlib.suppress(OSError):  # not empty: the command wrote something
                self.folder.rmdir()
            self._made_folder = False
