"""Files that are not on this machine: object stores and web servers (fsspec), and
webdataset-style ``pipe:`` commands, read and written with retries.

A *location* is a local path or a URL. :func:`location` turns one into either a
:class:`pathlib.Path` (a path without a scheme, or ``file://``) or a :class:`RemotePath`,
which offers the few path operations a pack reader needs (``/``, ``name``, ``is_file``,
``read_bytes``, ``size``, ``files``) over:

* any fsspec protocol: ``s3://``, ``gs://``, ``az://``/``abfs://``, ``http(s)://``, ... The
  protocol's package (s3fs, gcsfs, adlfs, aiohttp) is imported only when such a URL is used;
  a missing one is an error naming msapr's extra (``s3``, ...) and its install.
  Credentials and endpoints come the way the protocol's package finds them (its standard
  environment variables and config files, e.g. ``AWS_PROFILE``, ``AWS_ENDPOINT_URL``,
  ``GOOGLE_APPLICATION_CREDENTIALS``, ``AZURE_STORAGE_CONNECTION_STRING``), plus
  ``options`` (``data.storage_options``, ``--storage-option KEY=VALUE``), passed to the
  file system's constructor as keyword arguments;
* ``pipe:COMMAND``: a shell command whose standard output is a file's bytes, with ``{}`` in
  the command standing for the path inside the pack (``pipe:curl -fsS https://host/p/{}``).
  Read only; no listing.

Errors. Every remote operation is retried on a *transient* error (connection reset or cut,
timeout, HTTP 5xx, 408, 429 and throttling, a short read) with exponential backoff
(:class:`Retry`); a *permanent* one (404, 403, other 4xx, a failing ``pipe:`` command
after its retries) raises :class:`StorageError` naming the URL and what to check.
"""

from __future__ import annotations

import errno
import json
import os
import random
import re
import shlex
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from msapr.config.errors import MsaprError
from msapr.config.extras import install_hint
from msapr.config.redact import check_not_redacted

T = TypeVar("T")
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
# Which extra of msapr installs each protocol's fsspec implementation.
PROTOCOL_EXTRAS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs", "az": "azure",
                   "abfs": "azure", "abfss": "azure", "adl": "azure", "http": "http",
                   "https": "http"}
_PACKAGES = {"s3": "s3fs", "gcs": "gcsfs", "azure": "adlfs", "http": "aiohttp"}
_STATUS = re.compile(r"\b(?:status|Status|HTTP)\D{0,3}(\d{3})\b")
_TRANSIENT_CODES = {"SlowDown", "Throttling", "ThrottlingException", "RequestTimeout",
                    "RequestTimeTooSkewed", "InternalError", "ServiceUnavailable",
                    "RequestLimitExceeded", "TooManyRequests", "ServerBusy",
                    "OperationTimedOut", "503", "500", "502", "504"}


# errno values file systems use for requests that are wrong, not unlucky (s3fs maps S3's
# error codes onto them: InvalidBucketName is EINVAL, MethodNotAllowed EPERM, ...).
_PERMANENT_ERRNOS = {errno.EINVAL, errno.EPERM, errno.EACCES, errno.ENOSYS, errno.ENAMETOOLONG,
                     errno.EMSGSIZE, errno.EROFS, errno.ENOENT, errno.ENOTDIR, errno.EISDIR,
                     errno.EEXIST, getattr(errno, "EREMCHG", -1)}


class StorageError(MsaprError):
    """A remote file that cannot be read or written (after retries for transient errors);
    ``missing``: it does not exist."""

    def __init__(self, message: str, missing: bool = False):
        super().__init__(message)
        self.missing = missing


class ShortRead(OSError):
    """Fewer bytes came back than the request asked for (a connection cut early)."""


def is_url(text: str | os.PathLike) -> bool:
    """Whether ``text`` names a remote location (``scheme://...`` other than ``file://``, or
    ``pipe:...``)."""
    s = str(text)
    if s.startswith("pipe:"):
        return True
    m = _SCHEME.match(s)
    return m is not None and m.group(1).lower() != "file"


