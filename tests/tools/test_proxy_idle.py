"""The proxy cannot be locked by idle or dead peers.

Before: no idle timeout, and a connection beyond ``max_connections`` was refused, so 64
idle connections (or a robot power-cycled without FIN) locked the robot out for as long
as they stayed. Now:

* a relayed connection with no byte in either direction for ``idle_timeout`` seconds
  (default 60, ``--idle-timeout``) is closed, both legs;
* at the limit, a new connection takes the place of the one silent longest (which is
  closed), so a robot is served at once whatever idle connections hold the slots;
* those evictions are logged rate-limited (first in full, then one summary per period).

Every socket is on 127.0.0.1 port 0; every loop is bounded in count and time.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from netutil import REPO, LineServer, closed_by_peer, mmkuka_server, read_reply, wait_for

from mmkuka import Client
from mmkuka._proxy import DEFAULT_IDLE_TIMEOUT_S, Proxy
from mmkuka.emulator import Emulator

HOST = "127.0.0.1"


def answer(line: bytes) -> bytes:
    return {b"800": b"800,8105\r\n", b"802": b"802,8101\r\n"}.get(
        line.split(b",")[0], b"0,8002\r\n"
    )


@pytest.fixture
def server() -> Iterator[LineServer]:
    srv = LineServer(answer)
    yield srv
    srv.close()


def connect(port: int) -> socket.socket:
    sock = socket.create_connection((HOST, port), timeout=5)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def exchange(sock: socket.socket, line: bytes = b"800,1,1") -> bytes:
    sock.sendall(line + b"\r\n")
    return read_reply(sock)


# -- the idle timeout --------------------------------------------------------------------


def test_default_idle_timeout_is_60_s_and_bad_values_are_refused(server: LineServer) -> None:
    assert DEFAULT_IDLE_TIMEOUT_S == 60.0
    assert Proxy(target=(HOST, server.port)).idle_timeout == 60.0
    assert Proxy(target=(HOST, server.port), idle_timeout=None).idle_timeout is None
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="idle_timeout"):
            Proxy(target=(HOST, server.port), idle_timeout=bad)


def test_a_silent_connection_is_closed_on_both_legs_after_the_idle_timeout(
    server: LineServer,
) -> None:
    records: list[dict[str, Any]] = []
    with Proxy(target=(HOST, server.port), idle_timeout=0.5, on_record=records.append) as proxy:
        robot = connect(proxy.port)
        assert exchange(robot) == b"800,8105\r\n"
        assert closed_by_peer(robot, timeout=10)  # nothing more sent: idle
        robot.close()
        assert wait_for(lambda: proxy.active_connections == 0)
    errors = [r for r in records if r["dir"] == "error"]
    assert len(errors) == 1 and "idle" in errors[0]["error"] and "0.5 s" in errors[0]["error"]
    assert records[-1]["dir"] == "close"
    # The server's leg was closed too: its handler saw EOF and ended.
    assert server.connections == 1
    assert wait_for(lambda: all(not t.is_alive() for t in server._threads))


def test_a_connection_that_keeps_talking_is_not_idle(server: LineServer) -> None:
    with Proxy(target=(HOST, server.port), idle_timeout=1.0) as proxy:
        robot = connect(proxy.port)
        for _ in range(15):  # 1.5 s in all, never 1 s silent
            assert exchange(robot) == b"800,8105\r\n"
            time.sleep(0.1)
        robot.close()


def test_cli_idle_timeout_option(server: LineServer) -> None:
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)
    bad = subprocess.run(
        [sys.executable, "-m", "mmkuka", "proxy", "--to", f"{HOST}:{server.port}",
         "--idle-timeout", "0"],
        capture_output=True, text=True, timeout=30, env={**os.environ, "PYTHONPATH": path},
        cwd=REPO,
    )  # fmt: skip
    assert bad.returncode == 2 and "--idle-timeout" in bad.stderr
    with mmkuka_server("proxy", "--listen", f"{HOST}:0", "--to", f"{HOST}:{server.port}",
                       "--idle-timeout", "0.5", "--quiet") as (proc, port):  # fmt: skip
        robot = connect(port)
        assert closed_by_peer(robot, timeout=10)
        robot.close()
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=15)
    assert proc.returncode == 0


# -- at the limit: the longest-silent connection makes room ------------------------------


def test_a_peer_gone_without_fin_does_not_lock_the_robot_out(server: LineServer) -> None:
    # Four connections that will never send again and never close (a robot that was
    # power-cycled: no FIN, no RST) hold every slot, with the default idle timeout.
    with Proxy(target=(HOST, server.port), max_connections=4) as proxy:
        dead = [connect(proxy.port) for _ in range(4)]
        assert wait_for(lambda: proxy.active_connections == 4)
        start = time.monotonic()
        robot = connect(proxy.port)
        assert exchange(robot) == b"800,8105\r\n"  # served at once, not after 60 s
        took = time.monotonic() - start
        assert closed_by_peer(dead[0], timeout=5)  # the oldest made room
        assert exchange(robot, b"802,1,1") == b"802,8101\r\n"
        robot.close()
        for sock in dead:
            sock.close()
    print(f"robot served in {took * 1000:.1f} ms with every slot held by a dead peer")


def test_the_connection_silent_longest_is_the_one_closed(server: LineServer) -> None:
    with Proxy(target=(HOST, server.port), max_connections=2) as proxy:
        first = connect(proxy.port)
        second = connect(proxy.port)
        assert wait_for(lambda: proxy.active_connections == 2)
        assert exchange(first) == b"800,8105\r\n"  # first is now the more recent talker
        third = connect(proxy.port)
        assert exchange(third) == b"800,8105\r\n"
        assert closed_by_peer(second, timeout=5)
        assert exchange(first, b"802,1,1") == b"802,8101\r\n"  # untouched
        for sock in (first, second, third):
            sock.close()


def test_evictions_are_logged_rate_limited(
    server: LineServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="mmkuka.proxy")
    held: list[socket.socket] = []
    try:
        with Proxy(target=(HOST, server.port), max_connections=2) as proxy:
            for _ in range(300):  # each stays open: from the third on, each makes room
                held.append(connect(proxy.port))
            assert exchange(held[-1]) == b"800,8105\r\n"
    finally:
        for sock in held:
            sock.close()
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) <= 3, lines[:10]
    assert "max_connections" in lines[0], lines
    counted = sum(int(m.group(1)) for line in lines if (m := re.match(r"(\d+) more ", line)))
    assert counted + 1 == 298, lines  # the first two fit; each later one made room


# -- 500 idle connections ----------------------------------------------------------------


@pytest.mark.slow
def test_the_robot_is_served_while_500_idle_connections_are_open(tmp_path: Path) -> None:
    latencies: list[float] = []
    with Emulator(host=HOST) as emulator, Proxy(target=(HOST, emulator.port)) as proxy:
        idle: list[socket.socket] = []
        try:
            for _ in range(500):  # default settings: max_connections 64, idle 60 s
                idle.append(socket.create_connection((HOST, proxy.port), timeout=5))
            with Client(host=HOST, port=proxy.port, timeout=5) as client:
                for n in range(20):
                    start = time.monotonic()
                    assert client.switch_project(1, 1) is None
                    assert client.start_measure(1, "zcl", f"SN{n}", 1).status == 8100
                    assert client.measure_feature(1, 1) is None
                    assert client.end_measure(1).status == 8102
                    latencies.append((time.monotonic() - start) / 4)
        finally:
            for sock in idle:
                sock.close()
        assert len(emulator.history) == 20
    print(
        f"per-command latency with 500 idle connections opened: median "
        f"{statistics.median(latencies) * 1000:.2f} ms, max {max(latencies) * 1000:.2f} ms"
    )


@pytest.mark.slow
def test_proxy_keeps_serving_and_stops_with_stderr_unread(server: LineServer) -> None:
    held: list[socket.socket] = []
    try:
        with mmkuka_server("proxy", "--listen", f"{HOST}:0", "--to", f"{HOST}:{server.port}",
                           "--max-connections", "2", "--quiet") as (proc, port):  # fmt: skip
            end = time.monotonic() + 30
            while len(held) < 2000 and time.monotonic() < end:  # held open: all beyond 2 evict
                held.append(socket.create_connection((HOST, port), timeout=3))
            robot = connect(port)
            robot.settimeout(5)
            assert exchange(robot) == b"800,8105\r\n", f"not served after {len(held)} connections"
            robot.close()
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=15)  # stderr is read only now
    finally:
        for sock in held:
            sock.close()
    assert proc.returncode == 0
    assert len(err.decode().splitlines()) <= 6, err.decode()[-2000:]
