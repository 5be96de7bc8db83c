"""The servers of ``benchmarks/run.py``, each run in its own process (its own GIL).

    python benchmarks/servers.py minimal             # the raw-socket floor
    python benchmarks/servers.py bare [--loop uvloop]  # a bare asyncio.Protocol server
    python benchmarks/servers.py emulator --cell F   # `mmkuka emulator --port 0 --cell F`
    python benchmarks/servers.py --cpus 1 minimal    # pinned to CPU 1 (all its threads)

Both bind 127.0.0.1 on a free port, print ``... listening on 127.0.0.1:PORT`` (flushed)
and serve until SIGTERM/SIGINT or until their standard input closes, so a benchmark
that dies, even by SIGKILL, never leaves a server behind (and none lives longer than
:data:`MAX_LIFETIME_S` in any case).

``minimal`` is as light as a server can be in Python: one thread, one ``selectors``
loop (epoll on Linux), no framing beyond counting LF bytes, and the same fixed answer
``802,8101\\r\\n`` to every request line. It is the server half of the physical floor.

``bare`` is the least an event-loop server can do: one :class:`asyncio.Protocol` per
connection, the same LF counting and fixed answer as ``minimal``, on the standard loop
(``--loop asyncio``, the default) or on uvloop (``--loop uvloop``). It is the floor of
the emulator's own cost: the emulator on the same loop minus this is mmkuka's work.

``emulator`` is the real command line (:func:`mmkuka._cli.main`), unchanged (pass
``--loop asyncio`` or ``--loop uvloop`` through to it).
"""

from __future__ import annotations

import asyncio
import os
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable

HOST = "127.0.0.1"  # loopback only
REPLY = b"802,8101\r\n"
MAX_LIFETIME_S = 1800.0  # a last resort: no server outlives half an hour


def _exit_when_stdin_closes(on_close: Callable[[], object]) -> None:
    def watch() -> None:
        try:
            while sys.stdin.buffer.read(4096):
                pass
        except (OSError, ValueError):
            pass
        on_close()

    threading.Thread(target=watch, name="stdin-watchdog", daemon=True).start()


def serve_minimal() -> int:
    """Answer every LF-terminated line with :data:`REPLY` until told to stop."""
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind((HOST, 0))
    listener.listen(1024)
    listener.setblocking(False)
    wake_r, wake_w = socket.socketpair()
    selector = selectors.DefaultSelector()
    selector.register(listener, selectors.EVENT_READ)
    selector.register(wake_r, selectors.EVENT_READ)
    _exit_when_stdin_closes(lambda: wake_w.send(b"x"))
    signal.signal(signal.SIGTERM, lambda *_: wake_w.send(b"x"))
    tails: dict[socket.socket, bytes] = {}  # bytes after the last LF, per connection
    print(f"minimal server listening on {HOST}:{listener.getsockname()[1]}", flush=True)
    deadline = time.monotonic() + MAX_LIFETIME_S
    try:
        while time.monotonic() < deadline:
            for key, _ in selector.select(timeout=1.0):
                sock = key.fileobj
                assert isinstance(sock, socket.socket)
                if sock is wake_r:
                    return 0
                if sock is listener:
                    try:
                        conn, _ = listener.accept()
                    except OSError:  # gone before accept, or out of descriptors
                        continue
                    conn.setblocking(True)  # only read when readable; replies are tiny
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    selector.register(conn, selectors.EVENT_READ)
                    tails[conn] = b""
                    continue
                try:
                    data = sock.recv(65536)
                except OSError:
                    data = b""
                if data:
                    data = tails[sock] + data
                    end = data.rfind(b"\n")
                    try:
                        if end != -1:
                            sock.sendall(REPLY * data.count(b"\n", 0, end + 1))
                    except OSError:
                        pass  # the peer is gone: close below
                    else:
                        tails[sock] = data[end + 1 :][-65536:]
                        continue
                selector.unregister(sock)
                del tails[sock]
                sock.close()
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        for sock in list(tails):
            sock.close()
        selector.close()
        listener.close()


class BareProtocol(asyncio.Protocol):
    """The bare protocol: :data:`REPLY` for every LF received, nothing else."""

    transport: asyncio.Transport
    tail = b""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]  # uvloop's: not a subclass

    def data_received(self, data: bytes) -> None:
        data = self.tail + data
        end = data.rfind(b"\n")
        if end != -1:
            self.transport.write(REPLY * data.count(b"\n", 0, end + 1))
        self.tail = data[end + 1 :][-65536:]

    def eof_received(self) -> bool:
        return False  # close


def serve_bare(args: list[str]) -> int:
    """Serve :class:`BareProtocol` on the loop ``--loop`` names until told to stop."""
    loop_name = args[1] if args[:1] == ["--loop"] and len(args) > 1 else "asyncio"
    if loop_name == "uvloop":
        import uvloop

        loop = uvloop.new_event_loop()
    else:
        loop = asyncio.new_event_loop()
    stop = asyncio.Event()

    async def main() -> None:
        server = await loop.create_server(BareProtocol, HOST, 0, backlog=1024)
        port = server.sockets[0].getsockname()[1]
        print(f"bare {loop_name} server listening on {HOST}:{port}", flush=True)
        await stop.wait()
        server.close()

    def wake() -> None:
        loop.call_soon_threadsafe(stop.set)

    _exit_when_stdin_closes(wake)
    signal.signal(signal.SIGTERM, lambda *_: wake())
    timer = threading.Timer(MAX_LIFETIME_S, wake)
    timer.daemon = True
    timer.start()
    try:
        loop.run_until_complete(main())
    except KeyboardInterrupt:
        pass
    finally:
        loop.close()
    return 0


def serve_emulator(args: list[str]) -> int:
    """Run ``mmkuka emulator --host 127.0.0.1 --port 0 ARGS`` until told to stop."""
    from mmkuka._cli import main

    # The command stops cleanly on SIGTERM: turn a closed stdin into one.
    def stop() -> None:
        os.kill(os.getpid(), signal.SIGTERM)

    _exit_when_stdin_closes(stop)
    timer = threading.Timer(MAX_LIFETIME_S, stop)
    timer.daemon = True
    timer.start()
    return main(["emulator", "--host", HOST, "--port", "0", *args])


def main(argv: list[str]) -> int:
    if len(argv) >= 2 and argv[0] == "--cpus":
        # Before any thread starts, so that every thread of the server inherits it.
        os.sched_setaffinity(0, {int(cpu) for cpu in argv[1].split(",")})
        argv = argv[2:]
    if not argv or argv[0] not in ("minimal", "bare", "emulator"):
        print(__doc__, file=sys.stderr)
        return 2
    if argv[0] == "minimal":
        return serve_minimal()
    if argv[0] == "bare":
        return serve_bare(argv[1:])
    return serve_emulator(argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
