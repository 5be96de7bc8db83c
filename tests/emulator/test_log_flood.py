"""Log floods: connections refused at the limit are logged rate-limited.

Before: every refused connection logged one WARNING from the emulator's event loop. A
2 s flood wrote thousands of lines; with stderr on a pipe nobody reads, the loop blocked
on the full pipe, the robot got -99 from then on and SIGTERM did not stop the process.
Now the first refusal is logged, then one summary per period
(``N more connection(s) refused ... in the last T s``), from
:class:`mmkuka._ratelimit.RateLimitedLog`, which the proxy's accept path shares.

127.0.0.1 only; every loop is bounded in count and time; the subprocess is killed in a
``finally``.
"""

from __future__ import annotations

import logging
import re
import signal
import socket
import time

import pytest
from netutil import ask, mmkuka_server

from mmkuka._ratelimit import RateLimitedLog
from mmkuka.emulator import Emulator

HOST = "127.0.0.1"
SUMMARY = re.compile(r"(\d+) more connection\(s\) refused at the connection limit in the last")


def held_connection(port: int) -> socket.socket:
    """A served, persistent connection (it counts against max_connections)."""
    sock = socket.create_connection((HOST, port), timeout=5)
    sock.sendall(b"800,1,1\r\n")
    assert sock.recv(100) == b"800,8105\r\n"
    return sock


def refused_once(port: int) -> bool:
    """Connect and wait for the emulator to close us; False if it never does in 3 s."""
    with socket.create_connection((HOST, port), timeout=3) as sock:
        try:
            return sock.recv(100) == b""
        except ConnectionResetError:
            return True
        except TimeoutError:
            return False


def flood(port: int, *, count: int, seconds: float) -> int:
    """Refused connections made (stops early if the emulator stops answering)."""
    done = 0
    end = time.monotonic() + seconds
    while done < count and time.monotonic() < end:
        if not refused_once(port):
            break
        done += 1
    return done


# -- the helper ------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_rate_limited_log_first_in_full_then_one_summary_per_period(
    caplog: pytest.LogCaptureFixture,
) -> None:
    logger = logging.getLogger("mmkuka.test.ratelimit")
    clock = FakeClock()
    limited = RateLimitedLog(logger, "things refused", period=10.0, clock=clock)
    caplog.set_level(logging.WARNING, logger=logger.name)
    for n in range(500):  # 500 events within 5 s
        limited.event("thing %d refused", n)
        clock.now += 0.01
    clock.now = 1010.5  # past the period: the next event brings the summary
    limited.event("thing %d refused", 500)
    for n in range(3):
        clock.now += 1
        limited.event("thing %d refused", 501 + n)
    limited.close()
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "thing 0 refused",
        "500 more things refused in the last 10.5 s",
        "3 more things refused in the last 3.0 s",
    ]
    clock.now += 60  # quiet for a minute: the next one is logged in full again
    limited.event("thing %d refused", 999)
    assert caplog.records[-1].getMessage() == "thing 999 refused"


def test_rate_limited_log_summary_comes_by_timer_when_the_flood_stops(
    caplog: pytest.LogCaptureFixture,
) -> None:
    logger = logging.getLogger("mmkuka.test.ratelimit.timer")
    caplog.set_level(logging.WARNING, logger=logger.name)
    limited = RateLimitedLog(logger, "x refused", period=0.2)
    for _ in range(50):
        limited.event("x refused")
    deadline = time.monotonic() + 5
    while len(caplog.records) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    limited.close()
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "x refused"
    assert re.fullmatch(r"49 more x refused in the last \d+\.\d s", lines[1]), lines


def test_rate_limited_log_refuses_a_bad_period() -> None:
    with pytest.raises(ValueError, match="period"):
        RateLimitedLog(logging.getLogger("x"), "x", period=0)


# -- the emulator ----------------------------------------------------------------------


def test_emulator_logs_a_refusal_flood_as_one_line_plus_a_summary(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="mmkuka.emulator")
    with Emulator(host=HOST, max_connections=1) as emulator:
        holder = held_connection(emulator.port)
        try:
            made = flood(emulator.port, count=300, seconds=20)
            assert made == 300
        finally:
            holder.close()
    refusals = [r for r in caplog.records if "refused" in r.getMessage()]
    first, *rest = [r.getMessage() for r in refusals]
    assert "refused" in first and "1 connections open" in first
    counted = sum(int(m.group(1)) for line in rest if (m := SUMMARY.search(line)))
    assert counted == made - 1, rest
    assert len(refusals) <= 3, [r.getMessage() for r in refusals]


@pytest.mark.slow
def test_emulator_serves_the_robot_and_stops_on_sigterm_with_stderr_unread() -> None:
    holders: list[socket.socket] = []
    try:
        with mmkuka_server("emulator", "--port", "0", "--max-connections", "2") as (proc, port):
            assert proc.stdout is not None
            proc.stdout.readline()  # the cell/profile banner; stderr is never read
            holders = [held_connection(port) for _ in range(2)]  # the limit is reached
            # Enough refusals to fill a 64 KiB pipe many times over at one line each.
            made = flood(port, count=2000, seconds=30)
            for sock in holders:
                sock.close()
            # Nobody has read stderr: the emulator must still answer the robot.
            assert ask(port, b"800,1,1") == b"800,8105", f"robot refused after {made} refusals"
            assert made == 2000
            start = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=15)  # reads stderr only now
            stopped_in = time.monotonic() - start
    finally:
        for sock in holders:
            sock.close()
    assert proc.returncode == 0, err[-2000:]
    assert b"mmkuka emulator stopped" in out
    lines = err.decode().splitlines()
    refusal_lines = [line for line in lines if "refused" in line]
    assert 1 <= len(refusal_lines) <= 6, refusal_lines
    counted = sum(int(m.group(1)) for line in refusal_lines if (m := SUMMARY.search(line)))
    assert counted == made - 1, refusal_lines
    print(f"{made} refusals -> {len(refusal_lines)} stderr line(s); stopped in {stopped_in:.2f} s")
