"""The Pythonic client: typed results, exceptions, lifetime, threads."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
from scripted_server import (
    HOST,
    Close,
    ReadLine,
    ScriptedServer,
    Serve,
    Silence,
    reply,
)

from mmkuka import (
    Client,
    CommunicationError,
    EndMeasureResult,
    InvalidArgument,
    MsrError,
    ProtocolError,
    ReplyTimeout,
    StartMeasureResult,
    Status,
)
from mmkuka._config import EkiConfig, bundled_config_path

MakeServer = Callable[..., ScriptedServer]
ConfigFor = Callable[..., EkiConfig]


def test_client_from_the_xml_path_with_host_and_port_overrides(make_server: MakeServer) -> None:
    server = make_server(reply(b"800,8105\r\n"))
    with Client(bundled_config_path(), host=HOST, port=server.port) as client:
        assert client.config.ip == HOST and client.config.port == server.port
        assert client.timeout == 5.0  # TIMEOUT Receive="5000" ms
        assert client.switch_project(1, 1) is None
    assert "per-command" in repr(client)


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
    with Client(config_for(server.port), timeout=2) as client:
        assert client.switch_project(1, 1) is None
        assert client.start_measure(1, "zcl", "ABC", 2, [10, 20, 30, 40, 50, 60, 70, 80]) == (
            StartMeasureResult(continuous_mode=1, status=8100)
        )
        assert client.measure_feature(1, 1) is None
        end = client.end_measure(1)
        assert end == EndMeasureResult(judge=0, failed_count=(1, 2, 3), status=8102)
        assert not end.ok
        assert client.set_piece_info(1, "ert") is None
        assert client.view_piece_data(1, "ert") is None
    server.stop()
    assert [bytes(log.received) for log in server.logs] == [
        b"800,1,1\r\n",
        b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\r\n",
        b"802,1,1\r\n",
        b"803,1\r\n",
        b"804,1,ert\r\n",
        b"805,1,ert\r\n",
    ]


def test_start_measure_defaults_and_short_customs(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server(reply(b"801,8100,0\r\n"))
    with Client(config_for(server.port), timeout=2) as client:
        client.start_measure(3, "P1")
        client.start_measure(3, "P1", "S9", 1, (7, 8))
    server.stop()
    assert server.lines == [b"801,3,P1,,0,0,0,0,0,0,0,0,0", b"801,3,P1,S9,1,7,8,0,0,0,0,0,0"]


@pytest.mark.parametrize("customs", [list(range(9)), "12345678", b"\x01"])
def test_start_measure_refuses_bad_customs(customs: object, config_for: ConfigFor) -> None:
    with (
        Client(config_for(1), timeout=1) as client,
        pytest.raises(InvalidArgument, match="customs"),
    ):
        client.start_measure(1, "a", customs=customs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("call", "line"),
    [
        (lambda c: c.switch_project(1, 1), b"800,8003\r\n"),
        (lambda c: c.start_measure(1, "a"), b"801,8002\r\n"),
        (lambda c: c.measure_feature(1, 1), b"802,8006\r\n"),
        (lambda c: c.end_measure(1), b"803,8005\r\n"),
        (lambda c: c.set_piece_info(1, "a"), b"804,8004\r\n"),
        (lambda c: c.view_piece_data(1, "a"), b"805,8021\r\n"),
    ],
)
def test_error_status_raises_msr_error(
    call: Callable[[Client], object], line: bytes, make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server(reply(line))
    with Client(config_for(server.port), timeout=2) as client, pytest.raises(MsrError) as excinfo:
        call(client)
    status = int(line.split(b",")[1])
    assert excinfo.value.status == status
    assert excinfo.value.description == Status(status).description  # type: ignore[call-arg]
    assert str(status) in str(excinfo.value)


def test_unknown_error_status(make_server: MakeServer, config_for: ConfigFor) -> None:
    server = make_server(reply(b"800,4242\r\n"))
    with Client(config_for(server.port), timeout=2) as client, pytest.raises(MsrError) as excinfo:
        client.switch_project(1, 1)
    assert (excinfo.value.status, excinfo.value.description) == (4242, "unknown status code")


def test_request_returns_the_reply_whatever_its_status(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server(reply(b"803,8005\r\n"))
    with Client(config_for(server.port), timeout=2) as client:
        answer = client.request("MSR_End_Measure", {"Robot_ID": 4})
        assert (answer.ok, answer.status, answer.outputs["Judge"]) == (False, 8005, 0)
        exchange = client.last_exchange
        assert exchange is not None
        assert (exchange.routine, exchange.request, exchange.reply) == (
            "MSR_End_Measure", b"803,4\r\n", b"803,8005",
        )  # fmt: skip
        assert exchange.elapsed_s >= 0


@pytest.mark.slow
def test_silent_server_raises_reply_timeout(make_server: MakeServer, config_for: ConfigFor) -> None:
    server = make_server([ReadLine(), Silence()])
    with Client(config_for(server.port), timeout=0.3) as client:
        start = time.monotonic()
        with pytest.raises(ReplyTimeout) as excinfo:
            client.measure_feature(1, 1)
        assert time.monotonic() - start <= 0.3 + 0.5
    assert isinstance(excinfo.value, TimeoutError)
    assert isinstance(excinfo.value, CommunicationError)
    assert client.last_exchange is not None and client.last_exchange.reply is None


def test_wrong_echo_raises_protocol_error(make_server: MakeServer, config_for: ConfigFor) -> None:
    server = make_server(reply(b"801,8101\r\n"))
    with Client(config_for(server.port), timeout=2) as client:
        with pytest.raises(ProtocolError, match="echoes command '801'") as excinfo:
            client.measure_feature(1, 1)
        assert isinstance(excinfo.value, ConnectionError)
        assert client.last_exchange is not None
        assert client.last_exchange.reply == b"801,8101"  # what arrived is kept


@pytest.mark.slow
def test_refused_and_early_close_raise_communication_error(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server([ReadLine(), Close()])
    with Client(config_for(server.port), timeout=1) as client:
        with pytest.raises(CommunicationError, match="closed the connection before replying"):
            client.end_measure(1)
        server.stop()
        with pytest.raises(CommunicationError, match="refused") as excinfo:
            client.end_measure(1)
    assert isinstance(excinfo.value, ConnectionError)


@pytest.mark.parametrize("timeout", [0, -1, True, 3601, "5", float("nan")])
def test_timeout_is_checked(timeout: object, config_for: ConfigFor) -> None:
    with pytest.raises(InvalidArgument, match="timeout"):
        Client(config_for(1), timeout=timeout)  # type: ignore[arg-type]
    with Client(config_for(1), timeout=1) as client, pytest.raises(InvalidArgument):
        client.request("MSR_End_Measure", {"Robot_ID": 1}, timeout=timeout)  # type: ignore[arg-type]


def test_invalid_argument_sends_nothing(make_server: MakeServer, config_for: ConfigFor) -> None:
    server = make_server([Serve()])
    with Client(config_for(server.port), timeout=1) as client, pytest.raises(InvalidArgument):
        client.set_piece_info(1, "a,b")
    server.stop()
    assert server.connection_count == 0 and server.received == b""


def test_persistent_client_and_idempotent_close(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    server = make_server([Serve()])
    client = Client(config_for(server.port), timeout=2, persistent=True)
    assert "persistent" in repr(client)
    for _ in range(3):
        assert client.measure_feature(1, 5) is None
    assert client.flags[20]  # the connection stays open between calls
    client.close()
    client.close()
    assert not client.flags[20]
    server.wait_idle()
    assert server.connection_count == 1 and server.lines == [b"802,1,5"] * 3


def test_one_client_per_thread(make_server: MakeServer, config_for: ConfigFor) -> None:
    def respond(line: bytes) -> bytes:
        job = line.split(b",")[2]
        return b"800," + job + b"\r\n"  # status = the job asked for

    server = make_server([Serve(respond)])
    results: dict[int, list[int]] = {}
    errors: list[BaseException] = []

    def robot(n: int) -> None:
        try:
            with Client(config_for(server.port), timeout=5) as client:
                got = [
                    client.request("MSR_SW_PROJ", {"Robot_Id": n, "Job": 100 * n + i}).status
                    for i in range(10)
                ]
                results[n] = got
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=robot, args=(n,)) for n in range(1, 9)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert not errors
    assert results == {n: [100 * n + i for i in range(10)] for n in range(1, 9)}
    server.stop()
    assert server.connection_count == 80 and server.request_count == 80


def test_shared_persistent_client_serialises_threads(
    make_server: MakeServer, config_for: ConfigFor
) -> None:
    def respond(line: bytes) -> bytes:
        return b"800," + line.split(b",")[2] + b"\r\n"

    server = make_server([Serve(respond)])
    client = Client(config_for(server.port), timeout=5, persistent=True)
    mismatches: list[tuple[int, int]] = []

    def worker(n: int) -> None:
        for i in range(25):
            job = 1000 * n + i
            status = client.request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": job}).status
            if status != job:
                mismatches.append((job, status))

    threads = [threading.Thread(target=worker, args=(n,)) for n in range(1, 5)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    client.close()
    assert not mismatches
    server.stop()
    assert server.connection_count == 1 and server.request_count == 100
