"""``mmkuka proxy`` on the terminal: one line per record, and a failure printed once.

Before, a request/reply pair printed 3-5 lines (open, request, reply, eof, close), and a
target that was down printed a WARNING log line on stderr plus the record's own line.
Now the terminal shows the request and reply records, one line each, and each failure
once; connection events are in the ``--log`` file, and on the terminal with ``--events``.

A real subprocess, 127.0.0.1 only, bounded waits.
"""

from __future__ import annotations

import contextlib
import re
import signal
import socket
import threading
from pathlib import Path
from typing import Any

from netutil import ask, mmkuka_server

from mmkuka._proxy import Proxy
from mmkuka._trace import read_trace
from mmkuka.emulator import Emulator

HOST = "127.0.0.1"
CLOCK = r"\d\d:\d\d:\d\d\.\d{3}"


def run_proxy(target: int, *extra: str, robot: object = None) -> tuple[list[str], list[str]]:
    """Start the proxy, let ``robot(port)`` talk through it, stop it.

    Returns the stdout lines after the ``listening on`` banner, and the stderr lines.
    """
    with mmkuka_server("proxy", "--listen", f"{HOST}:0", "--to", f"{HOST}:{target}",
                       *extra) as (proc, port):  # fmt: skip
        assert callable(robot)
        robot(port)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    return out.decode().splitlines(), err.decode().splitlines()


def two_exchanges(port: int) -> None:
    assert ask(port, b"800,1,1") == b"800,8105"
    assert ask(port, b"802,1,1") == b"802,8005"  # no task: an error status


def test_one_line_per_record_and_nothing_else(tmp_path: Path) -> None:
    log = tmp_path / "p.jsonl"
    with Emulator(host=HOST) as emulator:
        out, err = run_proxy(emulator.port, "--log", str(log), robot=two_exchanges)
    assert out[-1] == "mmkuka proxy: stopped"
    body = out[:-1]
    assert len(body) == 4, body
    assert re.fullmatch(CLOCK + r" #1 robot>server 800,1,1\\r\\n  MSR_SW_PROJ Robot_Id=1 Job=1",
                        body[0]), body  # fmt: skip
    assert re.fullmatch(CLOCK + r" #1 server>robot 800,8105\\r\\n  MSR_SW_PROJ status 8105 OK "
                        r"\(project switched\)", body[1]), body  # fmt: skip
    assert " #2 robot>server 802,1,1\\r\\n" in body[2]
    assert " #2 server>robot 802,8005\\r\\n  MSR_Measure_Feature status 8005 ERROR" in body[3]
    assert err == []
    # The log still holds every event.
    kinds = [r["dir"] for r in read_trace(log)]
    assert kinds.count("open") == 2 and kinds.count("close") == 2


def test_events_option_prints_connection_events_too() -> None:
    with Emulator(host=HOST) as emulator:
        out, _ = run_proxy(emulator.port, "--events", robot=two_exchanges)
    kinds = [line.split()[2] for line in out[:-1] if " #1 " in line]
    assert kinds[:3] == ["open", "robot>server", "server>robot"], kinds
    assert kinds[-1] == "close" and set(kinds[3:-1]) <= {"eof"}, kinds


def test_a_target_that_is_down_is_reported_once() -> None:
    holder = socket.socket()
    holder.bind((HOST, 0))  # bound, not listening: connections are refused

    def robot(port: int) -> None:
        with socket.create_connection((HOST, port), timeout=5) as sock:
            sock.sendall(b"800,1,1\r\n")
            sock.settimeout(5)
            with contextlib.suppress(ConnectionResetError):
                assert sock.recv(100) == b""

    try:
        out, err = run_proxy(holder.getsockname()[1], robot=robot)
    finally:
        holder.close()
    failures = [line for line in out + err if "cannot connect to target" in line]
    assert len(failures) == 1, out + err
    assert re.fullmatch(CLOCK + r" #1 error 127\.0\.0\.1:\d+ \[ERROR: cannot connect to target .*",
                        failures[0]), failures  # fmt: skip
    assert err == []  # no WARNING log line besides the record
    assert out[:-1] == failures


def test_a_stuck_record_callback_never_holds_up_the_bytes(tmp_path: Path) -> None:
    # A terminal that does not keep up (a paused pager, a slow ssh link) is the
    # callback blocking: the relay must go on forwarding, and the log file stays whole.
    release = threading.Event()
    seen: list[dict[str, Any]] = []

    def stuck(record: dict[str, Any]) -> None:
        release.wait(30)
        seen.append(record)

    log = tmp_path / "stuck.jsonl"
    with Emulator(host=HOST) as emulator:
        proxy = Proxy(target=(HOST, emulator.port), log=log, on_record=stuck).start()
        try:
            for _ in range(5):
                assert ask(proxy.port, b"800,1,1") == b"800,8105"
            assert sum(1 for r in read_trace(log) if r["dir"] == "reply") == 5
        finally:
            release.set()
            proxy.stop()
    assert [r["dir"] for r in seen] == [r["dir"] for r in read_trace(log)]
