"""Sharing a client or session across threads: flags, deadlines and serialisation.

Found in review: the alive flag must follow *every* open connection of a session (a
calibration runs on its own next to a persistent one), a call queued behind another
must not wait past its own deadline, and a persistent connection must stay reusable
when its descriptor number is past select()'s limit of 1023.
"""

from __future__ import annotations

import os
import resource
import threading
import time
from collections.abc import Iterator

import pytest
from scripted_server import HOST

import mmkuka
from mmkuka.emulator import Emulator


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator() as emu:
        yield emu


def test_alive_flag_stays_on_while_a_persistent_connection_outlives_a_calibration(
    emulator: Emulator,
) -> None:
    session = mmkuka.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 2, host=HOST, port=emulator.port, persistent=True, install=False
    )
    with session:
        assert session.MSR_SW_PROJ(1, 1) == 8105
        assert session.flags[20] is True  # the persistent connection is open
        assert session.MM_Calib(2, 1, 0, 0) == 7101  # its own connection, opened and closed
        assert session.flags[20] is True  # ... and the persistent one is still open
        assert session.MSR_Measure_Feature(1, 1) == 8005  # still usable (no task open)
    assert session.flags[20] is False  # closed with the session


@pytest.mark.slow
def test_a_call_queued_behind_a_slow_one_returns_at_its_own_deadline(
    emulator: Emulator,
) -> None:
    emulator.inject(command="MSR_Measure_Feature", fault="no_reply", count=1)
    client = mmkuka.Client(host=HOST, port=emulator.port, timeout=3.0)
    slow_started = threading.Event()
    slow_result: list[BaseException] = []

    def slow() -> None:
        slow_started.set()
        try:
            client.measure_feature(1, 1)  # held by the server for its 3 s deadline
        except mmkuka.ReplyTimeout as exc:
            slow_result.append(exc)

    thread = threading.Thread(target=slow)
    thread.start()
    try:
        assert slow_started.wait(2)
        deadline = time.monotonic() + 2.0
        while not emulator.exchanges and time.monotonic() < deadline:  # the slow call is in
            time.sleep(0.01)
        start = time.monotonic()
        with pytest.raises(mmkuka.ReplyTimeout, match="still running at the deadline"):
            client.request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1}, timeout=0.3)
        assert time.monotonic() - start <= 0.3 + 0.2
    finally:
        thread.join(5)
    assert not thread.is_alive() and len(slow_result) == 1


def test_shared_session_each_thread_reads_its_own_last_error(emulator: Emulator) -> None:
    # This thread fails (no open task: 8005); then another thread succeeds on the same
    # session. Each must still read the outcome of its own last call.
    session = mmkuka.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 2, host=HOST, port=emulator.port, install=False
    )
    assert session.MSR_Measure_Feature(1, 1) == 8005
    seen_by_other: list[object] = []

    def other() -> None:
        assert session.MSR_SW_PROJ(1, 1) == 8105
        seen_by_other.append(session.last_error)

    thread = threading.Thread(target=other)
    thread.start()
    thread.join(10)
    assert seen_by_other == [None]
    error = session.last_error
    assert isinstance(error, mmkuka.MsrError) and error.status == 8005


def test_persistent_connection_reusable_past_descriptor_1023(emulator: Emulator) -> None:
    # The emulator (asyncio, epoll) is the server here: select()-based helpers cannot
    # serve descriptors past 1023 either.
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 1400:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(1400, hard), hard))
    fillers: list[int] = []
    try:
        while len(fillers) < 1100 and (not fillers or fillers[-1] < 1100):
            fillers.append(os.open(os.devnull, os.O_RDONLY))
        assert fillers[-1] >= 1024
        client = mmkuka.Client(host=HOST, port=emulator.port, timeout=1.0, persistent=True)
        with client:
            for _ in range(3):
                assert client.switch_project(1, 1) is None  # success; an error raises
            link = client.transport._link
            assert link is not None and link._sock is not None
            assert link._sock.fileno() >= 1024
        assert len({exchange.conn for exchange in emulator.exchanges}) == 1  # reused
    finally:
        for fd in fillers:
            os.close(fd)
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


@pytest.mark.slow
def test_a_routine_waiting_behind_a_calibration_gives_minus_99_at_its_time_out(
    emulator: Emulator,
) -> None:
    # MM_Calib holds the session for its whole point loop (here: 12 points, 0.1 s each).
    session = mmkuka.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 0.3, host=HOST, port=emulator.port, install=False
    )
    calibration: list[int] = []
    thread = threading.Thread(target=lambda: calibration.append(session.MM_Calib(2, 1, 0.1, 0)))
    thread.start()
    try:
        deadline = time.monotonic() + 2.0
        while not emulator.exchanges and time.monotonic() < deadline:  # the loop has begun
            time.sleep(0.01)
        start = time.monotonic()
        assert session.MSR_SW_PROJ(1, 1) == -99
        assert time.monotonic() - start <= 0.3 + 0.2
        assert isinstance(session.last_error, mmkuka.ReplyTimeout)
        assert "still running at the deadline" in str(session.last_error)
    finally:
        thread.join(10)
    assert calibration == [7101]  # the calibration itself was not disturbed
