"""``mmkuka.aio.AsyncClient``: the same methods, arguments, results and exceptions as
``mmkuka.Client``, as coroutines; traces identical to the sync client's."""

from __future__ import annotations

import asyncio
import inspect
import io
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from aioutil import run
from scripted_server import HOST, Close, ReadLine, ScriptedServer, Send, Serve, Silence, reply

from mmkuka import (
    Client,
    CommunicationError,
    ConnectError,
    EndMeasureResult,
    InvalidArgument,
    MsrError,
    ProtocolError,
    ReplyTimeout,
    StartMeasureResult,
    TraceWriter,
    read_trace,
)
from mmkuka._config import EkiConfig
from mmkuka.aio import AsyncClient
from mmkuka.emulator import Emulator

MakeServer = Callable[..., ScriptedServer]
ConfigFor = Callable[..., EkiConfig]

PUBLIC = [
    "request", "call", "switch_project", "start_measure", "measure_feature", "end_measure",
    "set_piece_info", "view_piece_data", "calibrate", "close",
]  # fmt: skip


def test_the_same_methods_and_arguments_as_client() -> None:
    for name in PUBLIC:
        sync, coro = getattr(Client, name), getattr(AsyncClient, name)
        assert inspect.iscoroutinefunction(coro), name
        s, a = inspect.signature(sync), inspect.signature(coro)
        assert list(s.parameters) == list(a.parameters), name
        for p in s.parameters.values():
            q = a.parameters[p.name]
            assert (p.kind, p.default) == (q.kind, q.default), (name, p.name)
            if name not in ("calibrate",):  # robot and sleep take the async forms too
                assert p.annotation == q.annotation, (name, p.name)
        assert s.return_annotation == a.return_annotation, name
    assert inspect.signature(Client.__init__) == inspect.signature(AsyncClient.__init__)
    public_sync = {n for n in dir(Client) if not n.startswith("_")}
    public_async = {n for n in dir(AsyncClient) if not n.startswith("_")}
    assert public_sync == public_async