def location(text: str | os.PathLike | RemotePath, options: dict | None = None
             ) -> Path | RemotePath:
    """A local :class:`~pathlib.Path` for a path or a ``file://`` URL, else a
    :class:`RemotePath` with ``options`` (a ``RemotePath`` is returned as it is); options
    holding a saved run's redacted credential are an error asking for the real one."""
    if isinstance(text, (Path, RemotePath)):
        return text
    s = str(text)
    if s.startswith("file://"):
        return Path(s[len("file://"):])
    if is_url(s):
        _check_has_path(s)
        check_not_redacted(options or {}, "data.storage_options")  # a saved run's, not sent
        return RemotePath(s, "", options or {})
    return Path(s)


def _check_has_path(url: str) -> None:
    """An error for a URL with nothing after its ``scheme://`` (no bucket, host or path)."""
    m = _SCHEME.match(url)
    if m is not None and not url[m.end():].strip("/"):
        scheme = m.group(1).lower()
        where = "HOST" if scheme in ("http", "https") else "BUCKET"
        raise MsaprError(f"{url}: the URL has no path; give the pack's location as "
                         f"{scheme}://{where}/PATH")


# --------------------------------------------------------------------------- retries


@dataclass(frozen=True)
class Retry:
    """How often and how patiently a transient error is retried: ``attempts`` tries in all,
    waiting ``base * 2**k`` seconds (at most ``cap``, with +-50% jitter) before try ``k+1``."""

    attempts: int = 7
    base: float = 0.2
    cap: float = 5.0

    def wait(self, k: int) -> float:
        return min(self.cap, self.base * 2 ** k) * random.uniform(0.5, 1.5)


DEFAULT_RETRY = Retry()


def is_transient(e: BaseException) -> bool:
    """Whether an error from a file system is worth retrying (see the module docstring)."""
    if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError,
                      NotADirectoryError, FileExistsError, MsaprError)):
        return False
    cause = e.__cause__
    if cause is not None and cause is not e and getattr(cause, "response", None) is not None:
        return is_transient(cause)  # s3fs's OSError made from botocore's ClientError
    if isinstance(e, OSError) and e.errno in _PERMANENT_ERRNOS:
        return False
    status = getattr(e, "status", None) or getattr(e, "status_code", None)
    response = getattr(e, "response", None)
    if isinstance(response, dict):  # botocore's ClientError
        code = str(response.get("Error", {}).get("Code", ""))
        if code in _TRANSIENT_CODES:
            return True
        status = status or response.get("ResponseMetadata", {}).get("HTTPStatusCode")
    if isinstance(status, int):
        return status >= 500 or status in (408, 425, 429)
    if isinstance(e, (ConnectionError, TimeoutError, ShortRead, EOFError)):
        return True
    text = f"{type(e).__name__}: {e}"
    m = _STATUS.search(text)
    if m:
        code = int(m.group(1))
        return code >= 500 or code in (408, 425, 429)
    if any(c in text for c in _TRANSIENT_CODES if not c.isdigit()):
        return True
    names = {c.__name__ for c in type(e).__mro__}
    # aiohttp's ClientError family (a cut payload, a reset), asyncio and fsspec timeouts,
    # and any other OSError that does not say "not found" or "forbidden".
    return bool(names & {"ClientError", "ClientPayloadError", "ServerDisconnectedError",
                         "ClientConnectionError", "ClientOSError", "FSTimeoutError",
                         "IncompleteRead", "ProtocolError", "ResponseParserError",
                         "HTTPClientError", "EndpointConnectionError",
                         "ConnectionClosedError", "ReadTimeoutError", "OSError"})


def retrying(what: str, url: str, fn: Callable[[], T], retry: Retry = DEFAULT_RETRY,
             hint: str = "") -> T:
    """``fn()``, retried on transient errors; a permanent one, or the last transient one,
    becomes a :class:`StorageError` naming ``url``."""
    for k in range(retry.attempts):
        try:
            return fn()
        except MsaprError:  # already says what to do (a missing package, a bad option)
            raise
        except Exception as e:
            if not is_transient(e):
                raise permanent_error(what, url, e, hint) from None
            if k + 1 == retry.attempts:
                raise StorageError(
                    f"{url}: {what} failed {retry.attempts} times ({_describe(e)}); check "
                    "the network and the store's status, or raise data.io_retries"
                    + (f"; {hint}" if hint else "")) from None
            time.sleep(retry.wait(k))
    raise AssertionError("unreachable")


