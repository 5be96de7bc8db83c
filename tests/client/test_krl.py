"""The KRL-named routines: exact wire lines, OUT values, -99, flags, sessions, threads."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from scripted_server import (
    HOST,
    Action,
    Call,
    Close,
    Connection,
    ReadLine,
    ScriptedServer,
    Send,
    SendSplit,
    Serve,
    Silence,
    reply,
)

import mmkuka
import mmkuka._krl as krl
from mmkuka import (
    MSR_SW_PROJ,
    CommunicationError,
    ConfigError,
    FailedCount,
    InvalidArgument,
    KrlSession,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Set_Piece_Info,
    MSR_Start_Measure,
    MSR_View_Piece_Data,
    MsrError,
    NotInitializedError,
    ProtocolError,
    ReplyTimeout,
)
from mmkuka._config import bundled_config_path

MakeServer = Callable[..., ScriptedServer]
MARGIN_S = 0.5  # issue 2: -99 within the deadline + 0.5 s


@pytest.fixture(autouse=True)
def no_default_session(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every test starts before MM_Init_Socket; a session it installs is closed after."""
    monkeypatch.setattr(krl, "_default_session", None)
    yield
    session = krl._default_session
    if session is not None:
        session.close()


def init(port: int, time_out: float = 2, **options: object) -> KrlSession:
    return MM_Init_Socket("XML_Kuka_MSR", 20, 30, time_out, host=HOST, port=port, **options)  # type: ignore[arg-type]


# The seed's calls, the line each must put on the wire, a success reply, the OUT values.
SEED: list[tuple[Callable[[], object], bytes, bytes, object]] = [
    (lambda: MSR_SW_PROJ(1, 1), b"800,1,1\r\n", b"800,8105\r\n", 8105),
    (lambda: MSR_Start_Measure(1, "zcl", "ABC", 2, 10, 20, 30, 40, 50, 60, 70, 80),
     b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\r\n", b"801,8100,1\r\n", (1, 8100)),
    (lambda: MSR_Measure_Feature(1, 1), b"802,1,1\r\n", b"802,8101\r\n", 8101),
    (lambda: MSR_End_Measure(1), b"803,1\r\n", b"803,8102,1,4,5,6\r\n",
     (1, FailedCount([4, 5, 6]), 8102)),
    (lambda: MSR_Set_Piece_Info(1, "ert"), b"804,1,ert\r\n", b"804,8103\r\n", 8103),
    (lambda: MSR_View_Piece_Data(1, "ert"), b"805,1,ert\r\n", b"805,8104\r\n", 8104),
]  # fmt: skip
IDS = ["800", "801", "802", "803", "804", "805"]

# What each routine returns on failure with status s: OUT values all 0.
FAILED: list[Callable[[int], object]] = [
    lambda s: s, lambda s: (0, s), lambda s: s, lambda s: (0, FailedCount([0, 0, 0]), s),
    lambda s: s, lambda s: s,
]  # fmt: skip


# -- before MM_Init_Socket -------------------------------------------------------------


@pytest.mark.parametrize(("call", "line", "answer", "out"), SEED, ids=IDS)
def test_routines_before_init_raise_not_initialized(
    call: Callable[[], object], line: bytes, answer: bytes, out: object
) -> None:
    with pytest.raises(NotInitializedError, match="MM_Init_Socket") as excinfo:
        call()
    assert isinstance(excinfo.value, RuntimeError)
    with pytest.raises(NotInitializedError):
        krl.current_session()


# -- MM_Init_Socket --------------------------------------------------------------------


def test_init_loads_the_config_only(make_server: MakeServer) -> None:
    server = make_server([Serve()])
    session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 60, host=HOST, port=server.port)
    assert krl.current_session() is session
    assert (session.alive_flag, session.recv_flag, session.time_out) == (20, 30, 60.0)
    assert session.client.config.port == server.port
    assert session.last_error is None
    server.stop()
    assert server.connection_count == 0  # KRL: MM_Init_Socket opens nothing


def test_second_init_replaces_the_default(make_server: MakeServer) -> None:
    server = make_server([Serve()])
    first = init(server.port)
    second = init(server.port)
    assert krl.current_session() is second is not first
    assert MSR_SW_PROJ(1, 1) == 8105
    assert first.MSR_SW_PROJ(1, 1) == 8105  # the old session still works on its own