def test_every_method_sends_the_exact_line_and_returns_typed_results(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server(
        reply(b"800,8105\r\n"),
        reply(b"801,8100,1\r\n"),
        reply(b"802,8101\r\n"),
        reply(b"803,8102,0,1,2,3\r\n"),
        reply(b"804,8103\r\n"),
        reply(b"805,8104\r\n"),
    )

    async def body() -> None:
        async with AsyncClient(config_for(server.port), timeout=2) as client:
            assert await client.switch_project(1, 1) is None
            assert await client.start_measure(
                1, "zcl", "ABC", 2, [10, 20, 30, 40, 50, 60, 70, 80]
            ) == StartMeasureResult(continuous_mode=1, status=8100)
            assert await client.measure_feature(1, 1) is None
            end = await client.end_measure(1)
            assert end == EndMeasureResult(judge=0, failed_count=(1, 2, 3), status=8102)
            assert await client.set_piece_info(1, "ert") is None
            assert await client.view_piece_data(1, "ert") is None
            assert "AsyncClient(127.0.0.1:" in repr(client) and "per-command" in repr(client)

    run(body())
    server.stop()
    assert [bytes(log.received) for log in server.logs] == [
        b"800,1,1\r\n",
        b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\r\n",
        b"802,1,1\r\n",
        b"803,1\r\n",
        b"804,1,ert\r\n",
        b"805,1,ert\r\n",
    ]


def test_start_measure_defaults_short_and_bad_customs(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server(reply(b"801,8100,0\r\n"))

    async def body() -> None:
        async with AsyncClient(config_for(server.port), timeout=2) as client:
            await client.start_measure(3, "P1")
            await client.start_measure(3, "P1", "S9", 1, (7, 8))
            for customs in (list(range(9)), "12345678", b"\x01"):
                with pytest.raises(InvalidArgument, match="customs"):
                    await client.start_measure(1, "a", customs=customs)  # type: ignore[arg-type]

    run(body())
    server.stop()
    assert server.lines == [b"801,3,P1,,0,0,0,0,0,0,0,0,0", b"801,3,P1,S9,1,7,8,0,0,0,0,0,0"]


def test_error_statuses_raise_msr_error(make_server: MakeServer, config_for: ConfigFor) -> None:
    answers = [b"800,8003\r\n", b"801,8002\r\n", b"802,8006\r\n", b"803,8005\r\n",
               b"804,8004\r\n", b"805,8021\r\n", b"800,4242\r\n"]  # fmt: skip
    server = make_server(*[reply(a) for a in answers])

    async def body() -> list[MsrError]:
        errors: list[MsrError] = []
        async with AsyncClient(config_for(server.port), timeout=2) as c:
            for call in (c.switch_project(1, 1), c.start_measure(1, "a"), c.measure_feature(1, 1),
                         c.end_measure(1), c.set_piece_info(1, "a"), c.view_piece_data(1, "a"),
                         c.switch_project(2, 3)):  # fmt: skip
                with pytest.raises(MsrError) as excinfo:
                    await call
                errors.append(excinfo.value)
        return errors

    errors = run(body())
    assert [e.status for e in errors] == [int(a.split(b",")[1]) for a in answers]
    assert errors[0].args_sent == {"Robot_Id": 1, "Job": 1}
    assert "MSR_SW_PROJ(Robot_Id=2, Job=3) failed with status 4242" in str(errors[-1])
    assert errors[-1].description == "unknown status code"


def test_request_returns_the_reply_whatever_its_status(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server(reply(b"802,8005\r\n"))

    async def body() -> None:
        async with AsyncClient(config_for(server.port), timeout=2) as client:
            answer = await client.request("MSR_Measure_Feature", {"RobotID": 1, "Index_Num": 2})
            assert (answer.status, answer.ok) == (8005, False)
            assert answer.routine == "MSR_Measure_Feature"
            exchange = client.last_exchange
            assert exchange is not None
            assert (exchange.request, exchange.reply) == (b"802,1,2\r\n", b"802,8005")

    run(body())


def test_failures_raise_the_sync_exceptions_with_routine_and_deadline(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    silent = make_server([ReadLine(), Silence()])
    wrong = make_server(reply(b"801,8100,0\r\n"))
    early = make_server([ReadLine(), Close()])
    refusing = ScriptedServer(listen_delay=3600)
    refused_port = refusing.port
    refusing.stop()

    async def body() -> None:
        client = AsyncClient(config_for(silent.port), timeout=0.3)
        start = time.monotonic()
        with pytest.raises(ReplyTimeout) as timeout:
            await client.measure_feature(1, 1)
        assert time.monotonic() - start <= 0.3 + 0.2
        assert str(timeout.value).startswith("MSR_Measure_Feature: no complete reply from")
        assert str(timeout.value).endswith("(deadline 0.3 s)")
        assert client.last_exchange is not None and client.last_exchange.reply is None
        with pytest.raises(ProtocolError, match="echoes command '801', expected 802"):
            await AsyncClient(config_for(wrong.port), timeout=1).measure_feature(1, 1)
        with pytest.raises(CommunicationError, match="closed the connection before replying"):
            await AsyncClient(config_for(early.port), timeout=1).end_measure(1)
        with pytest.raises(ConnectError, match="refused"):
            await AsyncClient(config_for(refused_port), timeout=0.2).end_measure(1)

    run(body())


@pytest.mark.parametrize("timeout", [0, -1, True, 3601, "5", float("nan")])
def test_timeout_is_checked(timeout: object, config_for: ConfigFor) -> None:
    with pytest.raises(InvalidArgument, match="timeout"):
        AsyncClient(config_for(1), timeout=timeout)  # type: ignore[arg-type]


def test_bad_arguments_send_nothing(make_server: MakeServer, config_for: ConfigFor) -> None:
    server = make_server([Serve()])

    async def body() -> None:
        async with AsyncClient(config_for(server.port), timeout=2) as c:
            for call in (
                lambda: c.switch_project(1, "1"),  # type: ignore[arg-type]
                lambda: c.start_measure(1, "a\r\n"),
                lambda: c.start_measure(1, "a", customs=[True]),
                lambda: c.measure_feature(1, 1.0),  # type: ignore[arg-type]
                lambda: c.end_measure(True),
                lambda: c.set_piece_info(1, "a,803"),
                lambda: c.view_piece_data(1, "\x00"),
                lambda: c.request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1, "X": "\r\n"}),
            ):
                with pytest.raises(ValueError):  # InvalidArgument or LocalProtocolError
                    await call()
            with pytest.raises(InvalidArgument, match="timeout"):
                await c.request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1}, timeout=-1)

    run(body())
    server.stop()
    assert server.connection_count == 0 and server.received == b""


