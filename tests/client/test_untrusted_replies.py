"""Replies the client must not believe (issue 17 item 7), through the KRL routines.

Each case is a decision, documented in the failure table:

* bytes that arrive on a fresh connection before the request is sent (a banner, a
  stale reply): -99, nothing sent;
* status -99 on the wire (robot-side only, never sent by a server): -99, protocol error;
* another command's success code (803 answered 8100): -99, protocol error;
* an error status the interface does not list (8999): passed through as the status,
  with an MsrError in last_error (a newer server may have codes this version lacks).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest
from fault_matrix import BANNER_SCRIPT, assert_banner_refused, hold_at_open
from scripted_server import HOST, ScriptedServer, reply

from mmkuka import (
    FailedCount,
    InvalidArgument,
    KrlSession,
    MM_Init_Socket,
    MsrError,
    RemoteProtocolError,
)

MakeServer = Callable[..., ScriptedServer]
MakeSession = Callable[..., KrlSession]
FAILED = (0, FailedCount([0, 0, 0]), -99)


def test_a_banner_before_the_request_is_refused_and_nothing_is_sent(
    make_server: MakeServer,
) -> None:
    server = make_server(BANNER_SCRIPT)
    session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 1.0, host=HOST, port=server.port,
                             observer=hold_at_open, install=False)  # fmt: skip
    assert tuple(session.MSR_End_Measure(1)) == FAILED
    assert_banner_refused(session.last_error)
    time.sleep(0.1)
    session.close()
    assert server.lines == []  # the measurement command never went out


def test_status_minus_99_on_the_wire_is_a_protocol_error(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    server = make_server(reply(b"803,-99\r\n"))
    session = make_session(server.port)
    assert tuple(session.MSR_End_Measure(1)) == FAILED
    assert isinstance(session.last_error, RemoteProtocolError)
    assert "robot-side only" in str(session.last_error)


def test_another_commands_success_code_is_a_protocol_error(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    server = make_server(reply(b"803,8100\r\n"))
    session = make_session(server.port)
    assert tuple(session.MSR_End_Measure(1)) == FAILED
    assert isinstance(session.last_error, RemoteProtocolError)
    assert "8100, the success code of MSR_Start_Measure" in str(session.last_error)


def test_an_unlisted_error_status_is_passed_through(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    server = make_server(reply(b"803,8999\r\n"))
    session = make_session(server.port)
    assert tuple(session.MSR_End_Measure(1)) == (0, FailedCount([0, 0, 0]), 8999)
    error = session.last_error
    assert isinstance(error, MsrError) and error.status == 8999
    assert str(error) == "MSR_End_Measure(Robot_ID=1) failed with status 8999: unknown status code"


def test_a_refused_argument_leaves_no_stale_exchange(
    make_server: MakeServer, make_session: MakeSession
) -> None:
    """After a refused argument, ``client.last_exchange`` is None, not the call before."""
    server = make_server(reply(b"802,8101\r\n"))
    session = make_session(server.port)
    assert session.MSR_Measure_Feature(1, 1) == 8101
    assert session.client.last_exchange is not None
    with pytest.raises(InvalidArgument):
        session.MSR_Measure_Feature(1, 1000)
    assert session.client.last_exchange is None