@pytest.mark.parametrize(
    ("alive", "recv", "why"),
    [(21, 30, "<ALIVE Set_Flag> is 20, but Alive_Flag=21"),
     (20, 31, "Set_Flag is 30, but Recv_Flag=31")],
)  # fmt: skip
def test_flag_mismatch_is_a_config_error(alive: int, recv: int, why: str) -> None:
    with pytest.raises(ConfigError, match=r"XML_Kuka_MSR\.xml") as excinfo:
        MM_Init_Socket("XML_Kuka_MSR", alive, recv, 60, host=HOST, port=1)
    assert why in str(excinfo.value)
    assert krl._default_session is None


@pytest.mark.parametrize(
    ("args", "parameter"),
    [((0, 30, 60), "Alive_Flag"), ((20, 4097, 60), "Recv_Flag"), ((True, 30, 60), "Alive_Flag"),
     ((20, 30, 0), "Time_Out"), ((20, 30, -1), "Time_Out"), ((20, 30, "60"), "Time_Out"),
     ((20, 30, True), "Time_Out"), ((20, 30, 3601), "Time_Out")],
)  # fmt: skip
def test_init_argument_rules(args: tuple[object, object, object], parameter: str) -> None:
    with pytest.raises(InvalidArgument) as excinfo:
        MM_Init_Socket("XML_Kuka_MSR", *args, host=HOST, port=1)  # type: ignore[arg-type]
    assert excinfo.value.parameter == parameter


def test_init_with_an_unknown_xml_name() -> None:
    with pytest.raises(ConfigError, match="xml_kuka_msr"):
        MM_Init_Socket("xml_kuka_msr", 20, 30, 60, host=HOST, port=1)  # case-sensitive


# -- exact lines and OUT values --------------------------------------------------------


@pytest.mark.parametrize(("call", "line", "answer", "out"), SEED, ids=IDS)
def test_seed_lines_and_out_values(
    call: Callable[[], object], line: bytes, answer: bytes, out: object, make_server: MakeServer
) -> None:
    server = make_server(reply(answer))
    session = init(server.port)
    assert call() == out
    assert session.last_error is None
    server.stop()
    assert server.connection_count == 1
    assert server.received == line


def test_out_values_are_named_tuples(make_server: MakeServer) -> None:
    server = make_server(reply(b"801,8100,1\r\n"), reply(b"803,8102,0,7,8,9\r\n"))
    init(server.port)
    start = MSR_Start_Measure(1, "a", "")
    assert (start.MSR_Continuous_Mode, start.MSR_Status) == (1, 8100)
    end = MSR_End_Measure(1)
    assert (end.Judge, end.MSR_Status) == (0, 8102)
    assert end.Failed_Count[1] == 7 and end.Failed_Count[2] == 8 and end.Failed_Count[3] == 9
    assert list(end.Failed_Count) == [7, 8, 9]
    server.stop()
    assert server.lines[0] == b"801,1,a,,0,0,0,0,0,0,0,0,0"  # defaults: Qc_Mode and customs 0


def test_failed_count_is_indexed_like_the_krl_array() -> None:
    counts = FailedCount([4, 5, 6])
    assert (counts[1], counts[2], counts[3]) == (4, 5, 6)
    assert list(counts) == [4, 5, 6] and len(counts) == 3
    assert counts == FailedCount((4, 5, 6))
    assert counts == (4, 5, 6) and counts == [4, 5, 6]
    assert counts != (6, 5, 4) and hash(counts) == hash(FailedCount([4, 5, 6]))
    for bad in (0, 4, -1, True):
        with pytest.raises(IndexError, match=r"1\.\.3"):
            counts[bad]
    with pytest.raises(TypeError):
        counts[1:2]
    with pytest.raises(ValueError):
        FailedCount([1, 2])
    assert repr(counts) == "FailedCount([4, 5, 6])"


@pytest.mark.parametrize(("call", "line", "answer", "out"), SEED, ids=IDS)
@pytest.mark.slow
def test_every_reply_split_at_every_byte_position(
    call: Callable[[], object], line: bytes, answer: bytes, out: object, make_server: MakeServer
) -> None:
    scripts = [[ReadLine(), SendSplit(answer, [cut])] for cut in range(1, len(answer))]
    scripts.append([ReadLine(), SendSplit(answer, range(1, len(answer)))])  # byte by byte
    server = make_server(*scripts)
    session = init(server.port)
    for i in range(len(scripts)):
        assert call() == out, (i, session.last_error)
    server.stop()
    assert server.connection_count == len(scripts) and server.lines == [line[:-2]] * len(scripts)


