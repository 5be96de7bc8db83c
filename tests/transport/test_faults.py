"""Issue 6 item 1: the client fault matrix. Every KRL routine returns, never raises, and
never hangs: within ``Time_Out + MARGIN_S`` for every fault, with the documented result.

Deadline: ``Time_Out`` = 0.4 s (small, so the matrix stays fast). Margin: 0.2 s.
Run with ``-s`` to print the observed table.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
from scripted_server import (
    Action,
    Close,
    ReadLine,
    Reset,
    ScriptedServer,
    Send,
    SendSplit,
    Silence,
    Sleep,
    Trickle,
    full_backlog,
    reply,
)

from mmkuka import (
    CommunicationError,
    ConnectError,
    ConnectTimeout,
    FailedCount,
    MsrError,
    RemoteProtocolError,
    ReplyTimeout,
)
from mmkuka._krl import KrlSession

TIME_OUT_S = 0.4
MARGIN_S = 0.2
OK_REPLY = b"803,8102,1,2,3,4\r\n"
OK_OUT = (1, FailedCount([2, 3, 4]), 8102)
FAIL_OUT = (0, FailedCount([0, 0, 0]), -99)

MakeServer = Callable[..., ScriptedServer]
MakeSession = Callable[..., KrlSession]


@dataclass(frozen=True)
class Fault:
    name: str
    script: list[Action] | None  # None: no server (see `where`)
    out: tuple[object, ...]
    error: type[Exception] | None  # the type of session.last_error (None: success)
    why: str = ""  # in str(last_error)
    where: str = "server"  # "server", "refused" or "backlog"


FAULTS: list[Fault] = [
    Fault("connection refused", None, FAIL_OUT, ConnectError, "Connection refused",
          where="refused"),
    Fault("connect timeout (full backlog)", None, FAIL_OUT, ConnectTimeout, "timed out",
          where="backlog"),
    Fault("accepted, request read, silent", [ReadLine(), Silence()], FAIL_OUT, ReplyTimeout,
          "no complete reply"),
    Fault("accepted, never reads, silent", [Silence()], FAIL_OUT, ReplyTimeout,
          "no complete reply"),
    Fault("reply trickled slower than the deadline", [ReadLine(), Trickle(OK_REPLY, 0.1)],
          FAIL_OUT, ReplyTimeout, "of an unfinished record held"),
    Fault("reply trickled within the deadline", [ReadLine(), Trickle(OK_REPLY, 0.005)],
          OK_OUT, None),
    Fault("reply split at every byte", [ReadLine(), SendSplit(OK_REPLY, range(1, 18))],
          OK_OUT, None),
    Fault("peer closes before reading the request", [Close()], FAIL_OUT, CommunicationError,
          ""),
    Fault("peer closes before replying", [ReadLine(), Close()], FAIL_OUT, CommunicationError,
          "closed the connection before replying"),
    Fault("peer closes mid-line", [ReadLine(), Send(b"803,8102,1"), Close()], FAIL_OUT,
          RemoteProtocolError, "closed in the middle of a record"),
    Fault("peer resets after the request", [ReadLine(), Reset()], FAIL_OUT, CommunicationError,
          "Connection reset by peer"),
    Fault("peer resets mid-line", [ReadLine(), Send(b"803,81"), Sleep(0.05), Reset()], FAIL_OUT,
          CommunicationError, "Connection reset by peer"),
    Fault("garbage bytes (binary)", reply(b"\x16\x03\x01\xff\xfe\x80\r\n"), FAIL_OUT,
          RemoteProtocolError, "is not ASCII"),
    Fault("garbage text", reply(b"HTTP/1.1 400 Bad Request\r\n"), FAIL_OUT, RemoteProtocolError,
          "echoes command 'HTTP/1.1 400 Bad Req'"),
    Fault("garbage without terminator", [ReadLine(), Send(b"\x01\x02garbage"), Silence()],
          FAIL_OUT, ReplyTimeout, "9 byte(s) of an unfinished record held"),
    Fault("reply without terminator, then silence", [ReadLine(), Send(OK_REPLY[:-2]), Silence()],
          FAIL_OUT, ReplyTimeout, "16 byte(s) of an unfinished record held"),
    Fault("reply without terminator, then close", [ReadLine(), Send(OK_REPLY[:-2]), Close()],
          FAIL_OUT, RemoteProtocolError, "closed in the middle of a record"),
    Fault("wrong command echo", reply(b"802,8102,1,2,3,4\r\n"), FAIL_OUT, RemoteProtocolError,
          "echoes command '802', expected 803"),
    Fault("non-integer status", reply(b"803,8102.0,1,2,3,4\r\n"), FAIL_OUT, RemoteProtocolError,
          "status '8102.0' is not a decimal integer"),
    Fault("extra fields", reply(b"803,8102,1,2,3,4,5\r\n"), FAIL_OUT, RemoteProtocolError,
          "carries 5 output field(s), the profile expects 4"),
    Fault("missing fields", reply(b"803,8102,1,2\r\n"), FAIL_OUT, RemoteProtocolError,
          "carries 2 output field(s), the profile expects 4"),
    Fault("output out of range", reply(b"803,8102,2,0,0,0\r\n"), FAIL_OUT, RemoteProtocolError,
          "output Judge"),
    Fault("oversize reply beyond BUFFSIZE", [ReadLine(), Send(b"8" * 70000), Silence()],
          FAIL_OUT, RemoteProtocolError, "without a record end (BUFFSIZE limit 65534)"),
    Fault("two replies in one segment", reply(OK_REPLY + b"803,8005\r\n"), OK_OUT, None),
    Fault("NUL padding", reply(b"\x00\x00" + OK_REPLY[:-2] + b"\x00\x00\x00\r\n\x00\x00"),
          OK_OUT, None),
    Fault("error status with junk outputs", reply(b"803,8005,x,,\r\n"),
          (0, FailedCount([0, 0, 0]), 8005), MsrError, "8005"),
]  # fmt: skip

OBSERVED: list[tuple[str, object, str, float]] = []


@pytest.fixture(scope="module", autouse=True)
def print_table() -> Iterator[None]:
    yield
    if OBSERVED:
        print(f"\nfault matrix (Time_Out {TIME_OUT_S} s, margin {MARGIN_S} s):")
        for name, status, error, elapsed in OBSERVED:
            print(f"  {name:42} {status!s:>5}  {elapsed:6.3f} s  {error}")


@contextlib.contextmanager
def target(fault: Fault, make_server: MakeServer) -> Iterator[int]:
    if fault.where == "backlog":
        with full_backlog() as port:
            yield port
    elif fault.where == "refused":
        server = ScriptedServer(listen_delay=3600)  # bound, never listening: refuses
        port = server.port
        server.stop()
        yield port
    else:
        assert fault.script is not None
        yield make_server(fault.script).port


@pytest.mark.parametrize("fault", FAULTS, ids=[f.name for f in FAULTS])
@pytest.mark.slow
def test_fault(fault: Fault, make_server: MakeServer, make_session: MakeSession) -> None:
    with target(fault, make_server) as port:
        session = make_session(port, time_out=TIME_OUT_S)
        start = time.monotonic()
        out = session.MSR_End_Measure(1)  # never raises
        elapsed = time.monotonic() - start
    error = session.last_error
    OBSERVED.append(
        (fault.name, out[2], f"{type(error).__name__}: {error}"[:110] if error else "-", elapsed)
    )
    assert elapsed <= TIME_OUT_S + MARGIN_S, elapsed
    assert out == fault.out
    if fault.error is None:
        assert error is None
    else:
        assert type(error) is fault.error, repr(error)
        assert fault.why in str(error)


def test_split_at_each_single_position(make_server: MakeServer, make_session: MakeSession) -> None:
    """The reply cut in two at every byte position, each on its own connection."""
    cuts = range(1, len(OK_REPLY))
    server = make_server(*[[ReadLine(), SendSplit(OK_REPLY, [cut], pause=0.01)] for cut in cuts])
    session = make_session(server.port, time_out=TIME_OUT_S)
    for cut in cuts:
        start = time.monotonic()
        assert session.MSR_End_Measure(1) == OK_OUT, (cut, session.last_error)
        assert time.monotonic() - start <= TIME_OUT_S + MARGIN_S


@pytest.mark.slow
def test_connect_timeout_shorter_than_time_out(make_session: MakeSession) -> None:
    """The XML's TIMEOUT Connect bounds the connect when it ends before Time_Out."""
    with full_backlog() as port:
        session = make_session(port, time_out=2.0, connect_timeout_s=0.3)
        start = time.monotonic()
        assert session.MSR_SW_PROJ(1, 1) == -99
        elapsed = time.monotonic() - start
    assert 0.25 <= elapsed <= 0.3 + MARGIN_S
    assert isinstance(session.last_error, ReplyTimeout)


