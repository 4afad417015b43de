"""A raw HTTP/WebSocket client on a plain socket for hostile tests: the bytes sent are exactly the bytes written
here (no client that normalises paths, fills in headers or validates messages first)."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time

__all__ = ["raw_http", "get", "RawWebSocket"]


def _read_head(sock: socket.socket) -> tuple[int, dict, bytes]:
    buf = b""
    while b"\r\n\r\n" not in buf:
        part = sock.recv(65536)
        if not part:
            break
        buf += part
    head, _, rest = buf.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1]) if lines and len(lines[0].split()) > 1 else 0
    headers = {}
    for line in lines[1:]:
        k, _, v = line.partition(":")
        headers[k.strip().lower()] = v.strip()
    return status, headers, rest


def raw_http(port: int, request: bytes, timeout_s: float = 10.0) -> tuple[int, bytes]:
    """Send ``request`` (the whole request, bytes as given) to 127.0.0.1:``port``; (status, body). Status 0 when
    the server closed without an answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        sock.sendall(request)
        status, headers, rest = _read_head(sock)
        n = int(headers.get("content-length", "0") or 0)
        while len(rest) < n:
            part = sock.recv(65536)
            if not part:
                break
            rest += part
        return status, rest[:n]


def get(port: int, path: str, headers: dict | None = None) -> tuple[int, bytes]:
    """A GET of ``path`` (as given) with exactly ``headers`` (Host defaults to 127.0.0.1:port unless given,
    None as a value leaves the header out)."""
    hdrs = {"Host": f"127.0.0.1:{port}", "Connection": "close", **(headers or {})}
    lines = [f"GET {path} HTTP/1.1"] + [f"{k}: {v}" for k, v in hdrs.items() if v is not None]
    return raw_http(port, ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))


class RawWebSocket:
    """A WebSocket opened by hand: ``status`` is the handshake's HTTP status (101 when upgraded)."""

    def __init__(self, port: int, path: str = "/ws", headers: dict | None = None, timeout_s: float = 10.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        hdrs = {
            "Host": f"127.0.0.1:{port}",
            "Upgrade": "websocket",
            "Connection": "Upgrade",
            "Sec-WebSocket-Key": key,
            "Sec-WebSocket-Version": "13",
            **(headers or {}),
        }
        lines = [f"GET {path} HTTP/1.1"] + [f"{k}: {v}" for k, v in hdrs.items() if v is not None]
        self.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
        self.status, self.headers, self._buf = _read_head(self.sock)
        self.closed = self.status != 101

    # -- frames ---------------------------------------------------------------------------------------------------
    def send_frame(self, opcode: int, payload: bytes, fin: bool = True) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([(0x80 if fin else 0) | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        try:
            self.sock.sendall(head + mask + masked)
        except OSError:
            self.closed = True

    def send_text(self, text: str | bytes) -> None:
        self.send_frame(1, text.encode() if isinstance(text, str) else text)

    def _recv_exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            part = self.sock.recv(65536)
            if not part:
                raise ConnectionError("closed")
            self._buf += part
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def recv_frame(self) -> tuple[int, bytes]:
        b0, b1 = self._recv_exact(2)
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack(">H", self._recv_exact(2))
        elif n == 127:
            (n,) = struct.unpack(">Q", self._recv_exact(8))
        return b0 & 0x0F, self._recv_exact(n)

    def next_json(self, kind: str | None = None, timeout_s: float = 10.0) -> dict | None:
        """The next text message (of type ``kind``), skipping video; None when the server closed the socket."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                opcode, payload = self.recv_frame()
            except (ConnectionError, OSError):
                self.closed = True
                return None
            if opcode == 8:
                self.closed = True
                return None
            if opcode == 1:
                msg = json.loads(payload)
                if kind is None or msg.get("type") == kind:
                    return msg
        raise AssertionError(f"no {kind or 'text'} message within {timeout_s} s")

    def close(self) -> None:
        try:
            self.send_frame(8, struct.pack(">H", 1000))
        finally:
            self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