@pytest.mark.parametrize("end", [b"\r\n", b"\r", b"\n"], ids=["CRLF", "CR", "LF"])
@pytest.mark.parametrize(("call", "line", "answer", "out"), SEED, ids=IDS)
def test_reply_terminators(
    call: Callable[[], object],
    line: bytes,
    answer: bytes,
    out: object,
    end: bytes,
    make_server: MakeServer,
) -> None:
    server = make_server([ReadLine(), Send(answer[:-2] + end)])
    init(server.port)
    assert call() == out


def test_two_records_in_one_segment_gives_the_first(make_server: MakeServer) -> None:
    server = make_server(reply(b"802,8101\r\n802,8006\r\n"))
    session = init(server.port)
    assert MSR_Measure_Feature(1, 1) == 8101
    assert session.last_error is None
    assert not session.flags[30]  # the unread second record went with the connection


@pytest.mark.parametrize("status", [8002, 8003, 8004, 8005, 8006, 8007, 8021, 4242])
@pytest.mark.parametrize(("index", "seed"), list(enumerate(SEED)), ids=IDS)
def test_error_status_comes_back_with_outputs_zero(
    index: int,
    seed: tuple[Callable[[], object], bytes, bytes, object],
    status: int,
    make_server: MakeServer,
) -> None:
    code = seed[1].split(b",")[0]
    server = make_server(reply(code + b"," + str(status).encode() + b",1,1,1,1\r\n"))
    session = init(server.port)
    assert seed[0]() == FAILED[index](status)
    assert isinstance(session.last_error, MsrError)
    assert session.last_error.status == status


def test_success_clears_last_error(make_server: MakeServer) -> None:
    server = make_server(reply(b"800,8003\r\n"), reply(b"800,8105\r\n"))
    session = init(server.port)
    assert MSR_SW_PROJ(1, 1) == 8003 and isinstance(session.last_error, MsrError)
    assert MSR_SW_PROJ(1, 1) == 8105 and session.last_error is None


# -- -99 -------------------------------------------------------------------------------


def small_buffsize_xml(tmp_path: Path, limit: int) -> Path:
    text = bundled_config_path().read_text()
    assert '<BUFFSIZE Limit="65534"/>' in text
    (tmp_path / "Small.xml").write_text(
        text.replace('<BUFFSIZE Limit="65534"/>', f'<BUFFSIZE Limit="{limit}"/>')
    )
    return tmp_path


