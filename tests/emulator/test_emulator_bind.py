"""Issue 6 item 9: the emulator binds loopback unless told otherwise, and then warns.

``Emulator()`` and ``mmkuka emulator`` (subprocess, ``--port 0``) listen on 127.0.0.1
only — checked from the bound socket and, where Linux shows it, from the kernel's own
table of listening sockets (``/proc/net/tcp``). ``--host 0.0.0.0`` binds every interface
and prints a warning; the test connects to 127.0.0.1 only, never to another address.
An empty host (which ``getaddrinfo`` would turn into "every interface") is refused.
"""

from __future__ import annotations

import inspect
import logging
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mmkuka.emulator import Emulator
from mmkuka.emulator._server import is_loopback

HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[2]
LISTENING = re.compile(r"^mmkuka emulator listening on (\S+):(\d+)$", re.MULTILINE)
NOT_LOOPBACK = "not a loopback address"

posix_only = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")


def listeners(port: int) -> set[str] | None:
    """The local addresses the kernel has listening on ``port`` (IPv4 and IPv6), as
    dotted or colon text; None where ``/proc/net/tcp`` does not exist."""
    tables = [Path("/proc/net/tcp"), Path("/proc/net/tcp6")]
    if not tables[0].exists():
        return None
    found: set[str] = set()
    for table in tables:
        if not table.exists():
            continue
        for row in table.read_text().splitlines()[1:]:
            fields = row.split()
            address, hex_port = fields[1].rsplit(":", 1)
            if int(hex_port, 16) != port or fields[3] != "0A":  # 0A: LISTEN
                continue
            # Each 32-bit word is printed in host byte order.
            raw = b"".join(
                int(address[i : i + 8], 16).to_bytes(4, sys.byteorder)
                for i in range(0, len(address), 8)
            )
            family = socket.AF_INET if len(raw) == 4 else socket.AF_INET6
            found.add(socket.inet_ntop(family, raw))
    return found


def ask(port: int, line: bytes) -> bytes:
    with socket.create_connection((HOST, port), timeout=10) as sock:
        sock.sendall(line)
        got = b""
        while not got.endswith(b"\r\n"):
            chunk = sock.recv(100)
            assert chunk, f"closed after {got!r}"
            got += chunk
        return got


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def run_cli(*args: str) -> tuple[str, int, str, str]:
    """Start ``mmkuka emulator --port 0 ARGS``, read the address it prints, check what
    the kernel has listening, talk to it on 127.0.0.1, stop it with SIGTERM.

    Returns:
        (host printed, port, the rest of stdout, stderr).
    """
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmkuka._cli", "emulator", "--port", "0", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # printed (flushed) once it listens
        match = LISTENING.match(first.rstrip("\n"))
        assert match, (first, proc.poll())
        host, port = match.group(1), int(match.group(2))
        assert ask(port, b"800,1,1\r\n") == b"800,8105\r\n"
        kernel = listeners(port)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=20)
    if kernel is not None:
        assert kernel == {"0.0.0.0" if host == "0.0.0.0" else HOST}, kernel
    return host, port, out, err


# -- the library ----------------------------------------------------------------------


def test_emulator_default_binds_127_0_0_1_only(caplog: pytest.LogCaptureFixture) -> None:
    assert inspect.signature(Emulator).parameters["host"].default == HOST
    with caplog.at_level(logging.WARNING, logger="mmkuka.emulator"), Emulator() as emulator:
        assert emulator.host == HOST and is_loopback(emulator.host)
        kernel = listeners(emulator.port)
        if kernel is not None:
            assert kernel == {HOST}
        assert ask(emulator.port, b"800,1,1\r\n") == b"800,8105\r\n"
    assert not any(NOT_LOOPBACK in r.getMessage() for r in caplog.records)


def test_localhost_is_loopback_without_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="mmkuka.emulator"):
        with Emulator(host="localhost") as emulator:
            assert is_loopback(emulator.host)
    assert not any(NOT_LOOPBACK in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("host", ["", "  "])
def test_an_empty_host_is_refused_not_every_interface(host: str) -> None:
    with pytest.raises(ValueError, match="give an address to bind"):
        Emulator(host=host)


def test_every_interface_when_asked_and_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="mmkuka.emulator"):
        with Emulator(host="0.0.0.0") as emulator:
            assert emulator.host == "0.0.0.0"
            assert ask(emulator.port, b"800,1,1\r\n") == b"800,8105\r\n"  # via 127.0.0.1
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(NOT_LOOPBACK in m and "no authentication" in m for m in warnings), warnings


# -- the command ----------------------------------------------------------------------


@posix_only
@pytest.mark.slow
def test_cli_default_binds_127_0_0_1_only_without_a_warning() -> None:
    host, _, _, err = run_cli()
    assert host == HOST
    assert "WARNING" not in err and NOT_LOOPBACK not in err


@posix_only
@pytest.mark.slow
def test_cli_host_0_0_0_0_binds_every_interface_and_warns() -> None:
    host, _, _, err = run_cli("--host", "0.0.0.0")
    assert host == "0.0.0.0"
    # Once: the emulator's own warning, shown by the command line (not a second copy).
    warnings = [line for line in err.splitlines() if "WARNING" in line]
    assert len(warnings) == 1, err
    assert warnings[0].startswith("mmkuka emulator: WARNING: emulator listening on 0.0.0.0:")
    assert warnings[0].endswith(
        "which is not a loopback address: anyone who can reach it can drive it "
        "(it has no authentication)"
    )


def test_cli_empty_host_exits_2() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "mmkuka._cli", "emulator", "--port", "0", "--host", ""],
        env=_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2
    assert "give an address to bind" in result.stderr
    assert "listening" not in result.stdout
