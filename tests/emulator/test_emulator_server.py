"""The emulator's server: lifetime, leaks, limits, and hostile or slow clients.

127.0.0.1 and port 0 only. Waits are bounded; no assert depends on fine timing.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from netutil import closed_by_peer, wait_for

from mmkuka.emulator import Emulator, cell_from_mapping
from mmkuka.emulator import _server as server

HOST = "127.0.0.1"
START = b"801,1,p,,1,0,0,0,0,0,0,0,0\r\n"
HAS_PROC_FD = os.path.isdir("/proc/self/fd")


def one(port: int, line: bytes, timeout: float = 5.0) -> bytes:
    with socket.create_connection((HOST, port), timeout=timeout) as sock:
        sock.sendall(line)
        got = b""
        while not got.endswith(b"\r\n"):
            chunk = sock.recv(4096)
            assert chunk, f"closed after {got!r}"
            got += chunk
        return got


def counts() -> tuple[int, int]:
    return threading.active_count(), len(os.listdir("/proc/self/fd"))


@pytest.fixture
def emu() -> Iterator[Emulator]:
    with Emulator(host=HOST) as emulator:
        yield emulator


# -- lifetime --------------------------------------------------------------------------


@pytest.mark.skipif(not HAS_PROC_FD, reason="needs /proc/self/fd")
def test_start_stop_leaves_no_threads_or_fds(tmp_path: Path) -> None:
    before = counts()
    for round_ in range(3):
        emulator = Emulator(host=HOST, log=tmp_path / f"log{round_}.jsonl")
        emulator.start()
        assert counts()[0] == before[0] + 1
        port = emulator.port
        assert one(port, b"800,1,1\r\n") == b"800,8105\r\n"
        emulator.inject("MSR_End_Measure", "no_reply")
        # Left open across stop(): an idle client, a half request, an unanswered one.
        idle = socket.create_connection((HOST, port), timeout=5)
        half = socket.create_connection((HOST, port), timeout=5)
        half.sendall(b"801,1,p")
        waiting = socket.create_connection((HOST, port), timeout=5)
        waiting.sendall(b"803,1\r\n")
        assert wait_for(lambda e=emulator: len(e.exchanges) == 2)  # type: ignore[misc]
        emulator.stop()
        assert not emulator.running
        for sock in (idle, half, waiting):
            assert closed_by_peer(sock)
            sock.close()
    assert wait_for(lambda: counts() == before, timeout=3.0), (counts(), before)


def test_stop_is_idempotent_and_start_twice_is_refused() -> None:
    emulator = Emulator(host=HOST)
    emulator.stop()  # never started: nothing to do
    emulator.start()
    with pytest.raises(RuntimeError, match="already started"):
        emulator.start()
    emulator.stop()
    emulator.stop()
    assert not emulator.running
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection((HOST, emulator.port), timeout=2).close()


def test_address_and_repr(emu: Emulator) -> None:
    assert emu.host == HOST and emu.port > 0 and emu.address == (HOST, emu.port)
    assert f"{HOST}:{emu.port}" in repr(emu) and "running" in repr(emu)


def test_port_in_use_raises_oserror_and_leaves_no_thread() -> None:
    before = threading.active_count()
    with socket.create_server((HOST, 0)) as taken:
        emulator = Emulator(host=HOST, port=taken.getsockname()[1])
        with pytest.raises(OSError) as info:
            emulator.start()
        assert info.value.errno == errno.EADDRINUSE
    assert not emulator.running and threading.active_count() == before


def test_is_loopback() -> None:
    for address in ("127.0.0.1", "127.1.2.3", "::1"):
        assert server.is_loopback(address)
    for address in ("0.0.0.0", "::", "203.0.113.5", "not-an-ip"):
        assert not server.is_loopback(address)


def test_non_loopback_bind_logs_a_warning(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    # Pretend 127.0.0.1 is public rather than really exposing a port.
    monkeypatch.setattr(server, "is_loopback", lambda address: False)
    with caplog.at_level(logging.WARNING, logger="mmkuka.emulator"), Emulator(host=HOST):
        pass
    assert any("not a loopback address" in r.getMessage() for r in caplog.records)


# -- limits ----------------------------------------------------------------------------


def test_request_over_the_buffer_limit_closes_that_connection_only() -> None:
    with Emulator(host=HOST, buffer_limit=1000) as emulator:
        with socket.create_connection((HOST, emulator.port), timeout=5) as sock:
            sock.sendall(b"8" * 1500)
            assert closed_by_peer(sock)
        assert one(emulator.port, b"800,1,1\r\n") == b"800,8105\r\n"
        # A request just under the limit is still answered (8002: it is nonsense).
        assert one(emulator.port, b"9" * 990 + b"\r\n") == b"0,8002\r\n"


def test_each_connection_starts_clean_after_others_ended(emu: Emulator) -> None:
    """Connections one after another (a robot's connection per command) start with
    nothing of the one before: no held bytes, their own id and peer, their own end."""
    ports = []
    for _ in range(3):
        with socket.create_connection((HOST, emu.port), timeout=5) as sock:
            ports.append(sock.getsockname()[1])
            sock.sendall(b"800,1,1\r\n802,")  # a reply, then a record cut by the close
            assert sock.recv(100) == b"800,8105\r\n"
        assert wait_for(lambda: emu.connections == 0)
        with socket.create_connection((HOST, emu.port), timeout=5) as sock:
            ports.append(sock.getsockname()[1])
            sock.sendall(b"800,1,1\r\n")  # not "802,800,1,1": the cut record is gone
            assert sock.recv(100) == b"800,8105\r\n"
            sock.shutdown(socket.SHUT_WR)
            assert sock.recv(100) == b""  # closed after the client's end, as a new one
        assert wait_for(lambda: emu.connections == 0)
    exchanges = emu.exchanges
    assert [x.request for x in exchanges] == [b"800,1,1"] * 6
    assert [x.conn for x in exchanges] == sorted({x.conn for x in exchanges})  # one each
    assert [x.peer for x in exchanges] == [f"{HOST}:{port}" for port in ports]


def test_default_buffer_limit_is_64_kib(emu: Emulator) -> None:
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"1" * 70_000)
        assert closed_by_peer(sock)
    assert emu.buffer_limit == 65536


@pytest.mark.slow
def test_idle_connection_is_closed_after_the_idle_timeout() -> None:
    with Emulator(host=HOST, idle_timeout=0.3) as emulator:
        with socket.create_connection((HOST, emulator.port), timeout=5) as sock:
            start = time.monotonic()
            assert closed_by_peer(sock, timeout=5)
            assert time.monotonic() - start >= 0.2
        # Idle after a request on a persistent connection, too.
        with socket.create_connection((HOST, emulator.port), timeout=5) as sock:
            sock.sendall(b"800,1,1\r\n")
            assert sock.recv(100) == b"800,8105\r\n"
            assert closed_by_peer(sock, timeout=5)


def test_connections_over_the_limit_are_closed_at_once() -> None:
    with Emulator(host=HOST, max_connections=3) as emulator:
        held = [socket.create_connection((HOST, emulator.port), timeout=5) for _ in range(3)]
        try:
            for sock in held:  # each is being served
                sock.sendall(b"800,1,1\r\n")
                assert sock.recv(100) == b"800,8105\r\n"
            assert emulator.connections == 3
            with socket.create_connection((HOST, emulator.port), timeout=5) as extra:
                extra.sendall(b"800,1,1\r\n")
                assert closed_by_peer(extra)
            held.pop().close()
            assert wait_for(lambda: emulator.connections == 2)
            assert one(emulator.port, b"800,1,1\r\n") == b"800,8105\r\n"
        finally:
            for sock in held:
                sock.close()


def test_exchanges_and_history_are_bounded() -> None:
    with Emulator(host=HOST, max_exchanges=5, max_history=3) as emulator:
        for n in range(5):
            one(emulator.port, b"801,1,p,S%d,1,0,0,0,0,0,0,0,0\r\n" % n)
            one(emulator.port, b"803,1\r\n")
        assert len(emulator.exchanges) == 5
        assert emulator.exchanges[-1].request == b"803,1"
        assert [r.sn for r in emulator.history] == ["S2", "S3", "S4"]
        assert one(emulator.port, b"805,1,S0\r\n") == b"805,8004\r\n"  # dropped
        assert one(emulator.port, b"805,1,S4\r\n") == b"805,8104\r\n"


# -- hostile and slow clients ----------------------------------------------------------


@pytest.mark.slow
def test_slow_and_hostile_clients_do_not_block_others(emu: Emulator) -> None:
    port = emu.port
    emu.inject("MSR_SW_PROJ", "no_reply", part=9)
    with contextlib.ExitStack() as stack:
        # 1. waits forever for a reply that never comes
        waiting = stack.enter_context(socket.create_connection((HOST, port), timeout=5))
        waiting.sendall(b"800,9,1\r\n")
        # 2. sends half a request and stops
        half = stack.enter_context(socket.create_connection((HOST, port), timeout=5))
        half.sendall(b"800,1")
        # 3. floods pipelined requests and never reads a reply
        flood = stack.enter_context(socket.create_connection((HOST, port), timeout=5))
        flood.setblocking(False)
        sent = 0
        with contextlib.suppress(BlockingIOError):
            for _ in range(2000):  # bounded; stops as soon as the buffers are full
                sent += flood.send(b"800,1,1\r\n" * 1000)
        assert sent > 0
        # 4. trickles a request one byte at a time
        trickle = stack.enter_context(socket.create_connection((HOST, port), timeout=5))
        trickle.sendall(b"80")
        # Everyone else is still served, on new connections and on a persistent one.
        for _ in range(20):
            assert one(port, b"800,1,2\r\n") == b"800,8105\r\n"
        trickle.sendall(b"0,1,1\r\n")
        assert trickle.recv(100) == b"800,8105\r\n"
        waiting.settimeout(0.2)
        with pytest.raises(TimeoutError):
            waiting.recv(100)


def test_garbage_bytes_get_8002_and_the_server_stays_up(emu: Emulator) -> None:
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"\x00\xff\xfe,\x80\r\n\x00\x00\x00\n\t \r\n")
        assert sock.recv(100) == b"0,8002\r\n"
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"\x00" * 100)  # only padding, then close
    assert one(emu.port, b"800,1,1\r\n") == b"800,8105\r\n"


def test_client_reset_mid_request_is_harmless(emu: Emulator) -> None:
    sock = socket.create_connection((HOST, emu.port), timeout=5)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    sock.sendall(b"801,1,p,,")
    sock.close()  # RST with linger 0
    assert one(emu.port, b"800,1,1\r\n") == b"800,8105\r\n"


def test_a_bug_in_a_handler_costs_one_connection_not_the_server(
    emu: Emulator, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def broken(request: object) -> tuple[int, dict[str, object]]:
        raise RuntimeError("boom")

    monkeypatch.setattr(emu.state, "handle", broken)
    with caplog.at_level(logging.ERROR, logger="mmkuka.emulator"):
        with socket.create_connection((HOST, emu.port), timeout=5) as sock:
            sock.sendall(b"800,1,1\r\n")
            assert closed_by_peer(sock)
    assert any("failed" in r.getMessage() for r in caplog.records)
    monkeypatch.undo()
    assert one(emu.port, b"800,1,1\r\n") == b"800,8105\r\n"


def test_state_is_shared_across_concurrent_connections(emu: Emulator) -> None:
    # Part 1's task opened on one connection is measured and closed on others.
    with socket.create_connection((HOST, emu.port), timeout=5) as a:
        a.sendall(START)
        assert a.recv(100) == b"801,8100,0\r\n"
        with socket.create_connection((HOST, emu.port), timeout=5) as b:
            b.sendall(b"802,1,1\r\n")
            assert b.recv(100) == b"802,8101\r\n"
        assert one(emu.port, b"803,1\r\n") == b"803,8102,1,0,0,0\r\n"
    assert emu.history[0].features == (1,)


@pytest.mark.slow
def test_delays_from_the_cell_delay_that_routine_only() -> None:
    data = {"delays": {"MSR_End_Measure": 0.3}, "parts": {"1": {}}}
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        start = time.monotonic()
        assert one(emulator.port, START) == b"801,8100,0\r\n"
        assert one(emulator.port, b"803,1\r\n") == b"803,8102,1,0,0,0\r\n"
        assert time.monotonic() - start >= 0.25
