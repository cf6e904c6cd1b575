"""An Origin check in front of the Foxglove SDK's WebSocket server, which has none.

A web page in the operator's browser can open a WebSocket to any local port; only the
``Origin`` header of its upgrade request says whose page it is. ``OriginGate`` listens on
the user's address, reads each connection's HTTP upgrade request (at most
``MAX_HEADER_BYTES``, within ``HEADER_TIMEOUT_S``), and passes the connection on to the SDK's
server (on an ephemeral loopback port) only when the request has no ``Origin`` (a native
app: Foxglove's desktop app, a script) or one of the allowed origins; any other gets
``403 Forbidden`` and is counted. docs/operations.md, "The live view".
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from collections import Counter

log = logging.getLogger(__name__)

MAX_HEADER_BYTES = 8192
HEADER_TIMEOUT_S = 5.0


def request_origin(head: bytes) -> str | None:
    """The Origin header of an HTTP request head (None: none; the last one if several)."""
    origin = None
    for line in head.split(b"\r\n")[1:]:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"origin":
            origin = value.strip().decode("latin-1")
    return origin


class OriginGate:
    """Listen on (``host``, ``port``) and pass each allowed connection to
    127.0.0.1:``backend_port``. ``allowed``: the origins accepted besides none (exact
    strings, e.g. ``https://app.foxglove.dev``)."""

    def __init__(self, host: str, port: int, backend_port: int,
                 allowed: tuple[str, ...] = ()) -> None:
        self.allowed = frozenset(allowed)
        self.backend = ("127.0.0.1", backend_port)
        self.refused: Counter[str] = Counter()   # by origin (the first 100 kinds)
        self.passed = 0
        self._sock = socket.create_server((host, port), reuse_port=False)
        self._sock.settimeout(0.2)
        self.port = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="origin-gate", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn: socket.socket) -> None:
        head = b""
        try:
            conn.settimeout(HEADER_TIMEOUT_S)
            while b"\r\n\r\n" not in head and len(head) < MAX_HEADER_BYTES:
                chunk = conn.recv(4096)
                if not chunk:
                    conn.close()
                    return
                head += chunk
        except OSError:
            conn.close()
            return
        origin = request_origin(head.split(b"\r\n\r\n", 1)[0])
        if b"\r\n\r\n" not in head or (origin is not None and origin not in self.allowed):
            why = "an unfinished request" if b"\r\n\r\n" not in head else origin
            if len(self.refused) < 100 or why in self.refused:
                self.refused[str(why)] += 1
            log.warning("live view: refused a connection from origin %s (allowed: none%s)",
                        why, "".join(f", {a}" for a in sorted(self.allowed)))
            with contextlib.suppress(OSError):
                conn.sendall(b"HTTP/1.1 403 Forbidden\r\nContent-Length: 0\r\n"
                             b"Connection: close\r\n\r\n")
            conn.close()
            return
        try:
            up = socket.create_connection(self.backend, timeout=HEADER_TIMEOUT_S)
            up.sendall(head)
        except OSError:
            conn.close()
            return
        self.passed += 1
        conn.settimeout(None)
        up.settimeout(None)
        threading.Thread(target=_pipe, args=(up, conn), daemon=True).start()
        _pipe(conn, up)

    def close(self) -> None:
        self._stop.set()
        self._sock.close()
        self._thread.join(timeout=2)


def _pipe(src: socket.socket, dst: socket.socket) -> None:
    """Bytes from ``src`` to ``dst`` until either side ends; then both are closed."""
    try:
        while True:
            data = src.recv(65536)
            if not data:
                break
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()
