"""``mmkuka.aio``'s KRL routines: the same wire lines, OUT values, -99, flags and
argument checks as the sync session; ``last_error`` per task; the module default."""

from __future__ import annotations

import asyncio
import inspect
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from aioutil import async_session, run
from hostile_values import HOSTILE_STRINGS, INT_CALLS, NOT_A_STRING, NOT_AN_INT, STRING_CALLS
from scripted_server import (
    HOST,
    Call,
    Close,
    Connection,
    ReadLine,
    ScriptedServer,
    Send,
    Serve,
    reply,
)

import mmkuka
import mmkuka._aio_krl as aio_krl
import mmkuka.aio
from mmkuka import (
    ConfigError,
    FailedCount,
    InvalidArgument,
    KrlSession,
    MsrError,
    NotInitializedError,
    read_trace,
)
from mmkuka.aio import AsyncKrlSession

MakeServer = Callable[..., ScriptedServer]
ROUTINES = ["MSR_SW_PROJ", "MSR_Start_Measure", "MSR_Measure_Feature", "MSR_End_Measure",
            "MSR_Set_Piece_Info", "MSR_View_Piece_Data", "MM_Calib"]  # fmt: skip

# The seed's calls (on a session), the line each must put on the wire, a success reply,
# the OUT values, and the OUT values of a failure with status s.
SEED: list[tuple[Callable[[Any], Any], bytes, bytes, object, Callable[[int], object]]] = [
    (lambda s: s.MSR_SW_PROJ(1, 1), b"800,1,1\r\n", b"800,8105\r\n", 8105, lambda s: s),
    (lambda s: s.MSR_Start_Measure(1, "zcl", "ABC", 2, 10, 20, 30, 40, 50, 60, 70, 80),
     b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\r\n", b"801,8100,1\r\n", (1, 8100),
     lambda s: (0, s)),
    (lambda s: s.MSR_Measure_Feature(1, 1), b"802,1,1\r\n", b"802,8101\r\n", 8101, lambda s: s),
    (lambda s: s.MSR_End_Measure(1), b"803,1\r\n", b"803,8102,1,4,5,6\r\n",
     (1, FailedCount([4, 5, 6]), 8102), lambda s: (0, FailedCount([0, 0, 0]), s)),
    (lambda s: s.MSR_Set_Piece_Info(1, "ert"), b"804,1,ert\r\n", b"804,8103\r\n", 8103,
     lambda s: s),
    (lambda s: s.MSR_View_Piece_Data(1, "ert"), b"805,1,ert\r\n", b"805,8104\r\n", 8104,
     lambda s: s),
]  # fmt: skip
IDS = ["800", "801", "802", "803", "804", "805"]


@pytest.fixture(autouse=True)
def no_default_session(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setattr(aio_krl, "_default_session", None)
    yield


async def init(port: int, time_out: float = 2, **options: Any) -> AsyncKrlSession:
    return await mmkuka.aio.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, time_out, host=HOST, port=port, **options
    )


def test_the_same_routines_and_parameters_as_the_sync_session() -> None:
    for name in ROUTINES:
        sync, coro = getattr(KrlSession, name), getattr(AsyncKrlSession, name)
        assert inspect.iscoroutinefunction(coro), name
        s, a = inspect.signature(sync), inspect.signature(coro)
        assert list(s.parameters) == list(a.parameters), name
        for p in s.parameters.values():
            q = a.parameters[p.name]
            assert (p.kind, p.default) == (q.kind, q.default), (name, p.name)
        assert s.return_annotation == a.return_annotation, name
        module_level = inspect.signature(getattr(mmkuka.aio, name)).parameters
        assert list(module_level) == list(s.parameters)[1:]  # no session parameter
        assert list(inspect.signature(getattr(mmkuka, name)).parameters) == list(module_level)
    sync_init = inspect.signature(mmkuka.MM_Init_Socket).parameters
    assert list(inspect.signature(mmkuka.aio.MM_Init_Socket).parameters) == list(sync_init)
    assert set(mmkuka.aio.__all__) >= {*ROUTINES, "MM_Init_Socket", "AsyncClient"}


