"""Issue 6 item 3: a measurement command is never executed twice.

The scripted server counts connections and request lines; after each scenario it is
stopped (so late or queued connections are counted too) and must have seen each request
exactly once. Connect retries must stop at the deadline: nothing reaches a server that
comes up after the routine has returned.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest
from fault_matrix import AFTER_SEND, AFTER_SEND_TIME_OUT_S, END_REQUEST
from netutil import exchange_line
from scripted_server import (
    HOST,
    Action,
    Close,
    ReadLine,
    ScriptedServer,
    Send,
    Serve,
    Silence,
    Sleep,
    reply,
)

from mmkuka import FailedCount
from mmkuka._errors import CommunicationError
from mmkuka._krl import KrlSession
from mmkuka._transport import Transport

MakeServer = Callable[..., ScriptedServer]
MakeSession = Callable[..., KrlSession]
TIME_OUT_S = AFTER_SEND_TIME_OUT_S


@pytest.mark.parametrize("persistent", [False, True], ids=["per-command", "persistent"])
@pytest.mark.parametrize(("name", "script"), AFTER_SEND, ids=[a[0] for a in AFTER_SEND])
@pytest.mark.slow
def test_a_failed_request_is_not_resent(
    name: str,
    script: list[Action],
    persistent: bool,
    make_server: MakeServer,
    make_session: MakeSession,
) -> None:
    server = make_server(script, [Serve()])
    session = make_session(server.port, time_out=TIME_OUT_S, persistent=persistent)
    assert session.MSR_End_Measure(1) == (0, FailedCount([0, 0, 0]), -99)
    assert isinstance(session.last_error, CommunicationError)
    time.sleep(0.1)  # room for a (wrong) late retry to show up
    # The next call is a new request on a new connection, and is sent once too.
    assert session.MSR_End_Measure(2) == (1, FailedCount([0, 0, 0]), 8102)
    session.close()
    server.stop()
    assert server.connection_count == 2
    assert [bytes(log.received) for log in server.logs] == [END_REQUEST, b"803,2\r\n"]


def test_persistent_server_closing_after_each_reply(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    server = make_server([*reply(b"802,8101\r\n"), Close()])
    session = make_session(server.port, time_out=2, persistent=True)
    for i in range(1, 21):
        assert session.MSR_Measure_Feature(1, i) == 8101, session.last_error
        server.logs[-1].done.wait(5)  # the server closed: the next call must reconnect
    session.close()
    server.stop()
    assert server.connection_count == 20
    assert [bytes(log.received) for log in server.logs] == [
        f"802,1,{i}\r\n".encode() for i in range(1, 21)
    ]


def test_persistent_connection_kept_when_healthy(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    server = make_server([Serve()])
    session = make_session(server.port, time_out=2, persistent=True)
    for i in range(1, 51):
        assert session.MSR_Measure_Feature(1, i) == 8101
    session.close()
    server.stop()
    assert server.connection_count == 1
    assert server.received == b"".join(f"802,1,{i}\r\n".encode() for i in range(1, 51))


@pytest.mark.slow
def test_retries_until_the_server_comes_up_then_sends_once(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    server = make_server(reply(b"801,8100,0\r\n"), listen_delay=0.4)
    session = make_session(server.port, time_out=3)
    assert session.MSR_Start_Measure(1, "P", "S") == (0, 8100)
    server.stop()
    assert server.connection_count == 1
    assert server.received == b"801,1,P,S,0,0,0,0,0,0,0,0,0\r\n"


@pytest.mark.slow
def test_connect_retries_stop_at_the_deadline(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    # Refused until 0.6 s; the routine's deadline is 0.3 s. Once the routine returned,
    # nothing may keep trying: the server, listening from 0.6 s, sees nothing.
    server = make_server(reply(b"801,8100,0\r\n"), listen_delay=0.6)
    session = make_session(server.port, time_out=TIME_OUT_S)
    start = time.monotonic()
    assert session.MSR_Start_Measure(1, "P", "S") == (0, -99)
    assert time.monotonic() - start <= TIME_OUT_S + 0.2
    assert "refused" in str(session.last_error)
    time.sleep(max(0.0, start + 1.0 - time.monotonic()))
    server.stop()
    assert server.connection_count == 0 and server.received == b""


@pytest.mark.slow
def test_connect_retries_honour_the_xml_connect_timeout(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    server = make_server(reply(b"800,8105\r\n"), listen_delay=0.6)
    session = make_session(server.port, time_out=3, connect_timeout_s=0.2)
    start = time.monotonic()
    assert session.MSR_SW_PROJ(1, 1) == -99
    assert time.monotonic() - start <= 0.2 + 0.2
    time.sleep(max(0.0, start + 1.0 - time.monotonic()))
    server.stop()
    assert server.connection_count == 0


@pytest.mark.slow
def test_injected_sleep_bounds_the_retry_schedule() -> None:
    server = ScriptedServer(listen_delay=3600)  # bound, never listening: refuses
    port = server.port
    server.stop()
    waits: list[float] = []

    def sleep(seconds: float) -> None:
        waits.append(seconds)
        time.sleep(seconds)

    transport = Transport(HOST, port, connect_timeout=0.5, sleep=sleep)
    start = time.monotonic()
    with pytest.raises(CommunicationError):
        exchange_line(transport, END_REQUEST, time.monotonic() + 0.4)
    elapsed = time.monotonic() - start
    assert elapsed <= 0.4 + 0.2
    assert waits and sum(waits) <= 0.4
    # Exponential back-off from 20 ms (plus <= 20 ms jitter), never past the window.
    assert 0.02 <= waits[0] <= 0.04 + 0.001
    assert len(waits) < 20


@pytest.mark.slow
def test_two_routines_never_share_a_reply(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    # The first reply arrives only after the first routine gave up; in persistent mode
    # the failed connection is dropped, so the late reply cannot answer the second.
    server = make_server(
        [ReadLine(), Sleep(TIME_OUT_S + 0.1), Send(b"800,8003\r\n"), Silence()],
        reply(b"800,8105\r\n"),
    )
    session = make_session(server.port, time_out=TIME_OUT_S, persistent=True)
    assert session.MSR_SW_PROJ(1, 1) == -99
    time.sleep(0.2)
    assert session.MSR_SW_PROJ(1, 2) == 8105
    session.close()
    server.stop()
    assert [log.lines for log in server.logs] == [[b"800,1,1"], [b"800,1,2"]]
