"""Small loopback helpers shared by several test modules (127.0.0.1 only)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable

from mmkuka._transport import Transport
from mmkuka.protocol import default_codec
from mmkuka.protocol._framing import PADDING


class LineServer:
    """Answers each CR- or LF-terminated line with ``respond(line)``; records raw bytes.

    One thread per connection; every wait is bounded (5 s socket timeout, 1000 reads).
    """

    def __init__(self, respond: Callable[[bytes], bytes | None]) -> None:
        self.respond = respond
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
            for _ in range(1000):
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
