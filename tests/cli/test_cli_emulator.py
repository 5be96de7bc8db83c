"""``mmkuka emulator`` as a command: start on a free port, serve a KRL cycle, stop on a signal.

The subprocess listens on 127.0.0.1 with ``--port 0``; the test reads the port it
prints. Every wait is bounded.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

import mmkuka
from mmkuka._config import bundled_config_path
from mmkuka._trace import read_trace

ROOT = Path(__file__).resolve().parents[2]
LISTENING = re.compile(r"^mmkuka emulator listening on 127\.0\.0\.1:(\d+)$")

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


class Running:
    """A ``mmkuka emulator`` subprocess whose stdout lines arrive on a queue."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mmkuka._cli", "emulator", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
        )  # fmt: skip
        self.lines: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def port(self, timeout: float = 30.0) -> int:
        line = self.lines.get(timeout=timeout)
        assert line is not None, f"exited early: {self.stop()}"
        match = LISTENING.match(line)
        assert match, line
        return int(match.group(1))

    def rest(self) -> list[str]:
        self._reader.join(timeout=10)
        out = []
        while not self.lines.empty():
            line = self.lines.get_nowait()
            if line is not None:
                out.append(line)
        return out

    def stop(self) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.kill()
        rc = self.proc.wait(timeout=10)
        assert self.proc.stderr is not None
        return rc, self.proc.stderr.read()


@pytest.fixture
def running() -> Iterator[list[Running]]:
    made: list[Running] = []
    yield made
    for item in made:
        item.stop()


@pytest.mark.slow
def test_serves_a_krl_cycle_and_stops_cleanly_on_sigint(
    running: list[Running], tmp_path: Path
) -> None:
    log = tmp_path / "emulator.jsonl"
    emulator = Running("--port", "0", "--log", str(log))
    running.append(emulator)
    port = emulator.port()
    mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1", port=port,
                          config_dir=bundled_config_path().parent)  # fmt: skip
    assert mmkuka.MSR_SW_PROJ(1, 1) == 8105
    assert mmkuka.MSR_Start_Measure(1, "zcl", "", 1, 10, 20, 30, 40, 50, 60, 70, 80) == (0, 8100)
    assert [mmkuka.MSR_Measure_Feature(1, i) for i in (1, 2, 3)] == [8101] * 3
    assert mmkuka.MSR_Set_Piece_Info(1, "ert") == 8103
    assert mmkuka.MSR_End_Measure(1).MSR_Status == 8102
    assert mmkuka.MSR_View_Piece_Data(1, "ert") == 8104
    start = time.monotonic()
    emulator.proc.send_signal(signal.SIGINT)
    rc = emulator.proc.wait(timeout=15)
    assert rc == 0
    assert time.monotonic() - start < 5
    rest = emulator.rest()
    assert any("stopped (8 exchange(s), 1 part(s) in the history)" in line for line in rest)
    requests = [r for r in read_trace(log) if r["dir"] == "request"]
    assert [r["record"].split(",")[0] for r in requests] == [
        "800", "801", "802", "802", "802", "804", "803", "805",
    ]  # fmt: skip
    with pytest.raises(OSError):  # the port is closed
        socket.create_connection(("127.0.0.1", port), timeout=2).close()


@pytest.mark.slow
def test_stops_cleanly_on_sigterm_with_a_client_connected(running: list[Running]) -> None:
    emulator = Running("--port", "0", "--idle-timeout", "60")
    running.append(emulator)
    port = emulator.port()
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(b"800,1,2\r\n")
        assert sock.recv(100) == b"800,8105\r\n"
        start = time.monotonic()
        emulator.proc.send_signal(signal.SIGTERM)
        assert emulator.proc.wait(timeout=15) == 0
        assert time.monotonic() - start < 5
        sock.settimeout(5)
        assert sock.recv(100) == b""  # the emulator closed our connection


@pytest.mark.slow
def test_sigint_with_clients_connected_prints_no_traceback(running: list[Running]) -> None:
    # Once a traceback: "Exception in callback StreamReaderProtocol...CancelledError".
    emulator = Running("--port", "0", "--idle-timeout", "60")
    running.append(emulator)
    port = emulator.port()
    with socket.create_connection(("127.0.0.1", port), timeout=5) as idle, \
            socket.create_connection(("127.0.0.1", port), timeout=5) as busy:  # fmt: skip
        busy.sendall(b"800,1,2\r\n")
        assert busy.recv(100) == b"800,8105\r\n"  # both accepted: idle came first
        emulator.proc.send_signal(signal.SIGINT)
        assert emulator.proc.wait(timeout=15) == 0
        idle.settimeout(5)
        assert idle.recv(100) == b""
    rc, err = emulator.stop()
    assert rc == 0
    assert "Traceback" not in err and "Exception in callback" not in err, err
    assert any(line.startswith("mmkuka emulator stopped") for line in emulator.rest())


def exits_2(*args: str) -> str:
    """Run ``mmkuka emulator ARGS``, which must exit 2 at once; returns its stderr."""
    result = subprocess.run(
        [sys.executable, "-m", "mmkuka._cli", "emulator", *args],
        env=_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2, result
    return result.stderr


@pytest.mark.slow
def test_bad_cell_file_exits_2_with_the_reason(tmp_path: Path) -> None:
    cell = tmp_path / "cell.toml"
    cell.write_text("[parts.0]\n", encoding="utf-8")
    err = exits_2("--port", "0", "--cell", str(cell))
    assert f"{cell}: [parts]: key '0' must be a part ID 1..99" in err


@pytest.mark.slow
def test_port_in_use_exits_2() -> None:
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        err = exits_2("--port", str(port))
    assert f"cannot start on 127.0.0.1:{port}" in err


def test_loop_option_picks_the_event_loop_and_says_which(running: list[Running]) -> None:
    emulator = Running("--port", "0", "--loop", "asyncio")
    running.append(emulator)
    port = emulator.port()
    info = emulator.lines.get(timeout=30)
    assert info is not None and "event loop: asyncio;" in info, info
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(b"800,1,2\r\n")
        assert sock.recv(100) == b"800,8105\r\n"


def test_loop_option_refuses_an_unknown_loop() -> None:
    assert "invalid choice: 'trio'" in exits_2("--port", "0", "--loop", "trio")