COMM_FAULTS: list[tuple[str, list[Action], type[Exception], str]] = [
    ("closes before replying", [ReadLine(), Close()], CommunicationError, "before replying"),
    ("closes mid-line", [ReadLine(), Send(b"803,81"), Close()], ProtocolError,
     "middle of a record"),
    ("wrong echo", reply(b"802,8102,1,0,0,0\r\n"), ProtocolError, "echoes command '802'"),
    ("non-integer status", reply(b"803,OK,1,0,0,0\r\n"), ProtocolError, "not a decimal integer"),
    ("huge status", reply(b"803," + b"8" * 6000 + b"\r\n"), ProtocolError, "outside"),
    ("missing outputs", reply(b"803,8102,1\r\n"), ProtocolError, "carries 1 output"),
    ("not ASCII", reply(b"803,8102,1,0,0,\xb0\r\n"), ProtocolError, "not ASCII"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("name", "script", "error", "why"), COMM_FAULTS, ids=[f[0] for f in COMM_FAULTS]
)
def test_communication_faults_give_minus_99(
    name: str,
    script: list[Action],
    error: type[Exception],
    why: str,
    make_server: MakeServer,
    caplog: pytest.LogCaptureFixture,
) -> None:
    server = make_server(script)
    session = init(server.port)
    assert MSR_End_Measure(1) == (0, FailedCount([0, 0, 0]), -99)
    assert isinstance(session.last_error, error)
    assert why in str(session.last_error)
    warnings = [r for r in caplog.records if r.name == "mmkuka.krl"]
    assert warnings and warnings[-1].levelno == logging.WARNING
    assert "-99" in warnings[-1].getMessage()


@pytest.mark.slow
def test_refused_gives_minus_99_within_the_deadline() -> None:
    server = ScriptedServer(listen_delay=3600)
    port = server.port
    server.stop()
    session = init(port, time_out=0.3)
    start = time.monotonic()
    assert MSR_Start_Measure(1, "a", "b") == (0, -99)
    assert time.monotonic() - start <= 0.3 + MARGIN_S
    assert isinstance(session.last_error, CommunicationError)
    assert "refused" in str(session.last_error)


@pytest.mark.slow
def test_silent_server_gives_minus_99_within_the_deadline(make_server: MakeServer) -> None:
    server = make_server([ReadLine(), Silence()])
    session = init(server.port, time_out=0.5)
    start = time.monotonic()
    assert MSR_Measure_Feature(1, 1) == -99
    elapsed = time.monotonic() - start
    assert 0.45 <= elapsed <= 0.5 + MARGIN_S
    assert isinstance(session.last_error, ReplyTimeout)


def test_oversize_reply_gives_minus_99(tmp_path: Path, make_server: MakeServer) -> None:
    server = make_server(reply(b"800," + b"8" * 100), reply(b"800,8105," + b"1" * 70 + b"\r\n"))
    session = MM_Init_Socket(
        "Small", 20, 30, 2, host=HOST, port=server.port, config_dir=small_buffsize_xml(tmp_path, 64)
    )
    assert session.client.config.buffsize_limit == 64
    assert MSR_SW_PROJ(1, 1) == -99
    assert isinstance(session.last_error, ProtocolError)
    assert "BUFFSIZE limit 64" in str(session.last_error)
    assert MSR_SW_PROJ(1, 1) == -99  # terminated, but longer than BUFFSIZE
    assert "exceeds the BUFFSIZE limit 64" in str(session.last_error)


def test_oversize_at_the_default_buffsize(make_server: MakeServer) -> None:
    server = make_server(reply(b"0" * 70000))
    session = init(server.port)
    assert MSR_SW_PROJ(1, 1) == -99
    assert "BUFFSIZE limit 65534" in str(session.last_error)


# -- flags -----------------------------------------------------------------------------


def test_alive_flag_seen_from_the_server_while_the_request_is_held(
    make_server: MakeServer,
) -> None:
    seen: list[tuple[bool, bool]] = []
    holder: list[KrlSession] = []

    def observe(_: Connection) -> None:
        flags = holder[0].flags
        seen.append((flags[20], flags[30]))

    server = make_server([ReadLine(), Call(observe), Send(b"804,8103\r\n")])
    holder.append(init(server.port))
    session = holder[0]
    assert not session.flags[20]
    assert MSR_Set_Piece_Info(1, "A1") == 8103
    assert seen == [(True, False)]
    assert not session.flags[20] and not session.flags[30]


def test_flags_in_persistent_mode(make_server: MakeServer) -> None:
    server = make_server([ReadLine(), Send(b"800,8105\r\n800,8105\r\n"), Serve()])
    session = init(server.port, persistent=True)
    assert MSR_SW_PROJ(1, 1) == 8105
    assert session.flags[20]  # still connected
    assert session.flags[30]  # a complete record arrived and was not read
    session.close()
    assert not session.flags[20] and not session.flags[30]


# -- persistent mode -------------------------------------------------------------------


def test_persistent_mode_one_connection_for_many_calls(make_server: MakeServer) -> None:
    server = make_server([Serve()])
    session = init(server.port, persistent=True)
    assert MSR_SW_PROJ(1, 1) == 8105
    assert MSR_Start_Measure(1, "zcl", "ABC", 2) == (0, 8100)
    for i in range(1, 4):
        assert MSR_Measure_Feature(1, i) == 8101
    assert MSR_End_Measure(1) == (1, FailedCount([0, 0, 0]), 8102)
    session.close()
    session.close()
    server.wait_idle()
    assert server.connection_count == 1
    assert server.lines == [
        b"800,1,1", b"801,1,zcl,ABC,2,0,0,0,0,0,0,0,0",
        b"802,1,1", b"802,1,2", b"802,1,3", b"803,1",
    ]  # fmt: skip


def test_persistent_mode_reconnects_when_the_server_closed_between_calls(
    make_server: MakeServer,
) -> None:
    server = make_server([*reply(b"802,8101\r\n"), Close()])
    session = init(server.port, persistent=True)
    for i in range(1, 4):
        assert MSR_Measure_Feature(1, i) == 8101, session.last_error
        server.logs[-1].done.wait(5)
    server.stop()
    assert [log.lines for log in server.logs] == [[b"802,1,1"], [b"802,1,2"], [b"802,1,3"]]


def test_persistent_mode_after_a_failure_starts_clean(make_server: MakeServer) -> None:
    server = make_server([ReadLine(), Send(b"bad\r\n"), Silence()], [Serve()])
    session = init(server.port, persistent=True)
    assert MSR_Measure_Feature(1, 1) == -99
    assert isinstance(session.last_error, ProtocolError)
    assert MSR_Measure_Feature(1, 2) == 8101
    server.stop()
    assert server.connection_count == 2
    assert [log.lines for log in server.logs] == [[b"802,1,1"], [b"802,1,2"]]


# -- arguments and profile -------------------------------------------------------------


@pytest.mark.parametrize(
    "call",
    [lambda: MSR_SW_PROJ(0, 1), lambda: MSR_SW_PROJ(1, True), lambda: MSR_Measure_Feature(1, 0),
     lambda: MSR_Start_Measure(1, "", "x"), lambda: MSR_Start_Measure(1, "a", "b", 2**31),
     lambda: MSR_End_Measure(100), lambda: MSR_Set_Piece_Info(1, ""),
     lambda: MSR_View_Piece_Data(1, "a b")],
)  # fmt: skip
def test_invalid_arguments_raise_before_connecting(
    call: Callable[[], object], make_server: MakeServer
) -> None:
    server = make_server([Serve()])
    session = init(server.port)
    with pytest.raises(InvalidArgument):
        call()
    assert session.last_error is None
    server.stop()
    assert server.connection_count == 0 and server.received == b""


def test_init_with_a_profile_file(tmp_path: Path, make_server: MakeServer) -> None:
    profile = tmp_path / "cell.toml"
    profile.write_text('request_terminator = "\\r"\n[commands.MSR_SW_PROJ]\nrequest = ["Job"]\n')
    server = make_server(reply(b"800,8105\r"))
    init(server.port, profile=profile)
    assert MSR_SW_PROJ(1, 9) == 8105
    server.stop()
    assert server.received == b"800,9\r"


# -- sessions and threads --------------------------------------------------------------


def test_one_session_per_thread(make_server: MakeServer) -> None:
    def respond(line: bytes) -> bytes:
        robot, index = line.split(b",")[1:3]
        if robot == b"4":
            return b"803,8101\r\n"  # robot 4 gets a wrong echo every time
        return b"802,8006\r\n" if index == b"13" else b"802,8101\r\n"

    server = make_server([Serve(respond)])
    sessions = {n: init(server.port, time_out=5) for n in range(1, 7)}
    results: dict[int, list[int]] = {}
    errors: list[BaseException] = []

    def robot(n: int) -> None:
        try:
            session = sessions[n]
            results[n] = [session.MSR_Measure_Feature(n, i) for i in range(10, 16)]
            assert (n == 4) == isinstance(session.last_error, ProtocolError)
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=robot, args=(n,)) for n in sessions]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert not errors
    for n in sessions:
        expected = [-99] * 6 if n == 4 else [8101, 8101, 8101, 8006, 8101, 8101]
        assert results[n] == expected, n
    server.stop()
    assert server.request_count == 36