def test_persistent_client_one_connection_and_idempotent_close(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server([Serve()])

    async def body() -> None:
        client = AsyncClient(config_for(server.port), timeout=2, persistent=True)
        for i in range(1, 21):
            await client.measure_feature(1, i)
        assert client.flags[20] is True
        await client.close()
        await client.close()
        assert client.flags[20] is False
        assert "persistent" in repr(client)

    run(body())
    server.stop()
    assert server.connection_count == 1
    assert server.lines == [f"802,1,{i}".encode() for i in range(1, 21)]


def test_one_client_per_task_in_parallel(emulator_port: int) -> None:
    async def robot(part: int) -> tuple[int, EndMeasureResult]:
        async with AsyncClient(host=HOST, port=emulator_port, timeout=5) as client:
            await client.start_measure(part, "zcl", f"SN{part}")
            for feature in range(1, 4):
                await client.measure_feature(part, feature)
            return part, await client.end_measure(part)

    async def body() -> list[tuple[int, EndMeasureResult]]:
        return await asyncio.gather(*(robot(part) for part in (1, 2)))

    assert [(p, r.status) for p, r in run(body())] == [(1, 8102), (2, 8102)]


def test_shared_persistent_client_serialises_tasks(make_server: MakeServer) -> None:
    def echo(line: bytes) -> bytes:
        return b"802,8101\r\n" if line.startswith(b"802") else b"0,8002\r\n"

    server = make_server([Serve(echo)])

    async def body() -> None:
        async with AsyncClient(host=HOST, port=server.port, timeout=5, persistent=True) as c:
            await asyncio.gather(*(c.measure_feature(1, i) for i in range(1, 51)))

    run(body())
    server.stop()
    assert server.connection_count == 1
    assert sorted(server.lines) == sorted(f"802,1,{i}".encode() for i in range(1, 51))


@pytest.fixture
def emulator_port() -> Any:
    with Emulator() as emu:
        yield emu.port


# -- one trace writer ---------------------------------------------------------------------


def _comparable(records: list[dict[str, Any]]) -> list[tuple[object, ...]]:
    return [(r["source"], r["dir"], r.get("raw"), json.dumps(r.get("decoded"))) for r in records]


def test_the_trace_is_the_sync_clients(tmp_path: Path, emulator_port: int) -> None:
    """The same calls through Client and AsyncClient give the same trace records."""

    def calls_sync(client: Client) -> None:
        client.switch_project(1, 1)
        client.start_measure(1, "zcl", "ABC")
        client.measure_feature(1, 1)
        client.end_measure(1)
        with pytest.raises(MsrError):
            client.end_measure(1)

    async def calls_async(client: AsyncClient) -> None:
        await client.switch_project(1, 1)
        await client.start_measure(1, "zcl", "ABC")
        await client.measure_feature(1, 1)
        await client.end_measure(1)
        with pytest.raises(MsrError):
            await client.end_measure(1)

    for persistent in (False, True):
        sync_path = tmp_path / f"sync-{persistent}.jsonl"
        async_path = tmp_path / f"async-{persistent}.jsonl"
        seen_sync: list[tuple[str, bytes]] = []
        seen_async: list[tuple[str, bytes]] = []
        with Client(
            host=HOST, port=emulator_port, timeout=2, persistent=persistent, trace=sync_path,
            observer=lambda e, c, p, d, seen=seen_sync: seen.append((e, d)),
        ) as client:  # fmt: skip
            calls_sync(client)

        async def body(
            persistent: bool = persistent, path: Path = async_path, seen: list[Any] = seen_async
        ) -> None:
            async with AsyncClient(
                host=HOST, port=emulator_port, timeout=2, persistent=persistent, trace=path,
                observer=lambda e, c, p, d: seen.append((e, d)),
            ) as client:  # fmt: skip
                await calls_async(client)

        run(body())
        sync_records, async_records = list(read_trace(sync_path)), list(read_trace(async_path))
        assert len(sync_records) == (12 if persistent else 20)
        assert _comparable(sync_records) == _comparable(async_records)
        assert seen_sync == seen_async


def test_a_given_trace_writer_is_left_open(emulator_port: int) -> None:
    stream = io.StringIO()
    writer = TraceWriter(stream)

    async def body() -> None:
        async with AsyncClient(host=HOST, port=emulator_port, timeout=2, trace=writer) as c:
            await c.switch_project(1, 1)

    run(body())
    assert [json.loads(line)["dir"] for line in stream.getvalue().splitlines()] == [
        "open", "request", "reply", "close"
    ]  # fmt: skip
    assert not stream.closed  # the writer's owner closes it


def test_partial_reply_at_a_timeout_is_traced_as_partial(tmp_path: Path) -> None:
    path = tmp_path / "p.jsonl"
    with ScriptedServer([ReadLine(), Send(b"802,81"), Silence()]) as server:

        async def body() -> None:
            async with AsyncClient(host=HOST, port=server.port, timeout=0.3, trace=path) as c:
                with pytest.raises(ReplyTimeout, match="6 byte"):
                    await c.measure_feature(1, 1)

        run(body())
    records = list(read_trace(path))
    assert [r["dir"] for r in records] == ["open", "request", "reply", "close"]
    assert records[2]["partial"] is True and records[2]["raw"] == "802,81"
