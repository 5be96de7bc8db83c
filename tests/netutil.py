"""Small loopback helpers shared by several test modules (127.0.0.1 only)."""

from __future__ import annotations

import contextlib
import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from mmkuka._transport import Transport
from mmkuka.protocol import default_codec
from mmkuka.protocol._framing import PADDING

REPO = Path(__file__).resolve().parents[1]
_LISTENING = re.compile(r"listening on \[?[0-9a-fA-F.:]+\]?:(\d+)")


class LineServer:
    """Answers each CR- or LF-terminated line with ``respond(line)``; records raw bytes.

    One thread per connection; every wait is bounded (5 s socket timeout, ``max_reads``
    reads per connection).
    """

    def __init__(self, respond: Callable[[bytes], bytes | None], *, max_reads: int = 1000) -> None:
        self.respond = respond
        self.max_reads = max_reads
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.connections = 0
        self.received: list[bytes] = []
        self._open: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._accepter = threading.Thread(target=self._accept, daemon=True)
        self._accepter.start()

    def _accept(self) -> None:
        while True:  # ends when close() closes the listening socket
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            self.received.append(b"")
            self._open.append(conn)
            thread = threading.Thread(
                target=self._serve, args=(conn, len(self.received) - 1), daemon=True
            )
            self._threads.append(thread)
            thread.start()

    def _serve(self, conn: socket.socket, index: int) -> None:
        conn.settimeout(5)
        buf = b""
        with conn:
            for _ in range(self.max_reads):
                try:
                    data = conn.recv(4096)
                except OSError:
                    return
                if not data:
                    return
                self.received[index] += data
                buf += data
                while True:
                    cut = min((i for i in (buf.find(b"\r"), buf.find(b"\n")) if i >= 0),
                              default=-1)  # fmt: skip
                    if cut < 0:
                        break
                    line, buf = buf[:cut], buf[cut + 1 :].lstrip(b"\n")
                    answer = self.respond(line)
                    if answer:
                        conn.sendall(answer)

    def close(self) -> None:
        """Stop accepting, end every open connection and wait for its thread.

        Leak checks in later tests count threads and descriptors: nothing of this
        server may outlive it.
        """
        # close() alone does not wake a thread blocked in accept(); shutdown() does.
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()
        self._accepter.join(5)
        for conn in list(self._open):
            with contextlib.suppress(OSError):  # already closed by its handler or client
                conn.shutdown(socket.SHUT_RDWR)
        for thread in self._threads:
            thread.join(5)


def closed_by_peer(sock: socket.socket, timeout: float = 10.0) -> bool:
    """True if the peer closes (EOF or reset) within ``timeout``; data is drained."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            if not sock.recv(65536):
                return True
        except (ConnectionResetError, BrokenPipeError):
            return True
        except TimeoutError:
            return False
    return False


def exchange_line(transport: Transport, line: bytes, deadline: float) -> bytes:
    """Send one request line through ``transport``; return the reply record (stripped).

    Transport tests speak in wire lines; the transport takes request events, so the
    line is decoded (as a server would) and sent as it is.
    """
    record = line.rstrip(b"\r\n")
    request = default_codec().decode_request(record, line)
    return transport.exchange(request, deadline).raw.strip(PADDING)


def read_reply(sock: socket.socket) -> bytes:
    """Read up to the first CR LF (at most 100 reads); the bytes, terminator included."""
    data = b""
    for _ in range(100):
        if data.endswith(b"\r\n"):
            break
        chunk = sock.recv(4096)
        if not chunk:
            break
        data += chunk
    return data


def ask(port: int, line: bytes, timeout: float = 5.0) -> bytes:
    """One KUKA-style exchange on 127.0.0.1: connect, send ``line`` CR LF, read the reply
    line, close. Returns the reply without surrounding whitespace."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        sock.sendall(line + b"\r\n")
        return read_reply(sock).strip()


def wait_for(predicate: Callable[[], bool], timeout: float = 10.0) -> bool:
    """Poll ``predicate`` every 10 ms until it holds or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@contextlib.contextmanager
def mmkuka_server(
    *args: str, stderr: int | None = subprocess.PIPE
) -> Iterator[tuple[subprocess.Popen[bytes], int]]:
    """Run ``python -m mmkuka ARGS`` (the emulator or the proxy) from this checkout.

    Reads stdout up to the ``listening on HOST:PORT`` line and yields ``(process,
    port)``; a process still running at the end is killed (bounded waits).
    """
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmkuka", *args],
        stdout=subprocess.PIPE, stderr=stderr, stdin=subprocess.DEVNULL, env=env, cwd=REPO,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().decode()
        match = _LISTENING.search(first)
        assert match, f"no 'listening on' line: {first!r}"
        yield proc, int(match.group(1))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
