"""Helpers for the web view's tests: JSON API calls and a raw Server-Sent Events reader.

Plain ``http.client`` and sockets against 127.0.0.1, so the API is exercised as any
bench's HTTP client would, without the web library on the client side.
"""

from __future__ import annotations

import http.client
import json
import socket
import time
from typing import Any

HOST = "127.0.0.1"


def api(
    port: int,
    method: str,
    path: str,
    body: object = None,
    *,
    raw: bytes | None = None,
    headers: dict[str, str] | None = None,
    timeout: float = 10.0,
) -> tuple[int, Any]:
    """One HTTP request; returns ``(status, decoded JSON body or text)``.

    ``body`` is sent as JSON (with its content type); ``raw`` as given.
    """
    sent = dict(headers or {})
    data = raw
    if body is not None:
        data = json.dumps(body).encode()
        sent.setdefault("Content-Type", "application/json")
    conn = http.client.HTTPConnection(HOST, port, timeout=timeout)
    try:
        conn.request(method, path, body=data, headers=sent)
        response = conn.getresponse()
        payload = response.read()
        kind = response.getheader("Content-Type", "")
    finally:
        conn.close()
    if kind.startswith("application/json"):
        return response.status, json.loads(payload)
    return response.status, payload.decode("utf-8", "replace")


class SseReader:
    """A raw ``GET /events`` client: reads events one by one, each wait bounded.

    Args:
        port: the web view's port.
        rcvbuf: a receive buffer size to set before connecting (a small one makes
            a client that does not read fill up fast), or None.
    """

    def __init__(self, port: int, *, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(10)
        self.sock.connect((HOST, port))
        self.sock.sendall(
            # HTTP/1.0: no chunked framing around the events, so the body reads as is.
            f"GET /events HTTP/1.0\r\nHost: {HOST}:{port}\r\n\r\n".encode()
        )
        self.buffer = b""
        self.headers = b""

    def _fill(self, deadline: float) -> bool:
        self.sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            chunk = self.sock.recv(1 << 20)
        except TimeoutError:
            return False
        if not chunk:
            raise ConnectionError("the web view closed the event stream")
        self.buffer += chunk
        return True

    def next_event(self, timeout: float = 5.0) -> tuple[str, Any]:
        """The next ``(event name, data)``; comments and ``retry:`` lines are skipped.

        Raises:
            TimeoutError: nothing complete within ``timeout`` seconds.
        """
        deadline = time.monotonic() + timeout
        while True:
            if not self.headers and b"\r\n\r\n" in self.buffer:
                self.headers, self.buffer = self.buffer.split(b"\r\n\r\n", 1)
            while self.headers and b"\n\n" in self.buffer:
                block, self.buffer = self.buffer.split(b"\n\n", 1)
                name, data = "message", None
                for line in block.split(b"\n"):
                    if line.startswith(b"event: "):
                        name = line[7:].decode()
                    elif line.startswith(b"data: "):
                        data = json.loads(line[6:])
                if data is not None:
                    return name, data
            if time.monotonic() > deadline or not self._fill(deadline):
                raise TimeoutError(f"no complete event within {timeout} s")

    def wait_for(self, name: str, timeout: float = 5.0) -> Any:
        """The data of the next event called ``name`` (others are skipped)."""
        deadline = time.monotonic() + timeout
        while True:
            got, data = self.next_event(max(0.01, deadline - time.monotonic()))
            if got == name:
                return data

    def close(self) -> None:
        self.sock.close()
