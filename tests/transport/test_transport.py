"""Transport and its links over real loopback sockets: bytes, flags, persistence, deadlines."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable

import pytest
from netutil import exchange_line
from scripted_server import (
    HOST,
    Call,
    Close,
    Connection,
    ReadLine,
    ScriptedServer,
    Send,
    Serve,
    Silence,
    full_backlog,
    reply,
)

from mmkuka._errors import CommunicationError, ProtocolError, ReplyTimeout
from mmkuka._transport import ConnectPolicy, Flags, Transport
from mmkuka.protocol import default_codec

MakeServer = Callable[..., ScriptedServer]
MARGIN_S = 0.5  # issue 2: a failing call returns within its deadline + 0.5 s


def deadline(seconds: float = 2.0) -> float:
    return time.monotonic() + seconds


def refused_port() -> int:
    """A loopback port that refuses connections (bound, never listening)."""
    server = ScriptedServer(listen_delay=3600)  # not started: closed right away
    port: int = server.port
    server.stop()
    return port


def test_per_command_exchange(make_server: MakeServer) -> None:
    server = make_server(reply(b"800,8105\r\n"))
    transport = Transport(HOST, server.port)
    assert exchange_line(transport, b"800,1,1\r\n", deadline()) == b"800,8105"
    assert exchange_line(transport, b"800,1,2\r\n", deadline()) == b"800,8105"
    server.wait_idle()  # the client closed both connections
    assert server.connection_count == 2
    assert [bytes(log.received) for log in server.logs] == [b"800,1,1\r\n", b"800,1,2\r\n"]
    assert all(log.peer_closed for log in server.logs)


def test_persistent_exchange_uses_one_connection(make_server: MakeServer) -> None:
    server = make_server([Serve()])
    transport = Transport(HOST, server.port, persistent=True)
    for i in range(1, 6):
        assert exchange_line(transport, f"802,1,{i}\r\n".encode(), deadline()) == b"802,8101"
    assert server.connection_count == 1
    transport.close()
    transport.close()  # idempotent
    server.wait_idle()
    assert server.logs[0].lines == [f"802,1,{i}".encode() for i in range(1, 6)]
    # After close, the next exchange opens a new connection.
    assert exchange_line(transport, b"805,1,a\r\n", deadline()) == b"805,8104"
    assert server.connection_count == 2
    transport.close()


def test_persistent_reconnects_before_sending_when_the_server_closed(
    make_server: MakeServer,
) -> None:
    server = make_server([*reply(b"800,8105\r\n"), Close()])
    transport = Transport(HOST, server.port, persistent=True)
    for i in range(1, 4):
        assert exchange_line(transport, f"800,1,{i}\r\n".encode(), deadline()) == b"800,8105"
        server.logs[-1].done.wait(5)  # the server has closed its end
    transport.close()
    server.stop()
    # Each request went out exactly once, each on a fresh connection.
    assert [log.lines for log in server.logs] == [[b"800,1,1"], [b"800,1,2"], [b"800,1,3"]]
    assert [bytes(log.received) for log in server.logs] == [
        b"800,1,1\r\n", b"800,1,2\r\n", b"800,1,3\r\n",
    ]  # fmt: skip


def test_persistent_stray_second_reply_is_not_taken_for_the_next_answer(
    make_server: MakeServer,
) -> None:
    flags = Flags()
    server = make_server(
        [ReadLine(), Send(b"800,8105\r\n800,8002\r\n"), Silence()],
        reply(b"800,8003\r\n"),
    )
    transport = Transport(HOST, server.port, persistent=True, flags=flags, recv_flag=30)
    assert exchange_line(transport, b"800,1,1\r\n", deadline()) == b"800,8105"
    assert flags[30]  # a complete record is held, not yet read (KUKA receive flag)
    # The held record is stale: the next exchange reconnects instead of returning it.
    assert exchange_line(transport, b"800,1,2\r\n", deadline()) == b"800,8003"
    assert server.connection_count == 2
    assert not flags[30]
    transport.close()


def test_alive_flag_is_on_exactly_while_connected(make_server: MakeServer) -> None:
    flags = Flags()
    seen: list[tuple[bool, bool]] = []

    def observe(_: Connection) -> None:
        seen.append((flags[20], flags[30]))

    server = make_server([ReadLine(), Call(observe), Send(b"803,8102,1,0,0,0\r\n")])
    transport = Transport(HOST, server.port, flags=flags, alive_flag=20, recv_flag=30)
    assert not flags[20]
    assert exchange_line(transport, b"803,1\r\n", deadline()) == b"803,8102,1,0,0,0"
    assert seen == [(True, False)]
    assert not flags[20] and not flags[30]


def test_flags_are_dropped_on_failure_too(make_server: MakeServer) -> None:
    flags = Flags()
    server = make_server([ReadLine(), Send(b"800,81"), Close()])
    transport = Transport(HOST, server.port, flags=flags, alive_flag=20, recv_flag=30)
    with pytest.raises(ProtocolError):
        exchange_line(transport, b"800,1,1\r\n", deadline())
    assert not flags[20] and not flags[30]


def test_flags_are_kuka_flags() -> None:
    flags = Flags()
    assert not flags[1] and not flags[4096]
    flags[7] = True
    assert flags[7] and "7" in repr(flags)
    flags[7] = False
    assert not flags[7]
    for bad in (0, 4097, -1, True):
        with pytest.raises(IndexError):
            flags[bad]


def test_wire_bytes_are_logged_at_debug(
    make_server: MakeServer, caplog: pytest.LogCaptureFixture
) -> None:
    server = make_server(reply(b"805,8104\r\n"))
    caplog.set_level(logging.DEBUG, logger="mmkuka.wire")
    exchange_line(Transport(HOST, server.port), b"805,1,ert\r\n", deadline())
    wire = [r.getMessage() for r in caplog.records if r.name == "mmkuka.wire"]
    assert len(wire) == 2
    assert wire[0].startswith(f"tx {HOST}:{server.port} #") and wire[0].endswith(
        repr(b"805,1,ert\r\n")
    )
    assert wire[1].startswith("rx ") and wire[1].endswith(repr(b"805,8104\r\n"))
    assert all(r.levelno == logging.DEBUG for r in caplog.records if r.name == "mmkuka.wire")


def test_wire_bytes_are_not_logged_above_debug(
    make_server: MakeServer, caplog: pytest.LogCaptureFixture
) -> None:
    server = make_server(reply(b"805,8104\r\n"))
    caplog.set_level(logging.INFO, logger="mmkuka.wire")
    exchange_line(Transport(HOST, server.port), b"805,1,ert\r\n", deadline())
    assert not [r for r in caplog.records if r.name == "mmkuka.wire"]


def test_observer_sees_every_event_and_cannot_break_the_exchange(
    make_server: MakeServer,
) -> None:
    events: list[tuple[str, bytes]] = []

    def observer(event: str, conn: int, peer: str, data: bytes) -> None:
        assert peer.startswith(HOST)
        events.append((event, data))
        raise RuntimeError("broken trace")

    server = make_server(reply(b"802,8101\r\n"))
    transport = Transport(HOST, server.port, observer=observer)
    assert exchange_line(transport, b"802,1,1\r\n", deadline()) == b"802,8101"
    assert events == [
        ("open", b""), ("tx", b"802,1,1\r\n"), ("rx", b"802,8101\r\n"), ("close", b""),
    ]  # fmt: skip


@pytest.mark.slow
def test_refused_is_a_communication_error_after_retrying_until_connect_timeout() -> None:
    port = refused_port()
    waits: list[float] = []

    def sleep(seconds: float) -> None:
        waits.append(seconds)
        time.sleep(seconds)

    transport = Transport(HOST, port, connect_timeout=0.3, sleep=sleep)
    start = time.monotonic()
    with pytest.raises(CommunicationError, match="Connection refused") as excinfo:
        exchange_line(transport, b"800,1,1\r\n", deadline(5))
    elapsed = time.monotonic() - start
    assert isinstance(excinfo.value, ConnectionError)
    assert not isinstance(excinfo.value, TimeoutError)
    assert 0.25 <= elapsed <= 0.3 + MARGIN_S
    assert len(waits) >= 3  # it did retry ...
    assert sum(waits) <= 0.3  # ... but never slept past the connect window
    assert all(0 <= w <= ConnectPolicy().max_wait_s + ConnectPolicy().jitter_s for w in waits)


@pytest.mark.slow
def test_connect_retries_stop_at_the_call_deadline_even_with_a_fake_sleep() -> None:
    port = refused_port()
    transport = Transport(HOST, port, connect_timeout=60, sleep=lambda s: None)
    start = time.monotonic()
    with pytest.raises(CommunicationError):
        exchange_line(transport, b"800,1,1\r\n", deadline(0.3))
    assert time.monotonic() - start <= 0.3 + MARGIN_S


@pytest.mark.slow
def test_connect_retries_find_a_server_that_comes_up_late(make_server: MakeServer) -> None:
    server = make_server(reply(b"800,8105\r\n"), listen_delay=0.3)
    transport = Transport(HOST, server.port, connect_timeout=3)
    start = time.monotonic()
    assert exchange_line(transport, b"800,1,1\r\n", deadline(3)) == b"800,8105"
    assert time.monotonic() - start >= 0.25
    server.stop()
    assert server.connection_count == 1 and server.lines == [b"800,1,1"]


@pytest.mark.slow
def test_connect_timeout_on_a_full_backlog() -> None:
    with full_backlog() as port:
        transport = Transport(HOST, port, connect_timeout=0.3)
        start = time.monotonic()
        with pytest.raises(ReplyTimeout, match="timed out") as excinfo:
            exchange_line(transport, b"800,1,1\r\n", deadline(5))
        elapsed = time.monotonic() - start
    assert isinstance(excinfo.value, TimeoutError)
    assert 0.25 <= elapsed <= 0.3 + MARGIN_S


@pytest.mark.slow
def test_reply_deadline(make_server: MakeServer) -> None:
    server = make_server([ReadLine(), Silence()])
    transport = Transport(HOST, server.port)
    start = time.monotonic()
    with pytest.raises(ReplyTimeout, match="before the deadline"):
        exchange_line(transport, b"800,1,1\r\n", deadline(0.3))
    assert 0.25 <= time.monotonic() - start <= 0.3 + MARGIN_S


def test_expired_deadline_sends_nothing(make_server: MakeServer) -> None:
    server = make_server([Silence()])
    transport = Transport(HOST, server.port)
    with pytest.raises(ReplyTimeout):
        exchange_line(transport, b"800,1,1\r\n", time.monotonic() - 1)
    server.stop()
    assert server.received == b""


def test_closed_link_refuses_to_send(make_server: MakeServer) -> None:
    server = make_server([Silence()])
    transport = Transport(HOST, server.port)
    with transport.link(deadline()) as link:
        assert not link.closed and link.reusable()
        link.close()
        link.close()
        assert link.closed and not link.reusable()
        request = default_codec().request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1})
        with pytest.raises(CommunicationError, match="is closed"):
            link.exchange(request, deadline())


@pytest.mark.slow
def test_refused_is_reported_as_refused_when_time_runs_out_between_attempts() -> None:
    # A sleep that overshoots (a loaded machine) starts the next attempt after the
    # deadline: the reason is still the refusal, not a connect timeout.
    port = refused_port()
    transport = Transport(HOST, port, connect_timeout=0.2, sleep=lambda s: time.sleep(s + 0.1))
    with pytest.raises(CommunicationError, match="Connection refused") as excinfo:
        exchange_line(transport, b"800,1,1\r\n", deadline(5))
    assert not isinstance(excinfo.value, ReplyTimeout)
    assert isinstance(excinfo.value.__cause__, ConnectionRefusedError)


def test_refused_with_a_connect_window_too_short_to_retry() -> None:
    port = refused_port()
    transport = Transport(HOST, port, connect_timeout=0.001)
    for _ in range(20):
        with pytest.raises(CommunicationError, match="Connection refused") as excinfo:
            exchange_line(transport, b"800,1,1\r\n", deadline(5))
        assert isinstance(excinfo.value.__cause__, ConnectionRefusedError)


def test_scripted_server_records_bytes_and_stops_promptly() -> None:
    """The test server itself: exact bytes recorded, counters, prompt and clean stop."""
    server = ScriptedServer([ReadLine(), Silence()]).start()
    with socket.create_connection((HOST, server.port), timeout=2) as client:
        client.sendall(b"800,1,1\r\nextra")
        server.wait_connections(1)
        end = time.monotonic() + 2
        while server.request_count < 1 and time.monotonic() < end:
            time.sleep(0.01)
        start = time.monotonic()
        server.stop()
        assert time.monotonic() - start < 1.0
        assert client.recv(16) == b""  # the server closed its end
    assert server.connection_count == 1 and server.request_count == 1
    assert server.lines == [b"800,1,1"]
    assert server.received.startswith(b"800,1,1\r\n")
    assert not [t for t in threading.enumerate() if t.name.startswith("scripted-")]
