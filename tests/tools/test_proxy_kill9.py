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
import random
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from netutil import LineServer, mmkuka_server

from mmkuka._trace import read_trace

HOST = "127.0.0.1"
ROUNDS = 12
ROBOTS = 4


class EchoServer(LineServer):
    """Answers every line ``802,<a>,<b>`` with ``802,8101,<a>,<b>``; records the lines."""

    def __init__(self) -> None:
        self.lines: set[str] = set()
        self.lock = threading.Lock()
        super().__init__(self.answer, max_reads=1_000_000)

    def answer(self, line: bytes) -> bytes:
        with self.lock:
            self.lines.add(line.decode())
        return line.replace(b"802,", b"802,8101,", 1) + b"\r\n"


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


@pytest.mark.slow
def test_kill_9_at_any_moment_loses_no_forwarded_record(tmp_path: Path) -> None:
    rng = random.Random(17)
    server = EchoServer()
    losses: list[tuple[int, int, int, int]] = []  # round, forwarded, lost requests, lost replies
    try:
        for round_ in range(ROUNDS):
            log = tmp_path / f"round{round_}.jsonl"
            with server.lock:
                server.lines.clear()
            replies: list[list[str]] = [[] for _ in range(ROBOTS)]
            stop_at = time.monotonic() + 5
            robots = []
            with mmkuka_server("proxy", "--listen", f"{HOST}:0", "--to", f"{HOST}:{server.port}",
                               "--log", str(log), "--quiet",
                               stderr=subprocess.DEVNULL) as (proc, port):  # fmt: skip
                for ident in range(ROBOTS):
                    thread = threading.Thread(
                        target=robot, args=(port, ident, replies[ident], stop_at), daemon=True
                    )
                    thread.start()
                    robots.append(thread)
                time.sleep(rng.uniform(0.1, 0.6))  # the stream is running: kill at random
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)
            for thread in robots:
                thread.join(10)
                assert not thread.is_alive()
            records = list(read_trace(log))
            logged_requests = {r["record"] for r in records if r["dir"] == "request"}
            logged_replies = {r["record"] for r in records if r["dir"] == "reply"}
            with server.lock:
                forwarded_requests = set(server.lines)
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
