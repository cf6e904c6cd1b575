"""The live view's Origin check (ops.origin_gate) in front of the Foxglove SDK's
WebSocket server: a page of another site in the operator's browser is refused; a native
client (no Origin) and an allowed origin get the WebSocket."""

from __future__ import annotations

import pytest


def _upgrade(port, origin=None):
    """An HTTP WebSocket upgrade request to the live server, its status line."""
    import socket

    head = (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
            "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n")
    if origin is not None:
        head += f"Origin: {origin}\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall((head + "\r\n").encode())
        data = b""
        while b"\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
    return data.split(b"\r\n", 1)[0].decode()


def test_a_page_of_another_origin_is_refused_and_a_native_client_is_served():
    pytest.importorskip("foxglove")
    from ddhcd_rt.ops.live import LiveServer
    from ddhcd_rt.ops.origin_gate import request_origin

    assert request_origin(b"GET / HTTP/1.1\r\nORIGIN: http://a\r\n") == "http://a"
    assert request_origin(b"GET / HTTP/1.1\r\nHost: x\r\n") is None
    srv = LiveServer(0, allowed_origins=("https://app.foxglove.dev",))
    try:
        assert "403" in _upgrade(srv.port, "http://evil.example")
        assert " 101 " in _upgrade(srv.port) + " "           # no Origin: a native app
        assert " 101 " in _upgrade(srv.port, "https://app.foxglove.dev") + " "
        assert srv.gate.refused == {"http://evil.example": 1} and srv.gate.passed == 2
    finally:
        srv.close()
