"""Stopping the emulator with connections open is silent (no asyncio callback traceback).

On Python 3.11 a connection task that ended cancelled made the StreamReaderProtocol's
done-callback call ``task.exception()``, which raised and was logged by the loop as
"Exception in callback ... CancelledError". Loopback only; every wait bounded.
"""

from __future__ import annotations

import logging
import socket
from pathlib import Path

import pytest

from mmkuka._trace import read_trace
from mmkuka.emulator._server import Emulator

HOST = "127.0.0.1"


def _exchange(port: int) -> socket.socket:
    """A connection that has had one exchange and now sits idle (its task waits to read)."""
    sock = socket.create_connection((HOST, port), timeout=10)
    sock.sendall(b"800,1,1\r\n")
    reply = b""
    while not reply.endswith(b"\r\n"):
        chunk = sock.recv(64)
        assert chunk, reply
        reply += chunk
    assert reply == b"800,8105\r\n"
    return sock


def _loud(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [
        f"{r.name}: {r.getMessage()}"
        for r in caplog.records
        if r.levelno >= logging.WARNING and (r.name == "asyncio" or r.exc_info is not None)
    ]


def test_stop_with_open_connections_logs_nothing(
    caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    log = tmp_path / "emulator.jsonl"
    socks: list[socket.socket] = []
    try:
        with caplog.at_level(logging.DEBUG):
            emulator = Emulator(log=log).start()
            try:
                socks = [_exchange(emulator.port) for _ in range(3)]
                # One connection mid-request, one that never sent a byte.
                half = socket.create_connection((HOST, emulator.port), timeout=10)
                socks.append(half)
                half.sendall(b"800,1")
                socks.append(socket.create_connection((HOST, emulator.port), timeout=10))
                # The last two are served once their tasks have started: an exchange on
                # a fresh connection proves every earlier accept has been handled.
                socks.append(_exchange(emulator.port))
            finally:
                emulator.stop()
        assert not emulator.running
        assert _loud(caplog) == []
        closes = [r for r in read_trace(log) if r["dir"] == "close"]
        assert len(closes) == len(socks)
        assert {r["note"] for r in closes} == {"emulator stopped"}
    finally:
        for sock in socks:
            sock.close()
