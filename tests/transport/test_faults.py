"""Issue 6 item 1: the client fault matrix. Every KRL routine returns, never raises, and
never hangs: within ``Time_Out + MARGIN_S`` for every fault, with the documented result.

Deadline: ``Time_Out`` = 0.4 s (small, so the matrix stays fast). Margin: 0.2 s.
Run with ``-s`` to print the observed table.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest
from fault_matrix import (
    FAIL_OUT,
    FAST_FAULTS,
    FAULTS,
    MARGIN_S,
    OK_OUT,
    OK_REPLY,
    TIME_OUT_S,
    Fault,
    MakeServer,
    target,
)
from scripted_server import ReadLine, SendSplit, full_backlog

from mmkuka import CommunicationError, ReplyTimeout
from mmkuka._krl import KrlSession

MakeSession = Callable[..., KrlSession]

OBSERVED: list[tuple[str, object, str, float]] = []


@pytest.fixture(scope="module", autouse=True)
def print_table() -> Iterator[None]:
    yield
    if OBSERVED:
        print(f"\nfault matrix (Time_Out {TIME_OUT_S} s, margin {MARGIN_S} s):")
        for name, status, error, elapsed in OBSERVED:
            print(f"  {name:42} {status!s:>5}  {elapsed:6.3f} s  {error}")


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
    fast = FAST_FAULTS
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