def _describe(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text if len(text) < 300 else text[:300] + "..."


def permanent_error(what: str, url: str, e: BaseException, hint: str = "") -> StorageError:
    """The message for an error that retrying will not fix, with what to check."""
    missing = isinstance(e, FileNotFoundError) or _status_of(e) == 404
    if missing:
        why = "does not exist (404)"
        todo = "check the URL, and that the pack was fully uploaded (`msapr verify URL`)"
    elif isinstance(e, PermissionError) or _status_of(e) in (401, 403):
        why = "access denied (403)"
        todo = ("check the credentials (the protocol's environment variables or config file, "
                "or data.storage_options) and the bucket's permissions")
    else:
        why = _describe(e)
        todo = "check the URL, the credentials and data.storage_options"
    return StorageError(f"{url}: {what}: {why}; {todo}" + (f"; {hint}" if hint else ""),
                        missing=missing)


def _status_of(e: BaseException) -> int | None:
    status = getattr(e, "status", None) or getattr(e, "status_code", None)
    if isinstance(status, int):
        return status
    m = _STATUS.search(str(e))
    return int(m.group(1)) if m else None


# --------------------------------------------------------------------------- file systems

_FILESYSTEMS: dict[tuple, Any] = {}


def _options_key(options: dict) -> str:
    return json.dumps(options, sort_keys=True, default=str)


def filesystem(url: str, options: dict) -> tuple[Any, str]:
    """The fsspec file system for ``url`` (one per process, protocol and options) and the
    path within it."""
    m = _SCHEME.match(url)
    protocol = m.group(1).lower() if m else "file"
    key = (os.getpid(), protocol, _options_key(options))
    fs = _FILESYSTEMS.get(key)
    try:
        import fsspec

        if fs is None:
            fs = fsspec.filesystem(protocol, **options)
            _FILESYSTEMS[key] = fs
    except ImportError as e:
        extra = PROTOCOL_EXTRAS.get(protocol)
        if extra is None:
            raise MsaprError(f"{url}: reading {protocol}:// needs a package that is not "
                             f"installed ({e})") from None
        raise MsaprError(
            f"{url}: reading {protocol}:// needs {_PACKAGES[extra]}, which is not installed; "
            f"install it with: {install_hint(extra)}") from None
    except ValueError as e:  # fsspec: "Protocol not known"
        raise MsaprError(f"{url}: unknown protocol {protocol!r} ({e})") from None
    except TypeError as e:  # a storage option the file system does not take
        raise MsaprError(f"{url}: data.storage_options {options} are not options of the "
                         f"{protocol} file system ({e})") from None
    return fs, fs._strip_protocol(url) if protocol not in ("http", "https") else url


# --------------------------------------------------------------------------- pipe:


def _pipe_command(url: str) -> str:
    return url[len("pipe:"):]


def _pipe_read(url: str, start: int = 0, end: int | None = None) -> bytes:
    """Bytes ``[start, end)`` of a ``pipe:`` command's output (the command runs whole
    when ``end`` is None, else is stopped once enough has been read)."""
    cmd = _pipe_command(url)
    proc = subprocess.Popen(cmd, shell=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout is not None
        skipped = 0
        while skipped < start:
            got = proc.stdout.read(min(1 << 20, start - skipped))
            if not got:
                break
            skipped += len(got)
        if end is None:
            data = proc.stdout.read()
            code = proc.wait()
            if code != 0:
                err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
                raise OSError(f"pipe command {cmd!r} exited with status {code}"
                              + (f": {err[-300:]}" if err else ""))
            return data
        data = proc.stdout.read(end - start)
        if len(data) < end - start:
            code = proc.wait()
            if code != 0:
                raise OSError(f"pipe command {cmd!r} exited with status {code}")
        return data
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


# --------------------------------------------------------------------------- paths


class RemotePath:
    """A file or folder at a URL: ``base`` (a pack root as given) plus ``rel`` (a path
    inside it, ``/``-separated). Plain data (pickles to loader workers); the file system is
    made in each process when first used."""

    __slots__ = ("base", "options", "rel")

    def __init__(self, base: str, rel: str = "", options: dict | None = None):
        if base.startswith("pipe:") and "{}" not in base:
            raise MsaprError(
                f"{base}: a pipe: location must contain {{}} where the path inside the pack "
                "goes, e.g. 'pipe:curl -fsS https://host/pack/{}'")
        self.base = base if base.startswith("pipe:") else base.rstrip("/")
        self.rel = rel.strip("/")
        self.options = dict(options or {})

    # -- path algebra
    def __truediv__(self, rel: str) -> RemotePath:
        rel = str(rel).strip("/")
        return RemotePath(self.base, f"{self.rel}/{rel}" if self.rel else rel, self.options)

    @property
    def url(self) -> str:
        if self.base.startswith("pipe:"):
            return self.base.replace("{}", shlex.quote(self.rel) if self.rel else "")
        return f"{self.base}/{self.rel}" if self.rel else self.base

    @property
    def name(self) -> str:
        return self.rel.rsplit("/", 1)[-1] if self.rel else self.base.rsplit("/", 1)[-1]

    @property
    def parent(self) -> RemotePath:
        return RemotePath(self.base, self.rel.rpartition("/")[0], self.options)

    @property
    def root(self) -> RemotePath:
        return RemotePath(self.base, "", self.options)

    @property
    def suffix(self) -> str:
        name = self.name
        return name[name.rfind("."):] if "." in name else ""

    @property
    def protocol(self) -> str:
        if self.base.startswith("pipe:"):
            return "pipe"
        return _SCHEME.match(self.base).group(1).lower()

    def relative_to(self, other: RemotePath) -> PurePosix:
        if other.base != self.base or not (self.rel + "/").startswith(
                (other.rel + "/") if other.rel else ""):
            raise ValueError(f"{self} is not inside {other}")
        return PurePosix(self.rel[len(other.rel):].lstrip("/"))

    def as_posix(self) -> str:
        return self.url

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"RemotePath({self.url!r})"

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, RemotePath) and (self.base, self.rel) == (other.base,
                                                                           other.rel)
                and _options_key(self.options) == _options_key(other.options))

    def __hash__(self) -> int:
        return hash((self.base, self.rel))

    def __reduce__(self):
        return (RemotePath, (self.base, self.rel, self.options))

    # -- file system
    def _fs(self) -> tuple[Any, str]:
        return filesystem(self.url, self.options)

    def _fresh_fs(self) -> tuple[Any, str]:
        """The file system with its listings cache dropped (a listing made before an upload
        must not answer for after it)."""
        fs, path = self._fs()
        fs.invalidate_cache()
        return fs, path

    def read_bytes(self, retry: Retry = DEFAULT_RETRY) -> bytes:
        def once() -> bytes:
            if self.protocol == "pipe":
                return _pipe_read(self.url)
            fs, path = self._fs()
            return fs.cat_file(path)

        return retrying("reading", self.url, once, retry)

    def read_range(self, start: int, end: int, size: int | None = None,
                   retry: Retry = DEFAULT_RETRY) -> bytes:
        """Bytes ``[start, end)``; ``size`` (the file's, when known) lets a server that
        ignores range requests be detected and its whole answer cut to the range."""
        want = end - start

        def once() -> bytes:
            if self.protocol == "pipe":
                data = _pipe_read(self.url, start, end)
            else:
                fs, path = self._fs()
                data = fs.cat_file(path, start=start, end=end)
                if size is not None and len(data) == size and size != want:
                    data = data[start:end]  # the server sent the whole file (no ranges)
            if size is not None and len(data) < min(want, size - start):
                raise ShortRead(f"got {len(data)} of {want} bytes at offset {start}")
            return data

        return retrying(f"reading bytes {start}-{end}", self.url, once, retry)

    def size(self, retry: Retry = DEFAULT_RETRY) -> int:
        if self.protocol == "pipe":
            return len(self.read_bytes(retry))

        def once() -> int:
            fs, path = self._fresh_fs()
            return int(fs.info(path)["size"])

        return retrying("reading its size", self.url, once, retry)

    def exists(self, retry: Retry = DEFAULT_RETRY) -> bool:
        if self.protocol == "pipe":
            try:
                _pipe_read(self.url)
                return True
            except OSError:
                return False

        def once() -> bool:
            fs, path = self._fresh_fs()
            return bool(fs.exists(path))

        return retrying("checking that it exists", self.url, once, retry)

    def is_file(self, retry: Retry = DEFAULT_RETRY) -> bool:
        if self.protocol == "pipe":
            return self.exists(retry)

        def once() -> bool:
            fs, path = self._fresh_fs()
            try:
                return fs.info(path).get("type") == "file"
            except FileNotFoundError:
                return False

        return retrying("checking that it exists", self.url, once, retry)

    def is_dir(self, retry: Retry = DEFAULT_RETRY) -> bool:
        """Object stores have no folders: a prefix is one when something is under it; a web
        server or ``pipe:`` location always counts as one (they cannot be listed)."""
        if self.protocol in ("pipe", "http", "https"):
            return True

        def once() -> bool:
            fs, path = self._fresh_fs()
            try:
                return bool(fs.isdir(path))
            except FileNotFoundError:
                return False

        return retrying("checking that it exists", self.url, once, retry)

    def files(self, retry: Retry = DEFAULT_RETRY) -> list[RemotePath] | None:
        """Every file under this folder (recursively), sorted; None where the location
        cannot be listed (``pipe:``, and web servers without listings: a web folder that
        lists nothing counts as one that cannot be listed)."""
        found = self.sizes(retry)
        return None if found is None else list(found)

    def sizes(self, retry: Retry = DEFAULT_RETRY) -> dict[RemotePath, int | None] | None:
        """:meth:`files` with each file's size as the listing gives it (None where it
        gives none), in one listing."""
        if self.protocol == "pipe":
            return None

        def once() -> dict[str, Any]:
            fs, path = self._fresh_fs()
            try:
                return dict(sorted(fs.find(path, detail=True).items()))
            except FileNotFoundError:
                return {}

        web = self.protocol in ("http", "https")
        try:
            found = retrying("listing its files", self.url, once, retry)
        except StorageError:
            if web:
                return None
            raise
        if web and not found:  # a server without listings answers "not found" for folders
            return None
        _, root = self._fs()
        root = root.rstrip("/")
        out: dict[RemotePath, int | None] = {}
        for p, info in found.items():
            if web:
                p = p.split("?")[0].split("#")[0]
            p = p.rstrip("/")
            if not p.startswith(root + "/"):
                continue
            size = info.get("size") if isinstance(info, dict) else None
            out[self / p[len(root) + 1:]] = None if size is None else int(size)
        return out

    def glob(self, pattern: str) -> Iterator[RemotePath]:
        """Files directly in this folder whose name matches ``pattern`` (``*.ext`` only)."""
        if not pattern.startswith("*") or "/" in pattern:
            raise ValueError(f"unsupported pattern {pattern!r}")
        for f in self.files() or []:
            rel = f.relative_to(self).as_posix()
            if "/" not in rel and rel.endswith(pattern[1:]):
                yield f

    # -- writing
    def put_file(self, local: Path, retry: Retry = DEFAULT_RETRY) -> None:
        """Upload a local file to this location (one object: readers see the old or the
        new one)."""
        self.check_writable()

        def once() -> None:
            fs, path = self._fs()
            fs.put_file(str(local), path)

        retrying("uploading", self.url, once, retry)

    def delete(self, retry: Retry = DEFAULT_RETRY) -> None:
        self.check_writable()

        def once() -> None:
            fs, path = self._fs()
            try:
                fs.rm_file(path)
            except FileNotFoundError:
                pass

        retrying("deleting", self.url, once, retry)

    def check_writable(self) -> None:
        if self.protocol in ("pipe", "http", "https"):
            raise MsaprError(f"{self.base}: {self.protocol} locations are read-only; write "
                             "packs to a local folder or an object store (s3://, gs://, az://)")


class PurePosix(str):
    """A relative ``/`` path (what :meth:`RemotePath.relative_to` returns)."""

    def as_posix(self) -> str:
        return str(self)
