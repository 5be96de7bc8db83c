"""The client fault matrix (README "Failure behaviour"), shared by the sync and the
asyncio fault tests: each fault, the server script that makes it, and what a KRL
routine must return for it (``MSR_End_Measure(1)`` with ``Time_Out`` = 0.4 s).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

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

MakeServer = Callable[..., ScriptedServer]

TIME_OUT_S = 0.4
MARGIN_S = 0.2
OK_REPLY = b"803,8102,1,2,3,4\r\n"
OK_OUT = (1, FailedCount([2, 3, 4]), 8102)
FAIL_OUT = (0, FailedCount([0, 0, 0]), -99)

# A server that greets before any request (a banner, or a stale reply), and an observer
# that holds the robot between connect and send long enough for it to land (the
# observer sees the connection open before anything is sent).
BANNER = b"803,8102,0,5,5,5\r\n"
BANNER_SCRIPT: list[Action] = [Send(BANNER), ReadLine(timeout=1.0), Silence()]


def hold_at_open(event: str, conn: int, peer: str, data: bytes) -> None:
    if event == "open":
        time.sleep(0.2)


def assert_banner_refused(error: BaseException | None) -> None:
    """``error`` is the refusal of a banner: named, and the request not sent."""
    assert isinstance(error, RemoteProtocolError)
    assert "before any request was sent" in str(error) and "was not sent" in str(error)
    assert error.raw == BANNER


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

# The faults that fail at once (no deadline to wait for).
FAST_FAULTS = {"peer closes before reading the request", "peer closes before replying",
               "peer closes mid-line", "peer resets after the request", "peer resets mid-line",
               "garbage bytes (binary)", "garbage text", "reply without terminator, then close",
               "non-integer status"}  # fmt: skip

END_REQUEST = b"803,1\r\n"
AFTER_SEND_TIME_OUT_S = 0.3

# Faults that happen after the request was sent: the routine fails, and must not retry.
AFTER_SEND: list[tuple[str, list[Action]]] = [
    ("silent", [ReadLine(), Silence()]),
    ("close before reply", [ReadLine(), Close()]),
    ("reset before reply", [ReadLine(), Reset()]),
    ("close mid-line", [ReadLine(), Send(b"803,81"), Close()]),
    ("garbage", reply(b"garbage\r\n")),
    ("late reply", [ReadLine(), Sleep(AFTER_SEND_TIME_OUT_S + 0.2),
                    Send(b"803,8102,1,0,0,0\r\n")]),
    ("slow trickle", [ReadLine(), Trickle(b"803,8102,1,0,0,0\r\n", 0.05)]),
]  # fmt: skip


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