@pytest.mark.parametrize(("call", "line", "answer", "out", "failed"), SEED, ids=IDS)
def test_seed_lines_and_out_values(
    call: Callable[[Any], Any],
    line: bytes,
    answer: bytes,
    out: object,
    failed: Callable[[int], object],
    make_server: MakeServer,
) -> None:
    status = int(answer.split(b",")[1])
    server = make_server(reply(answer), reply(answer.split(b",")[0] + b",8005,x,,\r\n"))

    async def body() -> None:
        await init(server.port)
        assert await call(mmkuka.aio) == out  # the module-level coroutine, default session
        session = mmkuka.aio.current_session()
        assert session.last_error is None
        assert await call(session) == failed(8005)  # error status: outputs 0
        assert isinstance(session.last_error, MsrError) and session.last_error.status == 8005

    run(body())
    server.stop()
    assert server.received == line * 2
    assert status in (8100, 8101, 8102, 8103, 8104, 8105)


@pytest.mark.parametrize(("call", "line", "answer", "out", "failed"), SEED, ids=IDS)
def test_communication_failure_is_minus_99_with_outputs_0(
    call: Callable[[Any], Any],
    line: bytes,
    answer: bytes,
    out: object,
    failed: Callable[[int], object],
    make_server: MakeServer,
) -> None:
    server = make_server([ReadLine(), Send(answer[:-3]), Close()])  # closed mid-line

    async def body() -> None:
        session = await init(server.port)
        assert await call(session) == failed(-99)
        assert isinstance(session.last_error, mmkuka.RemoteProtocolError)

    run(body())


def test_before_init_the_module_level_routines_raise() -> None:
    with pytest.raises(NotInitializedError, match=r"mmkuka\.aio\.MM_Init_Socket"):
        mmkuka.aio.MSR_SW_PROJ(1, 1)
    with pytest.raises(NotInitializedError):
        mmkuka.aio.current_session()


def test_the_aio_default_is_separate_from_the_sync_default(make_server: MakeServer) -> None:
    server = make_server([Serve()])
    sync = mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 2, host=HOST, port=server.port)

    async def body() -> None:
        session = await init(server.port)
        assert mmkuka.current_session() is sync
        assert mmkuka.aio.current_session() is session
        other = await init(server.port, install=False)
        assert mmkuka.aio.current_session() is session and other is not session

    run(body())
    sync.close()


@pytest.mark.parametrize(
    ("alive", "recv", "time_out", "error"),
    [(21, 30, 2, ConfigError), (20, 31, 2, ConfigError), (0, 30, 2, InvalidArgument),
     (20, 30, 0, InvalidArgument), (20, True, 2, InvalidArgument)],
)  # fmt: skip
def test_init_checks_are_the_sync_ones(
    alive: object, recv: object, time_out: object, error: type[Exception]
) -> None:
    async def body() -> None:
        with pytest.raises(error):
            await mmkuka.aio.MM_Init_Socket("XML_Kuka_MSR", alive, recv, time_out)  # type: ignore[arg-type]
        with pytest.raises(error):
            mmkuka.MM_Init_Socket("XML_Kuka_MSR", alive, recv, time_out)  # type: ignore[arg-type]

    run(body())


def test_init_refuses_a_hostile_xml(tmp_path: Path) -> None:
    (tmp_path / "Evil.xml").write_text(
        '<?xml version="1.0"?><!DOCTYPE x [<!ENTITY e SYSTEM "file:///etc/passwd">]>'
        "<ETHERNETKRL>&e;</ETHERNETKRL>",
        encoding="utf-8",
    )

    async def body() -> None:
        with pytest.raises(ConfigError, match="DOCTYPE"):
            await mmkuka.aio.MM_Init_Socket("Evil", 20, 30, 2, config_dir=tmp_path)

    run(body())


# -- arguments: refused before any byte --------------------------------------------------


def test_hostile_arguments_are_refused_before_connecting(make_server: MakeServer) -> None:
    server = make_server([Serve()])
    refused = 0

    async def body() -> None:
        nonlocal refused
        session = await init(server.port)
        cases: list[tuple[Callable[[Any, Any], object], object]] = [
            (call, value) for _, call in STRING_CALLS for value in (*HOSTILE_STRINGS, *NOT_A_STRING)
        ]
        cases += [(call, value) for _, call in INT_CALLS for value in NOT_AN_INT]
        cases += [(call, 10**100) for _, call in INT_CALLS]
        for call, value in cases:
            with pytest.raises(InvalidArgument):
                await call(session, value)  # type: ignore[misc]
            refused += 1
            assert session.last_error is None
        for args in [(0, 1, 0, 0), (1, 3, 0, 0), (1, 1, -1, 0), (1, 1, 0, float("nan"))]:
            with pytest.raises(InvalidArgument):
                await session.MM_Calib(*args)
            refused += 1

    run(body())
    server.stop()
    assert refused > 300
    assert server.connection_count == 0 and server.received == b""