def test_session_has_the_six_methods_and_is_exported() -> None:
    for name in ("MSR_SW_PROJ", "MSR_Start_Measure", "MSR_Measure_Feature", "MSR_End_Measure",
                 "MSR_Set_Piece_Info", "MSR_View_Piece_Data"):  # fmt: skip
        assert callable(getattr(KrlSession, name))
        assert getattr(mmkuka, name) is getattr(krl, name)


def test_init_socket_does_not_close_a_session_another_thread_holds(
    make_server: Callable[..., ScriptedServer],
) -> None:
    # Robot A holds a persistent session; robot B's MM_Init_Socket must not cut it.
    server = make_server([Serve()])
    a = mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 1, host=HOST, port=server.port,
                              persistent=True)  # fmt: skip
    try:
        assert a.MSR_Measure_Feature(1, 1) == 8101
        b = mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 1, host=HOST, port=server.port)
        assert krl.current_session() is b
        assert a.flags[20] is True  # A's connection is still open
        assert a.MSR_Measure_Feature(1, 2) == 8101
        assert len(server.logs) == 1  # both of A's requests on its one connection
    finally:
        a.close()


def test_init_socket_install_false_keeps_the_default(
    make_server: Callable[..., ScriptedServer],
) -> None:
    server = make_server([Serve()])
    default = mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 1, host=HOST, port=server.port)
    own = mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 1, host=HOST, port=server.port,
                                install=False)  # fmt: skip
    assert krl.current_session() is default
    assert own is not default and own.MSR_Measure_Feature(1, 1) == 8101
