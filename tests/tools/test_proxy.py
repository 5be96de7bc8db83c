"""``mmkuka._proxy.Proxy`` and ``mmkuka proxy``: a transparent, recording relay.

Every socket is on 127.0.0.1 port 0: small per-test servers written here, or the
emulator. Every wait is bounded (socket timeouts, joins with timeouts).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from netutil import wait_for

from mmkuka import Client, MM_Init_Socket
from mmkuka._commands.proxy import listen_warning, serve
from mmkuka._proxy import Proxy, is_loopback, parse_address
from mmkuka._trace import format_record, read_trace
from mmkuka.emulator import Emulator

REPO = Path(__file__).resolve().parents[2]
PROFILE_803 = REPO / "examples" / "profile_803_layout.toml"
REPLIES = {b"800": b"800,8105\r\n", b"802": b"802,8101\r\n", b"803": b"803,8102,1,0,0,0\r\n"}

Handler = Callable[[socket.socket], None]


class Server:
    """127.0.0.1:0; runs ``handler(conn)`` per accepted connection in a thread."""

    def __init__(self, handler: Handler) -> None:
        self.handler = handler
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.threads: list[threading.Thread] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(5)
            thread = threading.Thread(target=self._run, args=(conn,), daemon=True)
            self.threads.append(thread)
            thread.start()

    def _run(self, conn: socket.socket) -> None:
        with conn, contextlib.suppress(OSError):
            self.handler(conn)

    def close(self) -> None:
        self.sock.close()
        for thread in self.threads:
            thread.join(5)


def serve_lines(conn: socket.socket) -> None:
    """Answer each line (CR LF, CR or LF) from REPLIES until EOF."""
    buf = b""
    for _ in range(10_000):
        data = conn.recv(4096)
        if not data:
            return
        buf += data
        while True:
            cuts = [i for i in (buf.find(b"\r"), buf.find(b"\n")) if i >= 0]
            if not cuts:
                break
            line, buf = buf[: min(cuts)], buf[min(cuts) + 1 :].lstrip(b"\n")
            head = line.split(b",")[0]
            conn.sendall(REPLIES.get(head, head + b",8002\r\n"))


def recv_exactly(sock: socket.socket, size: int, timeout: float = 5.0) -> bytes:
    sock.settimeout(timeout)
    out = b""
    while len(out) < size:
        data = sock.recv(size - len(out))
        if not data:
            break
        out += data
    return out


def recv_all(sock: socket.socket, timeout: float = 5.0) -> bytes:
    sock.settimeout(timeout)
    out = b""
    for _ in range(100_000):
        data = sock.recv(65536)
        if not data:
            return out
        out += data
    raise AssertionError("peer never closed")


def connect(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


@pytest.fixture
def line_server() -> Iterator[Server]:
    srv = Server(serve_lines)
    yield srv
    srv.close()


# -- bytes through the relay ------------------------------------------------------------

ROBOT_PIECES = [b"80", b"2,1,", b"1\r", b"803,1\r\n", b"800,1", b",1\n"]
SERVER_PIECES = [b"802,81", b"01\r", b"803,8102,1,0,0,0\r", b"\n800,8105", b"\n"]


@pytest.mark.slow
def test_bytes_identical_with_split_and_cr_only_records(tmp_path: Path) -> None:
    received: list[bytes] = []

    def script(conn: socket.socket) -> None:
        # Read the whole robot stream, then answer in pieces, pausing so that each
        # piece is its own TCP segment.
        received.append(recv_exactly(conn, sum(map(len, ROBOT_PIECES))))
        for piece in SERVER_PIECES:
            conn.sendall(piece)
            time.sleep(0.02)

    srv = Server(script)
    log = tmp_path / "proxy.jsonl"
    try:
        with Proxy(target=("127.0.0.1", srv.port), log=log) as proxy:
            robot = connect(proxy.port)
            for piece in ROBOT_PIECES:
                robot.sendall(piece)
                time.sleep(0.02)
            got = recv_exactly(robot, sum(map(len, SERVER_PIECES)))
            robot.close()
            assert wait_for(lambda: proxy.active_connections == 0)
    finally:
        srv.close()
    assert received == [b"".join(ROBOT_PIECES)]
    assert got == b"".join(SERVER_PIECES)

    records = list(read_trace(log))
    requests = [r for r in records if r["dir"] == "request"]
    replies = [r for r in records if r["dir"] == "reply"]
    assert [r["raw"] for r in requests] == ["802,1,1\r", "803,1\r\n", "800,1,1\n"]
    assert [r["raw"] for r in replies] == ["802,8101\r", "803,8102,1,0,0,0\r", "\n800,8105\n"]
    assert "".join(r["raw"] for r in requests).encode() == b"".join(ROBOT_PIECES)
    assert "".join(r["raw"] for r in replies).encode() == b"".join(SERVER_PIECES)
    assert all(r["error"] is None for r in requests + replies)
    assert replies[0]["decoded"]["routine"] == "MSR_Measure_Feature"
    assert replies[1]["decoded"]["outputs"]["Judge"] == 1
    for record in records:
        assert record["source"] == "proxy" and record["conn"] == 1
        assert record["peer"].startswith("127.0.0.1:") and record["ts"].endswith("+00:00")
    dirs = [r["dir"] for r in records]
    assert dirs[0] == "open" and dirs[-1] == "close" and dirs.count("eof") == 2
    assert "robot finished sending first" in records[-1]["note"]


def test_arbitrary_bytes_are_relayed_unchanged() -> None:
    def echo(conn: socket.socket) -> None:
        for _ in range(10_000):
            data = conn.recv(65536)
            if not data:
                return
            conn.sendall(data)

    blob = random.Random(5).randbytes(200_000)
    srv = Server(echo)
    records: list[dict[str, Any]] = []
    try:
        with Proxy(target=("127.0.0.1", srv.port), on_record=records.append) as proxy:
            robot = connect(proxy.port)
            sender = threading.Thread(target=robot.sendall, args=(blob,))
            sender.start()
            got = recv_exactly(robot, len(blob))
            sender.join(5)
            robot.close()
    finally:
        srv.close()
    assert got == blob
    assert any(r.get("error") for r in records)  # garbage is marked, never fatal


def test_half_close_is_propagated_both_ways() -> None:
    def script(conn: socket.socket) -> None:
        request = recv_all(conn)  # until the robot's half-close reaches us
        conn.sendall(REPLIES[request.split(b",")[0]])
        conn.shutdown(socket.SHUT_WR)
        recv_all(conn)

    srv = Server(script)
    records: list[dict[str, Any]] = []
    try:
        with Proxy(target=("127.0.0.1", srv.port), on_record=records.append) as proxy:
            robot = connect(proxy.port)
            robot.sendall(b"800,1,1\r\n")
            robot.shutdown(socket.SHUT_WR)
            assert recv_all(robot) == b"800,8105\r\n"  # then EOF: the server's half-close
            robot.close()
            assert wait_for(lambda: proxy.active_connections == 0)
    finally:
        srv.close()
    eofs = [r["note"] for r in records if r["dir"] == "eof"]
    assert eofs == ["robot finished sending", "server finished sending"]


def test_concurrent_and_sequential_connections(line_server: Server, tmp_path: Path) -> None:
    log = tmp_path / "many.jsonl"
    errors: list[BaseException] = []

    def robot(persistent: bool) -> None:
        try:
            with Client(host="127.0.0.1", port=proxy.port, timeout=5,
                        persistent=persistent) as client:  # fmt: skip
                for _ in range(5):
                    assert client.switch_project(1, 1) is None
                    assert client.end_measure(1).judge == 1
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    with Proxy(target=("127.0.0.1", line_server.port), log=log) as proxy:
        threads = [threading.Thread(target=robot, args=(i % 2 == 0,)) for i in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(30)
        assert wait_for(lambda: proxy.active_connections == 0)
    assert not errors, errors
    records = list(read_trace(log))
    opens = [r["conn"] for r in records if r["dir"] == "open"]
    assert len(opens) == len(set(opens)) == 4 * 10 + 4  # 4 per-command robots, 4 persistent
    by_conn: dict[int, list[str]] = {}
    for record in records:
        if record["dir"] in ("request", "reply"):
            by_conn.setdefault(record["conn"], []).append(record["record"])
            assert record["error"] is None
    for lines in by_conn.values():
        for request, reply in zip(lines[::2], lines[1::2], strict=True):
            assert reply.split(",")[0] == request.split(",")[0]
    assert sum(len(v) for v in by_conn.values()) == 8 * 10 * 2


def test_target_down_closes_the_robot_connection_promptly() -> None:
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))  # bound but not listening: refused
    records: list[dict[str, Any]] = []
    try:
        with Proxy(target=("127.0.0.1", holder.getsockname()[1]),
                   on_record=records.append) as proxy:  # fmt: skip
            robot = connect(proxy.port)
            start = time.monotonic()
            robot.sendall(b"800,1,1\r\n")
            # Closed with our request unread, the kernel may answer RST: also fine.
            with contextlib.suppress(ConnectionResetError):
                assert recv_all(robot, timeout=3) == b""
            assert time.monotonic() - start < 1.5
            robot.close()
            assert wait_for(lambda: proxy.active_connections == 0)
    finally:
        holder.close()
    assert [r["dir"] for r in records] == ["open", "error", "close"]
    assert "cannot connect to target" in records[1]["error"]


def test_at_the_limit_a_new_connection_replaces_the_one_silent_longest(
    line_server: Server,
) -> None:
    records: list[dict[str, Any]] = []
    with Proxy(target=("127.0.0.1", line_server.port), max_connections=1,
               on_record=records.append) as proxy:  # fmt: skip
        first = connect(proxy.port)
        first.sendall(b"800,1,1\r\n")
        assert recv_exactly(first, 10) == b"800,8105\r\n"
        second = connect(proxy.port)
        second.sendall(b"802,1,1\r\n")  # served: the first made room
        assert recv_exactly(second, 10) == b"802,8101\r\n"
        assert recv_all(first, timeout=3) == b""
        first.close()
        second.close()
    closes = [r for r in records if r["dir"] == "close" and r["conn"] == 1]
    assert len(closes) == 1 and "closed to make room for #2" in closes[0]["note"]


def test_stop_ends_open_connections_and_flushes_the_log(
    line_server: Server, tmp_path: Path
) -> None:
    log = tmp_path / "stop.jsonl"
    proxy = Proxy(target=("127.0.0.1", line_server.port), log=log).start()
    robot = connect(proxy.port)
    robot.sendall(b"802,1,1\r\n")
    assert recv_exactly(robot, 10) == b"802,8101\r\n"
    # Flushed per line: the records are on disk while the proxy still runs.
    assert wait_for(lambda: sum(1 for _ in read_trace(log)) >= 3)
    start = time.monotonic()
    proxy.stop()
    assert time.monotonic() - start < 2.0
    assert recv_all(robot, timeout=3) == b""
    robot.close()
    assert proxy.active_connections == 0
    assert list(read_trace(log))[-1]["dir"] == "close"
    proxy.stop()  # idempotent


def test_undecodable_records_are_marked_for_log_and_terminal() -> None:
    def script(conn: socket.socket) -> None:
        recv_exactly(conn, len(b"803,1\r\n"))
        conn.sendall(b"803,8102,0,1,2,3\r\n")
        recv_all(conn)

    srv = Server(script)
    lines: list[str] = []
    try:
        with Proxy(target=("127.0.0.1", srv.port), profile=PROFILE_803,
                   on_record=lambda r: lines.append(format_record(r))) as proxy:  # fmt: skip
            robot = connect(proxy.port)
            robot.sendall(b"803,1\r\n")
            assert recv_exactly(robot, 18) == b"803,8102,0,1,2,3\r\n"  # forwarded anyway
            robot.close()
            assert wait_for(lambda: proxy.active_connections == 0)
    finally:
        srv.close()
    request = next(line for line in lines if "robot>server" in line)
    reply = next(line for line in lines if "server>robot" in line)
    assert request.endswith("#1 robot>server 803,1\\r\\n  MSR_End_Measure Robot_ID=1")
    assert "803,8102,0,1,2,3\\r\\n  [UNDECODED: " in reply and "Judge" in reply


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="max_connections"):
        Proxy(max_connections=0)
    with pytest.raises(ValueError, match="timeout"):
        Proxy(connect_timeout=0)
    with pytest.raises(RuntimeError, match="not started"):
        _ = Proxy().port


@pytest.mark.parametrize("host", ["", "   "])
def test_an_empty_listen_host_is_refused_not_every_interface(host: str) -> None:
    with pytest.raises(ValueError, match=r"0\.0\.0\.0"):
        Proxy(listen=(host, 0))


@pytest.mark.parametrize("listen", [("127.0.0.1", -1), ("127.0.0.1", 65536), ("127.0.0.1", True),
                                    ("127.0.0.1",), "127.0.0.1:0", (None, 0)])  # fmt: skip
def test_a_bad_listen_address_is_refused(listen: Any) -> None:
    with pytest.raises(ValueError, match="listen"):
        Proxy(listen=listen)


def test_the_class_warns_about_a_non_loopback_listen_address(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import mmkuka._proxy

    with caplog.at_level(logging.WARNING, logger="mmkuka.proxy"), Proxy():
        pass
    assert not [r for r in caplog.records if "not a loopback" in r.getMessage()]
    # Pretend 127.0.0.1 is public rather than really exposing a port.
    monkeypatch.setattr(mmkuka._proxy, "is_loopback", lambda host: False)
    with caplog.at_level(logging.WARNING, logger="mmkuka.proxy"), Proxy() as proxy:
        port = proxy.port
    warned = [r for r in caplog.records if "not a loopback" in r.getMessage()]
    assert len(warned) == 1 and warned[0].levelno == logging.WARNING
    assert f"127.0.0.1:{port}" in warned[0].getMessage()


def test_addresses_and_the_loopback_warning() -> None:
    assert parse_address("127.0.0.1:4000") == ("127.0.0.1", 4000)
    assert parse_address("4000") == ("127.0.0.1", 4000)
    assert parse_address("[::1]:0") == ("::1", 0)
    for bad in ("host:", ":80", "h:99999", "h:x"):
        with pytest.raises(ValueError):
            parse_address(bad)
    assert is_loopback("127.0.0.2") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.174.1")
    assert listen_warning("127.0.0.1") is None
    warning = listen_warning("0.0.0.0")
    assert warning is not None and "reachable from other machines" in warning


# -- the command line ---------------------------------------------------------------------


def proxy_args(**overrides: Any) -> argparse.Namespace:
    values = {
        "listen": "127.0.0.1:0", "to": "127.0.0.1:9", "log": None, "profile": None,
        "quiet": False, "max_connections": 64, "connect_timeout": 2.0, "duration": None,
    }  # fmt: skip
    values.update(overrides)
    return argparse.Namespace(**values)


def test_cli_prints_one_readable_line_per_record(
    line_server: Server, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    started: list[Proxy] = []
    stop = threading.Event()
    args = proxy_args(to=f"127.0.0.1:{line_server.port}", log=str(tmp_path / "cli.jsonl"))
    runner = threading.Thread(
        target=serve, args=(args,), kwargs={"ready": started.append, "stop": stop}
    )
    runner.start()
    try:
        assert wait_for(lambda: bool(started))
        with Client(host="127.0.0.1", port=started[0].port, timeout=3) as client:
            client.measure_feature(1, 1)
        assert wait_for(lambda: started[0].active_connections == 0)
    finally:
        stop.set()
        runner.join(5)
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("mmkuka proxy: listening on 127.0.0.1:")
    assert any(" robot>server 802,1,1\\r\\n  MSR_Measure_Feature RobotID=1 Index_Num=1" in line
               for line in out)  # fmt: skip
    assert any(" server>robot 802,8101\\r\\n  MSR_Measure_Feature status 8101 OK" in line
               for line in out)  # fmt: skip
    assert out[-1] == "mmkuka proxy: stopped"
    assert len(list(read_trace(tmp_path / "cli.jsonl"))) >= 4


@pytest.mark.slow
def test_cli_quiet_and_duration(line_server: Server, capsys: pytest.CaptureFixture[str]) -> None:
    args = proxy_args(to=f"127.0.0.1:{line_server.port}", quiet=True, duration=0.3)
    start = time.monotonic()
    assert serve(args) == 0
    assert time.monotonic() - start < 2.0
    assert "robot>server" not in capsys.readouterr().out


def test_cli_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert serve(proxy_args(listen="nope:x")) == 2
    assert serve(proxy_args(to="127.0.0.1:0")) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text('request_terminator = "X"\n')
    assert serve(proxy_args(profile=str(bad))) == 2
    assert "bad terminator" in capsys.readouterr().err
    assert serve(proxy_args(log=str(tmp_path / "no" / "such" / "dir.jsonl"))) == 2


@pytest.mark.slow
def test_proxy_as_a_real_subprocess(line_server: Server, tmp_path: Path) -> None:
    log = tmp_path / "sub.jsonl"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmkuka._cli", "proxy", "--listen", "127.0.0.1:0",
         "--to", f"127.0.0.1:{line_server.port}", "--log", str(log)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=REPO,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().decode()  # blocks until the proxy is listening
        assert first.startswith("mmkuka proxy: listening on 127.0.0.1:"), first
        port = int(first.split("listening on 127.0.0.1:")[1].split(",")[0])
        with Client(host="127.0.0.1", port=port, timeout=3) as client:
            assert client.switch_project(1, 1) is None
        assert wait_for(lambda: any(r["dir"] == "close" for r in read_trace(log)))
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, err
    assert b"robot>server 800,1,1" in out and b"mmkuka proxy: stopped" in out
    assert [r["record"] for r in read_trace(log) if r["dir"] == "reply"] == ["800,8105"]


# -- between a client and the emulator ----------------------------------------------------


def test_client_proxy_emulator_bytes_identical_with_split_and_cr_only(tmp_path: Path) -> None:
    profile = tmp_path / "cr.toml"
    profile.write_text('request_terminator = "\\r"\nreply_terminator = "\\r"\n')
    client_log, proxy_log, emu_log = (tmp_path / n for n in ("c.jsonl", "p.jsonl", "e.jsonl"))
    with Emulator(profile=profile, log=emu_log) as emulator:
        emulator.inject("MSR_End_Measure", "split", chunk=3, pause=0.01)
        with Proxy(target=("127.0.0.1", emulator.port), log=proxy_log, profile=profile) as proxy:
            with Client(host="127.0.0.1", port=proxy.port, timeout=5, profile=profile,
                        trace=client_log) as client:  # fmt: skip
                client.start_measure(1, "part01", "sn001", 1)
                client.measure_feature(1, 1)
                assert client.end_measure(1).judge == 1
            assert wait_for(lambda: proxy.active_connections == 0)

    def stream(path: Path, direction: str) -> bytes:
        return "".join(r["raw"] for r in read_trace(path) if r["dir"] == direction).encode()

    sent = stream(client_log, "request")
    assert sent.count(b"\r") == 3 and b"\n" not in sent  # CR-only records
    assert stream(proxy_log, "request") == sent
    replies = stream(client_log, "reply")
    assert replies == stream(proxy_log, "reply") == stream(emu_log, "reply")
    assert replies.endswith(b"803,8102,1,0,0,0\r")
    proxy_replies = [r for r in read_trace(proxy_log) if r["dir"] == "reply"]
    assert all(r["error"] is None for r in proxy_replies)


def test_concurrent_krl_sessions_through_the_proxy_to_the_emulator(tmp_path: Path) -> None:
    errors: list[BaseException] = []
    with Emulator() as emulator, Proxy(target=("127.0.0.1", emulator.port)) as proxy:
        xml = tmp_path / "XML_Loop.xml"
        text = (REPO / "XML_Kuka_MSR.xml").read_text().replace("192.168.174.1", "127.0.0.1")
        xml.write_text(text.replace("<PORT>4000<", f"<PORT>{proxy.port}<"))
        results: list[int] = []

        def robot(part: int) -> None:
            try:
                session = MM_Init_Socket(str(xml), 20, 30, 5)
                with session:
                    out = session.MSR_Start_Measure(part, "part", f"sn{part}", 1)
                    assert out.MSR_Status == 8100
                    assert session.MSR_Measure_Feature(part, 1) == 8101
                    results.append(session.MSR_End_Measure(part).MSR_Status)
            except BaseException as exc:
                errors.append(exc)

        threads = [threading.Thread(target=robot, args=(p,)) for p in (1, 2, 1, 2)]
        for thread in threads[:2]:
            thread.start()
        for thread in threads[:2]:
            thread.join(20)
        for thread in threads[2:]:
            thread.start()
        for thread in threads[2:]:
            thread.join(20)
    assert not errors, errors
    assert results == [8102] * 4
