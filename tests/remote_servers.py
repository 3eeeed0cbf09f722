"""Loopback servers for the remote-pack tests: an S3-compatible store (moto's standalone
server, the one s3fs's own tests use), a plain web server, and a TCP proxy in front of
either that counts requests and injects faults (answers with a status, or cuts the
connection part-way through a response). Everything listens on 127.0.0.1 only.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import logging
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

# (method, path, headers, number of the request) -> None (forward), ("status", code) or
# ("cut", bytes of the response to pass before closing)
Plan = Callable[[str, str, dict, int], tuple | None]


@dataclass
class Seen:
    method: str
    path: str
    range: str | None
    fault: tuple | None


@dataclass
class FaultProxy:
    """Forwards each HTTP request to ``upstream`` on a connection of its own (``Connection:
    close``), records it in :attr:`log`, and applies :attr:`plan`."""

    upstream: tuple[str, int]
    plan: Plan | None = None
    log: list[Seen] = field(default_factory=list)

    def start(self) -> str:
        self._sock = socket.create_server(("127.0.0.1", 0))
        self._lock = threading.Lock()
        self._stop = False
        threading.Thread(target=self._serve, daemon=True).start()
        host, port = self._sock.getsockname()[:2]
        return f"http://{host}:{port}"

    def stop(self) -> None:
        self._stop = True
        with contextlib.suppress(OSError):
            self._sock.close()

    def requests(self, contains: str = "", method: str | None = None) -> list[Seen]:
        with self._lock:
            return [s for s in self.log if contains in s.path
                    and (method is None or s.method == method)]

    def _serve(self) -> None:
        while not self._stop:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn: socket.socket) -> None:
        with contextlib.closing(conn):
            try:
                head, body = _read_request(conn)
            except (OSError, ValueError):
                return
            if not head:
                return
            lines = head.split(b"\r\n")
            method, path, _ = lines[0].decode("latin-1").split(" ", 2)
            headers = {}
            for line in lines[1:]:
                k, _, v = line.decode("latin-1").partition(":")
                headers[k.strip().lower()] = v.strip()
            with self._lock:
                n = len(self.log)
                fault = self.plan(method, path, headers, n) if self.plan else None
                self.log.append(Seen(method, path, headers.get("range"), fault))
            if fault and fault[0] == "status":
                code = fault[1]
                msg = (b"<?xml version='1.0' encoding='UTF-8'?><Error><Code>SlowDown</Code>"
                       b"<Message>injected</Message></Error>") if code == 503 else b""
                conn.sendall(f"HTTP/1.1 {code} Injected\r\nContent-Length: {len(msg)}\r\n"
                             "Content-Type: application/xml\r\nConnection: close\r\n\r\n"
                             .encode() + msg)
                return
            kept = [ln for ln in lines[1:] if not ln.lower().startswith((b"connection:",
                                                                         b"keep-alive:"))]
            request = b"\r\n".join([lines[0], *kept, b"Connection: close", b"", b""]) + body
            limit = fault[1] if fault and fault[0] == "cut" else None
            with socket.create_connection(self.upstream) as up:
                up.sendall(request)
                sent = 0
                while True:
                    chunk = up.recv(65536)
                    if not chunk:
                        break
                    if limit is not None and sent + len(chunk) >= limit:
                        conn.sendall(chunk[:limit - sent])
                        conn.shutdown(socket.SHUT_RDWR)  # cut mid-response
                        return
                    conn.sendall(chunk)
                    sent += len(chunk)


def _read_request(conn: socket.socket) -> tuple[bytes, bytes]:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = conn.recv(65536)
        if not chunk:
            return b"", b""
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    low = head.lower()
    if b"expect: 100-continue" in low:  # botocore's uploads wait for this before the body
        conn.sendall(b"HTTP/1.1 100 Continue\r\n\r\n")
        head = b"\r\n".join(ln for ln in head.split(b"\r\n")
                             if not ln.lower().startswith(b"expect:"))
    if b"transfer-encoding: chunked" in low:
        while not rest.endswith(b"0\r\n\r\n"):
            chunk = conn.recv(65536)
            if not chunk:
                break
            rest += chunk
        return head, rest
    length = 0
    for line in low.split(b"\r\n"):
        if line.startswith(b"content-length:"):
            length = int(line.split(b":", 1)[1])
    while len(rest) < length:
        chunk = conn.recv(65536)
        if not chunk:
            break
        rest += chunk
    return head, rest


@contextlib.contextmanager
def moto_server():
    """``(host, port)`` of a moto S3 server on 127.0.0.1 (quiet), stopped afterwards."""
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        yield server.get_host_and_port()
    finally:
        server.stop()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


class _NoListings(_QuietHandler):
    """A web server that lists no folder (most do not): a folder's URL is not found."""

    def list_directory(self, path):
        self.send_error(404, "No listing")
        return None


@contextlib.contextmanager
def http_server(directory: str, listings: bool = True):
    """``(host, port)`` of Python's plain ``http.server`` serving ``directory`` (it answers
    range requests with the whole file); ``listings=False``: it lists no folder."""
    handler = functools.partial(_QuietHandler if listings else _NoListings,
                                directory=directory)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield server.server_address[:2]
    finally:
        server.shutdown()
        server.server_close()