@pytest.mark.slow
def test_every_routine_survives_every_fast_fault(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    """All six routines, against the faults that fail at once: -99 and outputs 0."""
    fast = {"peer closes before reading the request", "peer closes before replying",
            "peer closes mid-line", "peer resets after the request", "peer resets mid-line",
            "garbage bytes (binary)", "garbage text", "reply without terminator, then close",
            "non-integer status"}  # fmt: skip
    scripts = [f.script for f in FAULTS if f.name in fast]
    routines: list[tuple[Callable[[KrlSession], object], object]] = [
        (lambda s: s.MSR_SW_PROJ(1, 1), -99),
        (lambda s: s.MSR_Start_Measure(1, "a", "b"), (0, -99)),
        (lambda s: s.MSR_Measure_Feature(1, 1), -99),
        (lambda s: s.MSR_End_Measure(1), FAIL_OUT),
        (lambda s: s.MSR_Set_Piece_Info(1, "a"), -99),
        (lambda s: s.MSR_View_Piece_Data(1, "a"), -99),
    ]
    assert len(scripts) == len(fast)
    for script in scripts:
        server = make_server(script)
        session = make_session(server.port, time_out=TIME_OUT_S)
        for call, expected in routines:
            start = time.monotonic()
            assert call(session) == expected, (script, session.last_error)
            assert time.monotonic() - start <= TIME_OUT_S + MARGIN_S
            assert isinstance(session.last_error, CommunicationError)