def test_a_refused_argument_leaves_no_stale_exchange(make_server: MakeServer) -> None:
    """After a refused argument, ``client.last_exchange`` is None, not the call before."""
    server = make_server([Serve()])

    async def body() -> None:
        session = await init(server.port)
        assert await session.MSR_Measure_Feature(1, 1) == 8101
        assert session.client.last_exchange is not None
        with pytest.raises(InvalidArgument):
            await session.MSR_Measure_Feature(1, 1000)
        assert session.client.last_exchange is None

    run(body())


# -- flags -------------------------------------------------------------------------------


def test_alive_flag_seen_from_the_server_while_the_request_is_held(
    make_server: MakeServer,
) -> None:
    seen: list[tuple[bool, bool]] = []
    holder: list[AsyncKrlSession] = []

    def observe(_: Connection) -> None:
        seen.append((holder[0].flags[20], holder[0].flags[30]))

    server = make_server([ReadLine(), Call(observe), Send(b"804,8103\r\n")])

    async def body() -> None:
        holder.append(await init(server.port))
        assert not holder[0].flags[20]
        assert await mmkuka.aio.MSR_Set_Piece_Info(1, "A1") == 8103

    run(body())
    assert seen == [(True, False)]
    assert not holder[0].flags[20] and not holder[0].flags[30]


def test_flags_in_persistent_mode(make_server: MakeServer) -> None:
    server = make_server([ReadLine(), Send(b"800,8105\r\n800,8105\r\n"), Serve()])

    async def body() -> None:
        session = await init(server.port, persistent=True)
        assert await session.MSR_SW_PROJ(1, 1) == 8105
        assert session.flags[20]  # still connected
        assert session.flags[30]  # a complete record arrived and was not read
        assert await session.MSR_SW_PROJ(1, 1) == 8105  # the held record: not taken
        await session.close()
        assert not session.flags[20] and not session.flags[30]

    run(body())
    server.stop()
    assert server.connection_count == 2  # the connection holding a record was replaced


def test_persistent_mode_reconnects_after_the_server_closed(make_server: MakeServer) -> None:
    server = make_server([*reply(b"802,8101\r\n"), Close()], [Serve()])

    async def body() -> None:
        session = await init(server.port, persistent=True)
        assert await session.MSR_Measure_Feature(1, 1) == 8101
        await asyncio.to_thread(server.logs[0].done.wait, 5)
        assert await session.MSR_Measure_Feature(1, 2) == 8101
        await session.close()

    run(body())
    server.stop()
    assert server.connection_count == 2


# -- last_error per task -----------------------------------------------------------------


def test_each_task_reads_its_own_last_error(make_server: MakeServer) -> None:
    def answer(line: bytes) -> bytes:
        return b"802,8101\r\n" if line.endswith(b",1") else b"802,8005\r\n"

    server = make_server([Serve(answer)])
    session = async_session(server.port, time_out=2)
    seen: dict[int, object] = {}

    async def robot(feature: int) -> None:
        for _ in range(5):
            status = await session.MSR_Measure_Feature(1, feature)
            await asyncio.sleep(0)  # let the other task run between call and read
            error = session.last_error
            seen[feature] = (status, None if error is None else type(error).__name__)

    async def body() -> None:
        await asyncio.gather(robot(1), robot(2))

    run(body())
    assert seen == {1: (8101, None), 2: (8005, "MsrError")}


def test_last_error_after_asyncio_run(make_server: MakeServer) -> None:
    server = make_server([Serve()])
    refusing = ScriptedServer(listen_delay=3600)
    port = refusing.port
    refusing.stop()
    session = async_session(port, time_out=0.2)
    assert asyncio.run(session.MSR_SW_PROJ(1, 1)) == -99
    assert isinstance(session.last_error, mmkuka.ConnectError)
    ok = async_session(server.port, time_out=1)
    assert asyncio.run(ok.MSR_SW_PROJ(1, 1)) == 8105 and ok.last_error is None


def test_trace_of_a_session(tmp_path: Path, make_server: MakeServer) -> None:
    server = make_server(reply(b"800,8105\r\n"), reply(b"804,8005\r\n"))
    path = tmp_path / "krl.jsonl"

    async def body() -> None:
        session = await init(server.port, trace=path)
        assert await session.MSR_SW_PROJ(1, 1) == 8105
        assert await session.MSR_Set_Piece_Info(1, "SN1") == 8005
        await session.close()

    run(body())
    records = list(read_trace(path))
    assert [r["dir"] for r in records] == ["open", "request", "reply", "close"] * 2
    assert records[6]["decoded"]["status"] == 8005
