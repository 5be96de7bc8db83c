"""A transparent TCP relay that records both directions of every connection.

Put it between a real KUKA controller and a real Mech-Metrics IPC to see exactly what
they exchange. Bytes are forwarded unchanged the moment they arrive, in both directions
(no reframing: each direction's bytes are *also* fed to a
:class:`~mmkuka._trace.WireTracer`, which frames and decodes them only for the log).
Every record goes to a JSON Lines trace (:mod:`mmkuka._trace`) and to an optional
callback (the command line prints it).

Design:

* threads: one accept thread, and per connection two pumps (robot->server runs in the
  connection's thread, server->robot in a helper), so a slow reader in one direction
  never stalls the other;
* bounded: at most ``max_connections`` relayed at once (a connection beyond that is
  closed at once and recorded as an ``error``); the target connect is bounded by
  ``connect_timeout`` and a refused or unreachable target closes the robot's
  connection right away;
* half-close: when one side shuts down its sending half, the proxy shuts down the
  same half towards the other side (``shutdown(SHUT_WR)``) and keeps relaying the
  other direction, for at most ``half_close_timeout`` seconds;
* TCP_NODELAY on both legs, so the relay adds no Nagle delay to short lines.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import os
import selectors
import socket
import threading
import time
from collections.abc import Sequence
from typing import Any

from mmkuka._net import is_loopback
from mmkuka._trace import RecordSink, TraceWriter, WireTracer, now
from mmkuka.protocol._framing import DEFAULT_EOS
from mmkuka.protocol.profile import WireProfile

__all__ = ["Proxy", "is_loopback", "parse_address"]

log = logging.getLogger("mmkuka.proxy")

# How often a blocked pump wakes to check for stop/half-close deadlines. Data is
# forwarded as soon as the selector reports it, so this adds no latency.
_POLL_S = 0.25
_CHUNK = 65536
_ARROWS = {"request": "robot>server", "reply": "server>robot"}


def parse_address(text: str, *, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """Parse ``HOST:PORT``, ``[v6]:PORT`` or a bare ``PORT`` (on ``default_host``).

    Raises:
        ValueError: no valid port 0..65535, or an empty host.
    """
    text = text.strip()
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = default_host, text
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not host:
        raise ValueError(f"{text!r}: the host is empty (use HOST:PORT)")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ValueError(f"{text!r}: the port must be an integer 0..65535 (use HOST:PORT)")
    return host, int(port_text)


def _nodelay(sock: socket.socket) -> None:
    # Not every socket family supports it; without it we only lose latency.
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def _abort(sock: socket.socket) -> None:
    """Wake any thread blocked on ``sock`` (both halves shut down); never raises."""
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)


class _Relay:
    """One relayed connection: the robot's socket, the server's socket, two pumps."""

    def __init__(self, proxy: Proxy, conn: int, robot: socket.socket, peer: str) -> None:
        self.proxy = proxy
        self.conn = conn
        self.robot = robot
        self.peer = peer
        self.server: socket.socket | None = None
        self.sent = {"request": 0, "reply": 0}
        self.first_eof: str | None = None
        self.half_closed_at: float | None = None
        self.failed = False
        self.lock = threading.Lock()
        self.noted: collections.deque[tuple[str, bytes, float]] = collections.deque()
        self.drain_lock = threading.Lock()

    def abort(self) -> None:
        _abort(self.robot)
        if self.server is not None:
            _abort(self.server)

    def run(self) -> None:
        proxy, tracer = self.proxy, self.proxy.tracer
        target = proxy.target_text
        tracer.open(self.conn, self.peer, note=f"robot {self.peer} -> target {target}")
        try:
            server = socket.create_connection(proxy.target, timeout=proxy.connect_timeout)
        except OSError as exc:
            log.warning("#%d: cannot connect to target %s: %s", self.conn, target, exc)
            tracer.event(
                self.conn, self.peer, "error", error=f"cannot connect to target {target}: {exc}"
            )
            self.robot.close()
            tracer.close(self.conn, self.peer, note="robot connection closed: target down")
            return
        server.settimeout(None)
        _nodelay(server)
        self.server = server
        if proxy.stopping.is_set():
            self.abort()
        helper = threading.Thread(
            target=self.pump, args=(server, self.robot, "reply"),
            name=f"mmkuka-proxy-{self.conn}-reply", daemon=True,
        )  # fmt: skip
        helper.start()
        try:
            self.pump(self.robot, server, "request")
        finally:
            helper.join()
            server.close()
            self.robot.close()
            note = f"robot sent {self.sent['request']} B, server sent {self.sent['reply']} B"
            if self.first_eof:
                note += f"; {self.first_eof} finished sending first"
            tracer.close(self.conn, self.peer, note=note)

    def _readable(self, src: socket.socket, wait: selectors.BaseSelector) -> bool:
        """Wait until ``src`` has data or EOF; False when the relay must end instead."""
        proxy = self.proxy
        while True:
            if proxy.stopping.is_set() or self.failed:
                return False
            with self.lock:
                since = self.half_closed_at
            if since is not None and time.monotonic() - since > proxy.half_close_timeout:
                log.info("#%d: half-close timeout; closing", self.conn)
                return False
            if wait.select(_POLL_S):
                return True

    def pump(self, src: socket.socket, dst: socket.socket, direction: str) -> None:
        """Copy ``src`` to ``dst`` until EOF, then propagate the half-close."""
        # A selector, not select.select(): that one fails for descriptors >= FD_SETSIZE.
        with selectors.DefaultSelector() as wait:
            wait.register(src, selectors.EVENT_READ)
            finished = self._copy(src, dst, direction, wait)
        self._drain()  # whatever was noted is logged on every path
        if not finished:
            self.abort()  # stop, failure or half-close timeout: end both pumps
            return
        side = "robot" if direction == "request" else "server"
        with self.lock:
            if self.first_eof is None:
                self.first_eof = side
                self.half_closed_at = time.monotonic()
        self.proxy.tracer.event(self.conn, self.peer, "eof", note=f"{side} finished sending")
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)

    def _copy(
        self,
        src: socket.socket,
        dst: socket.socket,
        direction: str,
        wait: selectors.BaseSelector,
    ) -> bool:
        """The copy loop; True when ``src`` reached its EOF (a half-close to pass on)."""
        try:
            while self._readable(src, wait):
                data = src.recv(_CHUNK)
                if not data:
                    if self.proxy.stopping.is_set() or self.failed:
                        return False  # the EOF is our own abort(), not the peer's
                    self._note(direction, b"")
                    return True
                self._note(direction, data)
                dst.sendall(data)  # forward before logging: the log must not delay the bytes
                self.sent[direction] += len(data)
                self._drain()
            return False
        except OSError as exc:
            if not self.proxy.stopping.is_set() and not self.failed:
                where = _ARROWS[direction]
                log.info("#%d: %s failed: %s", self.conn, where, exc)
                self._drain()
                self.proxy.tracer.event(self.conn, self.peer, "error", error=f"{where}: {exc}")
            self.failed = True
            return False

    def _note(self, direction: str, data: bytes) -> None:
        # Before forwarding, only a timestamp and an append (atomic on a deque): the
        # chunk's place in the log is fixed here, so a reply, which can only arrive
        # after its request was forwarded, is always logged after that request, even
        # though each direction is logged by its own thread after forwarding.
        self.noted.append((direction, data, time.time()))

    def _drain(self) -> None:
        tracer = self.proxy.tracer
        with self.drain_lock:
            while self.noted:
                direction, data, when = self.noted.popleft()
                try:
                    tracer.feed(self.conn, self.peer, direction, data, ts=now(when))
                except Exception:  # the log must never stop the relay
                    log.exception("#%d: recording %s bytes failed", self.conn, direction)


class Proxy:
    """A transparent, recording TCP relay (see the module docstring).

    Args:
        listen: ``(host, port)`` to listen on; port 0 picks a free one (see
            :attr:`port`). Loopback by default; any other address is logged as a
            warning by :meth:`start` (the relay has no authentication), and an empty
            host is refused (say ``"0.0.0.0"`` to mean every interface).
        target: ``(host, port)`` of the server to relay to.
        log: trace file path (appended, flushed per line) or a
            :class:`~mmkuka._trace.TraceWriter`; a path is opened by :meth:`start`
            and closed by :meth:`stop`, a writer is left open for its owner.
        profile: wire profile used to decode records for the log (path, object or
            ``None`` for the default). Decoding never changes the forwarded bytes.
        on_record: called with every trace record (from relay threads).
        max_connections: most connections relayed at once.
        connect_timeout: seconds to connect to the target before giving up.
        half_close_timeout: seconds a connection may stay half-closed.
        eos, limit: framing for the log (end strings, most bytes per record).

    Use as a context manager, or call :meth:`start` and :meth:`stop`. Thread-safe.

    Raises:
        ValueError: an empty listen host, a bad listen port, or a limit below 1.
    """

    def __init__(
        self,
        listen: tuple[str, int] = ("127.0.0.1", 0),
        target: tuple[str, int] = ("127.0.0.1", 4000),
        *,
        log: str | os.PathLike[str] | TraceWriter | None = None,
        profile: WireProfile | str | os.PathLike[str] | None = None,
        on_record: RecordSink | None = None,
        max_connections: int = 64,
        connect_timeout: float = 2.0,
        half_close_timeout: float = 10.0,
        eos: Sequence[bytes] = DEFAULT_EOS,
        limit: int = 65534,
    ) -> None:
        try:
            host, port = listen
        except (TypeError, ValueError):
            raise ValueError(f"listen={listen!r} must be a (host, port) pair") from None
        if not isinstance(host, str) or not host.strip():
            # An empty host binds every interface: that must never happen by accident.
            raise ValueError(
                f"listen={listen!r}: give an address to bind (default 127.0.0.1; "
                "'0.0.0.0' or '::' for every interface)"
            )
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"listen={listen!r}: the port must be an integer 0..65535")
        if max_connections < 1:
            raise ValueError(f"max_connections={max_connections!r} must be >= 1")
        if not connect_timeout > 0 or not half_close_timeout > 0:
            raise ValueError("connect_timeout and half_close_timeout must be > 0 seconds")
        self.listen = (host, port)
        self.target = target
        self.target_text = f"{target[0]}:{target[1]}"
        self.max_connections = max_connections
        self.connect_timeout = connect_timeout
        self.half_close_timeout = half_close_timeout
        self._log_arg = log
        self._writer: TraceWriter | None = log if isinstance(log, TraceWriter) else None
        self._owns_writer = False
        # The profile is loaded here so that a bad profile fails before anything listens.
        self.tracer = WireTracer(
            self._writer, source="proxy", profile=profile, eos=eos, limit=limit,
            on_record=on_record,
        )  # fmt: skip
        self.stopping = threading.Event()
        self._sock: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._relays: dict[int, tuple[_Relay, threading.Thread]] = {}
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self.address: tuple[str, int] | None = None

    @property
    def port(self) -> int:
        """The port actually listened on (after :meth:`start`)."""
        if self.address is None:
            raise RuntimeError("the proxy is not started")
        return self.address[1]

    @property
    def active_connections(self) -> int:
        """Connections being relayed now."""
        with self._lock:
            return len(self._relays)

    def start(self) -> Proxy:
        """Open the log, listen, and start accepting; returns ``self``.

        Raises:
            OSError: the listen address cannot be bound, or the log cannot be opened.
        """
        if self._sock is not None:
            raise RuntimeError("the proxy is already started")
        if self._writer is None and self._log_arg is not None:
            self._writer = TraceWriter(self._log_arg)  # type: ignore[arg-type]
            self._owns_writer = True
            self.tracer.writer = self._writer
        host, port = self.listen
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            sock = socket.create_server((host, port), family=family, backlog=128)
        except OSError:
            self._close_writer()
            raise
        self._sock = sock
        bound = sock.getsockname()
        self.address = (str(bound[0]), int(bound[1]))
        if not is_loopback(self.address[0]):
            log.warning(
                "proxy listening on %s:%d, which is not a loopback address: anyone who can "
                "reach it can talk to %s through it (it has no authentication)",
                *self.address,
                self.target_text,
            )
        self._wake_r, self._wake_w = socket.socketpair()
        self.stopping.clear()
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name="mmkuka-proxy-accept", daemon=True
        )
        self._accept_thread.start()
        log.info("proxy listening on %s:%d, relaying to %s", *self.address, self.target_text)
        return self

    def _accept_loop(self) -> None:
        sock, wake = self._sock, self._wake_r
        assert sock is not None and wake is not None
        with selectors.DefaultSelector() as waiter:
            waiter.register(sock, selectors.EVENT_READ)
            waiter.register(wake, selectors.EVENT_READ)
            while not self.stopping.is_set():
                try:
                    ready = waiter.select()
                except (OSError, ValueError):
                    return  # closed by stop()
                if any(key.fileobj is wake for key, _ in ready) or self.stopping.is_set():
                    return
                self._accept_one(sock)

    def _accept_one(self, sock: socket.socket) -> None:
        try:
            robot, address = sock.accept()
        except OSError as exc:
            # EMFILE and friends: back off briefly instead of spinning.
            log.warning("accept failed: %s", exc)
            time.sleep(0.05)
            return
        self._admit(robot, address)

    def _admit(self, robot: socket.socket, address: tuple[Any, ...]) -> None:
        conn = next(self._ids)
        peer = f"{address[0]}:{address[1]}"
        robot.settimeout(None)
        _nodelay(robot)
        relay = _Relay(self, conn, robot, peer)
        thread = threading.Thread(
            target=self._run_relay, args=(relay,), name=f"mmkuka-proxy-{conn}", daemon=True
        )
        with self._lock:
            full = len(self._relays) >= self.max_connections
            if not full:
                self._relays[conn] = (relay, thread)
        if full:
            log.warning(
                "#%d from %s refused: %d connections open", conn, peer, self.max_connections
            )
            robot.close()
            self.tracer.event(
                conn, peer, "error",
                error=f"refused: already relaying max_connections={self.max_connections}",
            )  # fmt: skip
            return
        thread.start()

    def _run_relay(self, relay: _Relay) -> None:
        try:
            relay.run()
        except Exception:  # never let one connection take the proxy down
            log.exception("#%d: relay failed", relay.conn)
            relay.abort()
        finally:
            with self._lock:
                self._relays.pop(relay.conn, None)

    def stop(self, timeout: float = 3.0) -> None:
        """Stop accepting, end every relayed connection, close the log; idempotent."""
        self.stopping.set()
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                self._wake_w.send(b"x")
        if self._accept_thread is not None:
            self._accept_thread.join(timeout)
            self._accept_thread = None
        for sock in (self._sock, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._sock = self._wake_r = self._wake_w = None
        with self._lock:
            relays = list(self._relays.values())
        for relay, _ in relays:
            relay.abort()
        deadline = time.monotonic() + timeout
        for _, thread in relays:
            thread.join(max(0.0, deadline - time.monotonic()))
        self._close_writer()

    def _close_writer(self) -> None:
        if self._owns_writer and self._writer is not None:
            self._writer.close()
            self._writer = None
            self.tracer.writer = None
            self._owns_writer = False

    def __enter__(self) -> Proxy:
        return self.start() if self._sock is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()
