"""The client rows of the README's failure table, for ``mmkuka.aio``: the fault matrix
of tests/transport/test_faults.py (shared: tests/fault_matrix.py), no double send,
connect retries bounded by the deadline, and a fuzzed reply stream.

Every async routine returns what the sync one returns for the same fault, within
``Time_Out + MARGIN_S``, and never raises for a communication failure.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import pytest
from aioutil import async_session, run
from fault_matrix import (
    AFTER_SEND,
    AFTER_SEND_TIME_OUT_S,
    BANNER_SCRIPT,
    END_REQUEST,
    FAIL_OUT,
    FAST_FAULTS,
    FAULTS,
    MARGIN_S,
    OK_OUT,
    OK_REPLY,
    TIME_OUT_S,
    Fault,
    assert_banner_refused,
    hold_at_open,
    target,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from scripted_server import (
    HOST,
    Action,
    Close,
    ReadLine,
    ScriptedServer,
    Send,
    SendSplit,
    Serve,
    Silence,
    Sleep,
    full_backlog,
    reply,
)

from mmkuka import CommunicationError, FailedCount, ReplyTimeout
from mmkuka._transport import Transport
from mmkuka.aio import AsyncClient, AsyncKrlSession
from mmkuka.protocol import Reply, default_codec

MakeServer = Callable[..., ScriptedServer]


@pytest.mark.parametrize("fault", FAULTS, ids=[f.name for f in FAULTS])
def test_fault(fault: Fault, make_server: MakeServer) -> None:
    with target(fault, make_server) as port:
        session = async_session(port, time_out=TIME_OUT_S)

        async def body() -> tuple[object, float]:
            start = time.monotonic()
            out = await session.MSR_End_Measure(1)  # never raises
            return out, time.monotonic() - start

        out, elapsed = run(body())
    error = session.last_error
    assert elapsed <= TIME_OUT_S + MARGIN_S, elapsed
    assert out == fault.out
    if fault.error is None:
        assert error is None
    else:
        assert type(error) is fault.error, repr(error)
        assert fault.why in str(error)
    assert session.flags[20] is False and session.flags[30] is False


def test_split_at_each_single_position(make_server: MakeServer) -> None:
    cuts = range(1, len(OK_REPLY))
    server = make_server(*[[ReadLine(), SendSplit(OK_REPLY, [cut], pause=0.01)] for cut in cuts])
    session = async_session(server.port, time_out=TIME_OUT_S)

    async def body() -> None:
        for cut in cuts:
            start = time.monotonic()
            assert await session.MSR_End_Measure(1) == OK_OUT, (cut, session.last_error)
            assert time.monotonic() - start <= TIME_OUT_S + MARGIN_S

    run(body())


def test_connect_timeout_shorter_than_time_out() -> None:
    with full_backlog() as port:
        session = async_session(port, time_out=2.0, connect_timeout_s=0.3)

        async def body() -> tuple[int, float]:
            start = time.monotonic()
            return await session.MSR_SW_PROJ(1, 1), time.monotonic() - start

        status, elapsed = run(body())
    assert status == -99
    assert 0.25 <= elapsed <= 0.3 + MARGIN_S
    assert isinstance(session.last_error, ReplyTimeout)
    assert "timed out" in str(session.last_error)


def test_every_routine_survives_every_fast_fault(make_server: MakeServer) -> None:
    scripts = [f.script for f in FAULTS if f.name in FAST_FAULTS]
    assert len(scripts) == len(FAST_FAULTS)
    expected = [-99, (0, -99), -99, FAIL_OUT, -99, -99]
    for script in scripts:
        server = make_server(script)
        session = async_session(server.port, time_out=TIME_OUT_S)

        async def body(s: AsyncKrlSession = session) -> list[object]:
            results: list[object] = []
            for call in (
                s.MSR_SW_PROJ(1, 1),
                s.MSR_Start_Measure(1, "a", "b"),
                s.MSR_Measure_Feature(1, 1),
                s.MSR_End_Measure(1),
                s.MSR_Set_Piece_Info(1, "a"),
                s.MSR_View_Piece_Data(1, "a"),
            ):
                start = time.monotonic()
                results.append(await call)
                assert time.monotonic() - start <= TIME_OUT_S + MARGIN_S
                assert isinstance(s.last_error, CommunicationError)
            return results

        assert run(body()) == expected, script


# -- a command is never sent twice ------------------------------------------------------


@pytest.mark.parametrize("persistent", [False, True], ids=["per-command", "persistent"])
@pytest.mark.parametrize(("name", "script"), AFTER_SEND, ids=[a[0] for a in AFTER_SEND])
def test_a_failed_request_is_not_resent(
    name: str, script: list[Action], persistent: bool, make_server: MakeServer
) -> None:
    server = make_server(script, [Serve()])
    session = async_session(server.port, time_out=AFTER_SEND_TIME_OUT_S, persistent=persistent)

    async def body() -> None:
        assert await session.MSR_End_Measure(1) == FAIL_OUT
        assert isinstance(session.last_error, CommunicationError)
        await asyncio.sleep(0.1)  # room for a (wrong) late retry to show up
        assert await session.MSR_End_Measure(2) == (1, FailedCount([0, 0, 0]), 8102)
        await session.close()

    run(body())
    server.stop()
    assert server.connection_count == 2
    assert [bytes(log.received) for log in server.logs] == [END_REQUEST, b"803,2\r\n"]


def test_retries_until_the_server_comes_up_then_sends_once(make_server: MakeServer) -> None:
    server = make_server(reply(b"801,8100,0\r\n"), listen_delay=0.4)
    session = async_session(server.port, time_out=3)
    assert run(session.MSR_Start_Measure(1, "P", "S")) == (0, 8100)
    server.stop()
    assert server.connection_count == 1
    assert server.received == b"801,1,P,S,0,0,0,0,0,0,0,0,0\r\n"


def test_connect_retries_stop_at_the_deadline(make_server: MakeServer) -> None:
    server = make_server(reply(b"801,8100,0\r\n"), listen_delay=0.6)
    session = async_session(server.port, time_out=AFTER_SEND_TIME_OUT_S)

    async def body() -> None:
        start = time.monotonic()
        assert await session.MSR_Start_Measure(1, "P", "S") == (0, -99)
        assert time.monotonic() - start <= AFTER_SEND_TIME_OUT_S + 0.2
        assert "refused" in str(session.last_error)
        await asyncio.sleep(max(0.0, start + 1.0 - time.monotonic()))

    run(body())
    server.stop()
    assert server.connection_count == 0 and server.received == b""


def test_connect_retries_honour_the_xml_connect_timeout(make_server: MakeServer) -> None:
    server = make_server(reply(b"800,8105\r\n"), listen_delay=0.6)
    session = async_session(server.port, time_out=3, connect_timeout_s=0.2)

    async def body() -> None:
        start = time.monotonic()
        assert await session.MSR_SW_PROJ(1, 1) == -99
        assert time.monotonic() - start <= 0.2 + 0.2
        await asyncio.sleep(max(0.0, start + 1.0 - time.monotonic()))

    run(body())
    server.stop()
    assert server.connection_count == 0


def test_injected_sleep_bounds_the_retry_schedule() -> None:
    from mmkuka._aio_transport import AsyncTransport

    server = ScriptedServer(listen_delay=3600)  # bound, never listening: refuses
    port = server.port
    server.stop()
    waits: list[float] = []

    async def sleep(seconds: float) -> None:
        waits.append(seconds)
        await asyncio.sleep(seconds)

    transport = AsyncTransport(Transport(HOST, port, connect_timeout=0.5), sleep=sleep)
    request = default_codec().request("MSR_End_Measure", {"Robot_ID": 1})

    async def body() -> float:
        start = time.monotonic()
        with pytest.raises(CommunicationError, match="refused"):
            await transport.exchange(request, time.monotonic() + 0.4)
        return time.monotonic() - start

    assert run(body()) <= 0.4 + 0.2
    assert waits and sum(waits) <= 0.4
    assert 0.02 <= waits[0] <= 0.04 + 0.001  # back-off from 20 ms (+ <= 20 ms jitter)
    assert len(waits) < 20


def test_two_routines_never_share_a_reply(make_server: MakeServer) -> None:
    t = AFTER_SEND_TIME_OUT_S
    server = make_server(
        [ReadLine(), Sleep(t + 0.1), Send(b"800,8003\r\n"), Silence()], reply(b"800,8105\r\n")
    )
    session = async_session(server.port, time_out=t, persistent=True)

    async def body() -> None:
        assert await session.MSR_SW_PROJ(1, 1) == -99
        await asyncio.sleep(0.2)
        assert await session.MSR_SW_PROJ(1, 2) == 8105
        await session.close()

    run(body())
    server.stop()
    assert [log.lines for log in server.logs] == [[b"800,1,1"], [b"800,1,2"]]


def test_persistent_server_closing_after_each_reply(make_server: MakeServer) -> None:
    server = make_server([*reply(b"802,8101\r\n"), Close()])
    session = async_session(server.port, time_out=2, persistent=True)

    async def body() -> None:
        for i in range(1, 11):
            assert await session.MSR_Measure_Feature(1, i) == 8101, session.last_error
            await asyncio.to_thread(server.logs[-1].done.wait, 5)  # reconnect next
        await session.close()

    run(body())
    server.stop()
    assert server.connection_count == 10


def test_a_routine_queued_behind_a_busy_one_gives_minus_99_at_its_own_deadline(
    make_server: MakeServer,
) -> None:
    """Two tasks share a session: the second waits for the lock within its Time_Out."""
    server = make_server([ReadLine(), Sleep(1.0), Send(b"802,8101\r\n")], [Serve()])
    session = async_session(server.port, time_out=1.5)

    async def body() -> None:
        slow = asyncio.create_task(session.MSR_Measure_Feature(1, 1))
        await asyncio.sleep(0.1)  # the slow one holds the session now
        session.time_out = 0.3
        start = time.monotonic()
        assert await session.MSR_Measure_Feature(1, 2) == -99
        elapsed = time.monotonic() - start
        assert 0.25 <= elapsed <= 0.3 + MARGIN_S
        assert isinstance(session.last_error, ReplyTimeout)
        assert "still running at the deadline" in str(session.last_error)
        assert await slow == 8101  # the first one was not disturbed

    run(body())
    server.stop()
    assert server.lines == [b"802,1,1"]  # the queued one sent nothing


# -- arbitrary bytes in arbitrary chunks ------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    data=st.binary(max_size=60) | st.sampled_from([OK_REPLY, b"803,8005\r\n"]),
    cuts=st.lists(st.integers(1, 59), max_size=4),
)
def test_any_reply_stream_gives_a_reply_or_a_communication_error(
    data: bytes, cuts: list[int]
) -> None:
    with ScriptedServer([ReadLine(), SendSplit(data, cuts, pause=0.001), Close()]) as server:

        async def body() -> None:
            async with AsyncClient(host=HOST, port=server.port, timeout=1) as client:
                try:
                    result = await client.request("MSR_End_Measure", {"Robot_ID": 1})
                except CommunicationError:
                    return
                assert isinstance(result, Reply) and result.routine == "MSR_End_Measure"

        run(body())


def test_a_banner_before_the_request_is_refused_and_nothing_is_sent(
    make_server: MakeServer,
) -> None:
    """The async counterpart of tests/client/test_untrusted_replies.py's banner case."""
    server = make_server(BANNER_SCRIPT)

    async def body() -> tuple[object, BaseException | None]:
        from mmkuka.aio import MM_Init_Socket

        session = await MM_Init_Socket(
            "XML_Kuka_MSR", 20, 30, 1.0, host=HOST, port=server.port, observer=hold_at_open
        )
        try:
            return tuple(await session.MSR_End_Measure(1)), session.last_error
        finally:
            await session.close()

    out, error = run(body())
    assert out == FAIL_OUT
    assert_banner_refused(error)
    time.sleep(0.1)
    assert server.lines == []  # the measurement command never went out
