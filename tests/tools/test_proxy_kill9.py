"""``mmkuka proxy --log``: a ``kill -9`` at any moment loses no record that was forwarded.

Each record is written and flushed to the log before its last byte is forwarded, so
every request the server received and every reply a robot received is in the log,
whenever the proxy dies. Before, the record was forwarded first and written after: in
most kills some replies the robots already held were missing from the log.

Real ``SIGKILL`` of a real ``mmkuka proxy`` subprocess, at a random moment of a stream of
exchanges from several robots; bounded rounds, bounded time per round.
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mmkuka._trace import read_trace

HOST = "127.0.0.1"
REPO = Path(__file__).resolve().parents[2]
ROUNDS = 12
ROBOTS = 4


class EchoServer:
    """Answers every line ``802,<a>,<b>`` with ``802,8101,<a>,<b>``; records the lines."""

    def __init__(self) -> None:
        self.sock = socket.create_server((HOST, 0))
        self.port = self.sock.getsockname()[1]
        self.received: set[str] = set()
        self.lock = threading.Lock()
        self.threads: list[threading.Thread] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            thread = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            self.threads.append(thread)
            thread.start()

    def _serve(self, conn: socket.socket) -> None:
        conn.settimeout(10)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        buf = b""
        with conn, contextlib.suppress(OSError):
            for _ in range(100_000):
                data = conn.recv(65536)
                if not data:
                    return
                buf += data
                while b"\r\n" in buf:
                    line, buf = buf.split(b"\r\n", 1)
                    with self.lock:
                        self.received.add(line.decode())
                    conn.sendall(line.replace(b"802,", b"802,8101,", 1) + b"\r\n")

    def close(self) -> None:
        self.sock.close()
        for thread in self.threads:
            thread.join(10)


def robot(port: int, ident: int, received: list[str], stop_at: float) -> None:
    """Exchange lines until the proxy dies (or the time is up); keep whole replies."""
    with contextlib.suppress(OSError), socket.create_connection((HOST, port), timeout=5) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        buf = b""
        for n in range(100_000):
            if time.monotonic() > stop_at:
                return
            sock.sendall(b"802,%d,%d\r\n" % (ident, n))
            while b"\r\n" not in buf:
                data = sock.recv(65536)
                if not data:
                    return
                buf += data
            line, buf = buf.split(b"\r\n", 1)
            received.append(line.decode())


def start_proxy(target: int, log: Path) -> tuple[subprocess.Popen[bytes], int]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmkuka", "proxy", "--listen", f"{HOST}:0",
         "--to", f"{HOST}:{target}", "--log", str(log), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
        env=env, cwd=REPO,
    )  # fmt: skip
    assert proc.stdout is not None
    first = proc.stdout.readline().decode()
    assert f"listening on {HOST}:" in first, first
    return proc, int(first.split(f"listening on {HOST}:")[1].split(",")[0])


@pytest.mark.slow
def test_kill_9_at_any_moment_loses_no_forwarded_record(tmp_path: Path) -> None:
    rng = random.Random(17)
    server = EchoServer()
    losses: list[tuple[int, int, int, int]] = []  # round, forwarded, lost requests, lost replies
    try:
        for round_ in range(ROUNDS):
            log = tmp_path / f"round{round_}.jsonl"
            proc, port = start_proxy(server.port, log)
            with server.lock:
                server.received.clear()
            replies: list[list[str]] = [[] for _ in range(ROBOTS)]
            stop_at = time.monotonic() + 5
            robots = [
                threading.Thread(target=robot, args=(port, i, replies[i], stop_at), daemon=True)
                for i in range(ROBOTS)
            ]
            try:
                for thread in robots:
                    thread.start()
                time.sleep(rng.uniform(0.1, 0.6))  # the stream is running: kill at random
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(5)
            for thread in robots:
                thread.join(10)
                assert not thread.is_alive()
            records = list(read_trace(log))
            logged_requests = {r["record"] for r in records if r["dir"] == "request"}
            logged_replies = {r["record"] for r in records if r["dir"] == "reply"}
            with server.lock:
                forwarded_requests = set(server.received)
            got = {line for lines in replies for line in lines}
            assert got, "no exchange completed before the kill"
            lost_requests = forwarded_requests - logged_requests
            lost_replies = got - logged_replies
            losses.append((round_, len(got), len(lost_requests), len(lost_replies)))
    finally:
        server.close()
    lossy = [entry for entry in losses if entry[2] or entry[3]]
    total = sum(entry[1] for entry in losses)
    print(f"{ROUNDS} kills, {total} replies received by robots, rounds with losses: {lossy}")
    assert not lossy, f"(round, replies received, requests lost, replies lost): {lossy}"
