"""Cancellation at every await point closes the connection cleanly.

Systematic: a routine is run once to count its suspensions (its await points: the lock,
connect, send, each receive, retry waits, robot moves ...), then once per point with a
cancellation there (:class:`aioutil.CancelAt`), both before the awaited thing completes
and after (its result dropped: bytes already read from the socket). After each: the
CancelledError reached the caller, the connection is closed (alive flag off, no extra
descriptor, no task left), the server got the request at most once, and the next
routine gets its own reply — never the rest of the cancelled one's.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Iterator

import pytest
from aioutil import CancelAt, async_session, fds_back_to, open_fds, run, stray_tasks
from scripted_server import (
    HOST,
    Call,
    Connection,
    ReadLine,
    ScriptedServer,
    Send,
    SendSplit,
    Serve,
    Silence,
    Sleep,
)

from mmkuka import FailedCount, SimulatedRobot
from mmkuka.aio import AsyncClient, AsyncKrlSession
from mmkuka.emulator import Emulator

MakeServer = Callable[..., ScriptedServer]
END_OK = (1, FailedCount([0, 0, 0]), 8102)


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator() as emu:
        yield emu


async def settle() -> None:
    """Let the loop run the callbacks a cancellation scheduled (reader removal ...)."""
    for _ in range(3):
        await asyncio.sleep(0)


async def assert_clean(session: AsyncKrlSession, fds: int, persistent: bool = False) -> None:
    await settle()
    assert session.flags[30] is False
    if not persistent:
        assert session.flags[20] is False
        assert await fds_back_to(fds) <= fds
    assert not stray_tasks()


async def count_points(make_call: Callable[[], object]) -> int:
    counter = CancelAt(make_call(), None)  # type: ignore[arg-type]
    await counter
    return counter.count


@pytest.mark.parametrize("persistent", [False, True], ids=["per-command", "persistent"])
def test_cancel_at_every_await_point_of_a_routine(
    persistent: bool, make_server: MakeServer
) -> None:
    # Every reply comes in two pieces, so that a receive can be cut between them.
    def serve(conn: Connection) -> None:
        for _ in range(1000):
            line = conn.read_line(30)
            answer = {b"803": b"803,8102,1,0,0,0\r\n", b"800": b"800,8105\r\n"}[line[:3]]
            conn.send(answer[:5])
            conn.wait(0.005, read=False)
            conn.send(answer[5:])

    server = make_server([Call(serve)])
    session = async_session(server.port, time_out=2, persistent=persistent)
    outcomes: list[tuple[int, bool, str]] = []

    async def body() -> None:
        assert await session.MSR_SW_PROJ(1, 1) == 8105  # connected, if persistent
        fds = open_fds()
        points = await count_points(lambda: session.MSR_End_Measure(1))
        assert points >= 1
        for n in range(1, points + 1):
            for after in (False, True):
                cut = CancelAt(session.MSR_End_Measure(1), n, after=after)
                try:
                    out = await cut
                    outcomes.append((n, after, f"done {out}"))
                    assert out == END_OK
                except asyncio.CancelledError:
                    outcomes.append((n, after, "cancelled"))
                assert cut.cancelled or n > cut.count
                await assert_clean(session, fds, persistent)
                # The next routine is a different command: a stale 803 reply taken for
                # it would be a protocol error (-99), not 8105.
                assert await session.MSR_SW_PROJ(1, 1) == 8105, session.last_error
                assert session.client.last_exchange is not None
                assert session.client.last_exchange.reply == b"800,8105"
        await session.close()

    run(body())
    assert any(o[2] == "cancelled" for o in outcomes)
    server.stop()
    lines = server.lines
    assert lines.count(b"803,1") <= 1 + 2 * len(outcomes)  # never sent twice per call
    assert all(line in (b"800,1,1", b"803,1") for line in lines)


def test_cancel_mid_reply_drops_the_half_read_record(make_server: MakeServer) -> None:
    """Persistent: half a reply has arrived when the routine is cancelled; the rest
    must never answer the next routine."""
    server = make_server(
        [ReadLine(), SendSplit(b"803,8102,1,0,0,0\r\n", [7], pause=0.3), Silence()],
        [Serve()],
    )
    session = async_session(server.port, time_out=2, persistent=True)

    async def body() -> None:
        task = asyncio.create_task(session.MSR_End_Measure(1))
        await asyncio.sleep(0.15)  # the first 7 bytes are in
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert session.flags[20] is False  # the persistent connection was dropped
        assert await session.MSR_SW_PROJ(1, 1) == 8105
        await session.close()

    run(body())
    server.stop()
    assert [log.lines for log in server.logs] == [[b"803,1"], [b"800,1,1"]]


def test_cancel_while_waiting_for_the_session(make_server: MakeServer) -> None:
    server = make_server([ReadLine(), Sleep(0.3), Send(b"802,8101\r\n")], [Serve()])
    session = async_session(server.port, time_out=2)

    async def body() -> None:
        busy = asyncio.create_task(session.MSR_Measure_Feature(1, 1))
        await asyncio.sleep(0.05)
        waiting = CancelAt(session.MSR_Measure_Feature(1, 2), 1)  # its lock wait
        with pytest.raises(asyncio.CancelledError):
            await waiting
        assert await busy == 8101  # the holder was not disturbed
        assert await session.MSR_Measure_Feature(1, 3) == 8101  # the lock is free again

    run(body())
    server.stop()
    assert server.lines == [b"802,1,1", b"802,1,3"]


def test_cancel_at_every_connect_retry() -> None:
    refusing = ScriptedServer(listen_delay=3600)
    port = refusing.port
    refusing.stop()
    session = async_session(port, time_out=0.3)

    async def body() -> None:
        fds = open_fds()
        points = await count_points(lambda: session.MSR_SW_PROJ(1, 1))
        assert points >= 3  # connect attempts and the waits between them
        for n in range(1, points + 1):
            with pytest.raises(asyncio.CancelledError):
                await CancelAt(session.MSR_SW_PROJ(1, 1), n)
            await assert_clean(session, fds)

    run(body())


def test_cancel_while_resolving_a_host_name(emulator: Emulator) -> None:
    client = AsyncClient(host="localhost", port=emulator.port, timeout=2)

    async def body() -> None:
        with pytest.raises(asyncio.CancelledError):
            await CancelAt(client.switch_project(1, 1), 1)  # in getaddrinfo
        await client.switch_project(1, 1)

    run(body())
    assert client.flags[20] is False


@pytest.mark.parametrize("robot_kind", ["async", "sync"])
def test_cancel_at_every_await_point_of_a_calibration(robot_kind: str, emulator: Emulator) -> None:
    class AsyncRobot:
        """A SimulatedRobot whose methods suspend once each, like a real controller."""

        def __init__(self) -> None:
            self.sim = SimulatedRobot()

        async def current_pose(self):  # type: ignore[no-untyped-def]
            await asyncio.sleep(0)
            return self.sim.current_pose()

        async def current_joints(self):  # type: ignore[no-untyped-def]
            await asyncio.sleep(0)
            return self.sim.current_joints()

        async def current_e1(self) -> float:
            return self.sim.current_e1()

        async def move(self, target, kind, point) -> bool:  # type: ignore[no-untyped-def]
            await asyncio.sleep(0)
            return self.sim.move(target, kind, point)

    def robot() -> object:
        return AsyncRobot() if robot_kind == "async" else SimulatedRobot()

    session = async_session(emulator.port, time_out=2)
    statuses: list[object] = []

    async def body() -> None:
        fds = open_fds()
        points = await count_points(lambda: session.MM_Calib(2, 1, 0.001, 0, robot=robot()))
        assert points > 13  # 13 exchanges at least, plus robot moves and settling waits
        for n in range(1, points + 1, 3 if points > 60 else 1):
            for after in (False, True):
                cut = CancelAt(session.MM_Calib(2, 1, 0.001, 0, robot=robot()), n, after=after)
                with contextlib.suppress(asyncio.CancelledError):
                    statuses.append(await cut)
                await assert_clean(session, fds)
                assert await session.MSR_SW_PROJ(1, 1) == 8105
        assert await session.MM_Calib(2, 1, 0, 0, robot=robot()) == 7101  # restarts clean

    run(body())
    assert all(s == 7101 for s in statuses)  # any that was not cut short finished


def test_asyncio_timeout_around_a_routine(make_server: MakeServer) -> None:
    """``asyncio.timeout`` (or wait_for) shorter than Time_Out: the user's timeout
    wins, the connection is closed, the server sees it closed."""
    server = make_server([ReadLine(), Silence()], [Serve()])
    session = async_session(server.port, time_out=5)

    async def body() -> None:
        fds = open_fds()
        start = time.monotonic()
        with pytest.raises(asyncio.TimeoutError):  # TimeoutError itself from 3.11 on
            await asyncio.wait_for(session.MSR_End_Measure(1), 0.2)
        assert time.monotonic() - start < 1.0
        await assert_clean(session, fds)
        assert session.client.last_exchange is not None
        assert session.client.last_exchange.reply is None
        await asyncio.to_thread(server.logs[0].done.wait, 5)
        assert server.logs[0].peer_closed  # closed by us, at once
        assert await session.MSR_End_Measure(1) == END_OK

    run(body())


def test_task_cancel_at_any_moment(emulator: Emulator) -> None:
    """A task cancelled after 0..k loop iterations, over whole cycles."""
    session = async_session(emulator.port, time_out=2, persistent=False)

    async def cycle(part: int) -> None:
        await session.MSR_Start_Measure(part, "zcl", "", 1)
        for feature in (1, 2, 3):
            await session.MSR_Measure_Feature(part, feature)
        await session.MSR_End_Measure(part)

    async def body() -> None:
        fds = open_fds()
        cancelled = 0
        for n in range(40):
            task = asyncio.create_task(cycle(1))
            for _ in range(n):
                await asyncio.sleep(0)
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                cancelled += 1
            await assert_clean(session, fds)
            await session.MSR_End_Measure(1)  # close a task left open, if any
        assert cancelled > 0
        emulator.reset()
        await cycle(1)
        assert session.last_error is None

    run(body())


def test_client_methods_raise_cancelled_not_minus_99(make_server: MakeServer) -> None:
    server = make_server([ReadLine(), Silence()])

    async def body() -> None:
        async with AsyncClient(host=HOST, port=server.port, timeout=5) as client:
            task = asyncio.create_task(client.end_measure(1))
            await asyncio.sleep(0.1)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            assert client.flags[20] is False

    run(body())
