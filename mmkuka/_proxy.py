"""A transparent TCP relay that records both directions of every connection.

Put it between a real KUKA controller and a real Mech-Metrics IPC to see exactly what
they exchange. Bytes are forwarded unchanged, in both directions (no reframing: each
direction's bytes are *also* fed to a :class:`~mmkuka._trace.WireTracer`, which frames
and decodes them only for the log). Every record goes to a JSON Lines trace
(:mod:`mmkuka._trace`) and to an optional callback (the command line prints it).

Design:

* durable log: a chunk is fed to the tracer (which writes and flushes every record it
  completes) *before* it is forwarded, so a record is on disk before its last byte
  reaches the other side: a ``kill -9`` at any moment loses no forwarded record. The
  callback runs on its own thread behind a bounded queue, so a slow terminal never
  holds up the bytes (records it cannot keep up with are skipped for it, counted and
  logged; the log file has them all);
* threads: one accept thread, and per connection two pumps (robot->server runs in the
  connection's thread, server->robot in a helper), so a slow reader in one direction
  never stalls the other. An idle pump sleeps until its next deadline: no polling;
* idle timeout: a connection with no byte in either direction for ``idle_timeout``
  seconds is closed, both legs (a peer that vanished without FIN frees its slot);
* bounded: at most ``max_connections`` relayed at once. At the limit, a new connection
  takes the place of the one silent longest, which is closed: idle or dead peers can
  never lock a robot out. These evictions are logged rate-limited
  (:mod:`mmkuka._ratelimit`). The target connect is bounded by ``connect_timeout``;
  a refused or unreachable target closes the robot's connection right away;
* half-close: when one side shuts down its sending half, the proxy shuts down the
  same half towards the other side (``shutdown(SHUT_WR)``) and keeps relaying the
  other direction, for at most ``half_close_timeout`` seconds;
* TCP_NODELAY on both legs, so the relay adds no Nagle delay to short lines.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import os
import queue
import selectors
import socket
import threading
import time
from collections.abc import Sequence
from typing import Any

from mmkuka._net import is_loopback
from mmkuka._ratelimit import RateLimitedLog
from mmkuka._trace import RecordSink, TraceWriter, WireTracer, make_record
from mmkuka.protocol._framing import DEFAULT_EOS
from mmkuka.protocol.profile import WireProfile

__all__ = ["DEFAULT_IDLE_TIMEOUT_S", "Proxy", "is_loopback", "parse_address"]

log = logging.getLogger("mmkuka.proxy")

DEFAULT_IDLE_TIMEOUT_S = 60.0
"""Seconds a relayed connection may stay silent both ways before the proxy closes it.

Longer than any pause of a well-behaved robot (a calibration move plus its Wait_time, a
long Mech-MSR run before the 802 reply), short enough that a vanished peer's slot is
free within a minute even when nobody else needs it."""

# An idle pump wakes at its idle deadline; this cap only bounds the cost of a missed
# wake-up (there is none by design: stop, eviction and failures shut the sockets down).
_MAX_WAIT_S = 30.0
_CHUNK = 65536
_ARROWS = {"request": "robot>server", "reply": "server>robot"}
_DISPLAY_QUEUE = 10_000  # records waiting for the on_record callback
_MIN_CLOSING = 64  # evicted relays allowed to wind down at once (at least)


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


class _Display:
    """Calls ``on_record`` from its own thread, so a slow terminal never stalls a relay.

    Records queue up to a bound; past it they are skipped for the callback (never for
    the log file), counted, and logged rate-limited.
    """

    def __init__(self, on_record: RecordSink) -> None:
        self.on_record = on_record
        self.queue: queue.Queue[dict[str, Any] | None] = queue.Queue(_DISPLAY_QUEUE)
        self.skipped = RateLimitedLog(log, "record(s) not shown: the display fell behind")
        self.thread = threading.Thread(target=self._run, name="mmkuka-proxy-display", daemon=True)
        self.thread.start()

    def put(self, record: dict[str, Any]) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            self.skipped.event(
                "record(s) not shown: the display fell %d records behind (the log has "
                "them all)", _DISPLAY_QUEUE,
            )  # fmt: skip

    def _run(self) -> None:
        while (record := self.queue.get()) is not None:
            try:
                self.on_record(record)
            except Exception:  # a display problem must not stop the trace
                log.exception("proxy record callback failed")

    def close(self, timeout: float) -> None:
        """Show what is queued (for at most ``timeout`` seconds), then end the thread."""
        with contextlib.suppress(queue.Full):
            self.queue.put(None, timeout=timeout)
        self.thread.join(timeout)
        self.skipped.close()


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
        self.lock = threading.Lock()
        # Set (with a reason for the close note) when the relay must end: a pump
        # failed, the connection was idle, or it was evicted to make room.
        self.failed = False
        self.ended: str | None = None
        self.pumps_done = threading.Event()  # the second pump finished
        self.pumps_left = 2
        # Written by both pumps (a float store is atomic); read by the eviction choice.
        self.last_active = time.monotonic()

    def abort(self) -> None:
        _abort(self.robot)
        if self.server is not None:
            _abort(self.server)

    def end(self, reason: str) -> bool:
        """Make both pumps stop; False if the relay was already ending."""
        with self.lock:
            first = not self.failed
            self.failed = True
            if first:
                self.ended = reason
        self.abort()
        return first

    def run(self) -> None:
        proxy, tracer = self.proxy, self.proxy.tracer
        target = proxy.target_text
        tracer.open(self.conn, self.peer, note=f"robot {self.peer} -> target {target}")
        try:
            server = socket.create_connection(proxy.target, timeout=proxy.connect_timeout)
        except OSError as exc:
            # One record (shown once on the terminal); the log line only with -v.
            log.info("#%d: cannot connect to target %s: %s", self.conn, target, exc)
            tracer.event(
                self.conn, self.peer, "error", error=f"cannot connect to target {target}: {exc}"
            )
            self.robot.close()
            tracer.close(self.conn, self.peer, note="robot connection closed: target down")
            return
        server.settimeout(None)
        _nodelay(server)
        self.server = server
        if proxy.stopping.is_set() or self.failed:  # stopped or evicted while connecting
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
            if self.ended:
                note += f"; {self.ended}"
            tracer.close(self.conn, self.peer, note=note)

    def _readable(self, src: socket.socket, wait: selectors.BaseSelector) -> bool:
        """Wait until ``src`` has data or EOF; False when the relay must end instead."""
        proxy = self.proxy
        idle = proxy.idle_timeout
        while True:
            if proxy.stopping.is_set() or self.failed:
                return False
            timeout = _MAX_WAIT_S
            if idle is not None:
                left = self.last_active + idle - time.monotonic()
                if left <= 0:
                    self._idle()
                    return False
                timeout = min(timeout, left)
            if wait.select(timeout):
                return True

    def _idle(self) -> None:
        reason = f"idle timeout: no byte either way for {self.proxy.idle_timeout:g} s"
        if self.end(reason):  # both pumps may notice; one record
            log.info("#%d: %s; closed", self.conn, reason)
            self.proxy.tracer.event(self.conn, self.peer, "error", error=reason)

    def pump(self, src: socket.socket, dst: socket.socket, direction: str) -> None:
        """Copy ``src`` to ``dst`` until EOF, then propagate the half-close."""
        first = False
        try:
            # A selector, not select.select(): that one fails for descriptors >= FD_SETSIZE.
            with selectors.DefaultSelector() as wait:
                wait.register(src, selectors.EVENT_READ)
                finished = self._copy(src, dst, direction, wait)
            if not finished:
                self.end("")  # stop, failure, idle or eviction: end both pumps
                return
            side = "robot" if direction == "request" else "server"
            with self.lock:
                first = self.first_eof is None
                if first:
                    self.first_eof = side
            self.proxy.tracer.event(self.conn, self.peer, "eof", note=f"{side} finished sending")
            with contextlib.suppress(OSError):
                dst.shutdown(socket.SHUT_WR)
        finally:
            with self.lock:
                self.pumps_left -= 1
                if self.pumps_left == 0:
                    self.pumps_done.set()
        # Half-closed: the other direction may go on, for half_close_timeout at most.
        timeout = self.proxy.half_close_timeout
        if (
            first
            and not self.pumps_done.wait(timeout)
            and self.end(f"half-closed for {timeout:g} s")
        ):
            log.info("#%d: half-close timeout; closing", self.conn)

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
                    self._record(direction, b"")
                    return True
                self.last_active = time.monotonic()
                # Logged (written and flushed) before a byte of it is forwarded: a
                # record completed by this chunk is on disk before its end reaches the
                # other side. And a reply can only come after its request was
                # forwarded, so the log keeps the order of cause and effect.
                self._record(direction, data)
                dst.sendall(data)
                self.sent[direction] += len(data)
            return False
        except OSError as exc:
            if not self.proxy.stopping.is_set() and not self.failed:
                where = _ARROWS[direction]
                log.info("#%d: %s failed: %s", self.conn, where, exc)
                self.proxy.tracer.event(self.conn, self.peer, "error", error=f"{where}: {exc}")
            self.end("")
            return False

    def _record(self, direction: str, data: bytes) -> None:
        try:
            self.proxy.tracer.feed(self.conn, self.peer, direction, data)
        except Exception:  # the log must never stop the relay (a full disk, ...)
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
        on_record: called with every trace record, in order, from one display thread
            (never from a relay: a slow callback cannot delay the bytes). If it falls
            more than 10,000 records behind, later records are skipped for it (counted
            and logged; the log file still has them). Refusals at the limit are not
            passed to it (they are logged, rate-limited, and written to the log file).
        max_connections: most connections relayed at once; at the limit a new one
            replaces the one silent longest, which is closed.
        connect_timeout: seconds to connect to the target before giving up.
        half_close_timeout: seconds a connection may stay half-closed.
        idle_timeout: seconds a connection may pass with no byte in either direction
            before it is closed (default :data:`DEFAULT_IDLE_TIMEOUT_S`); ``None``
            never closes an idle connection (only an eviction at the limit does).
        eos, limit: framing for the log (end strings, most bytes per record).

    Use as a context manager, or call :meth:`start` and :meth:`stop`. Thread-safe.

    Raises:
        ValueError: an empty listen host, a bad listen port, a limit below 1, or a
            timeout that is not a finite number of seconds > 0.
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
        idle_timeout: float | None = DEFAULT_IDLE_TIMEOUT_S,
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
        if idle_timeout is not None and not (
            isinstance(idle_timeout, (int, float)) and 0 < idle_timeout < math.inf
        ):
            raise ValueError(
                f"idle_timeout={idle_timeout!r} must be a number of seconds > 0, or None"
            )
        self.listen = (host, port)
        self.target = target
        self.target_text = f"{target[0]}:{target[1]}"
        self.max_connections = max_connections
        self.connect_timeout = connect_timeout
        self.half_close_timeout = half_close_timeout
        self.idle_timeout = None if idle_timeout is None else float(idle_timeout)
        self._log_arg = log
        self._writer: TraceWriter | None = log if isinstance(log, TraceWriter) else None
        self._owns_writer = False
        self._on_record = on_record
        self._display: _Display | None = None
        # The profile is loaded here so that a bad profile fails before anything listens.
        self.tracer = WireTracer(
            self._writer, source="proxy", profile=profile, eos=eos, limit=limit
        )
        # A flood of connections must not become a flood of log lines. (``log`` is the
        # trace-file argument here; the module logger is named.)
        logger = logging.getLogger("mmkuka.proxy")
        self._evictions = RateLimitedLog(
            logger, "connection(s) made room at max_connections by closing the one silent longest"
        )
        self._refusals = RateLimitedLog(logger, "connection(s) refused at max_connections")
        self.stopping = threading.Event()
        self._sock: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._relays: dict[int, tuple[_Relay, threading.Thread]] = {}
        # Evicted relays still winding down (their threads end within moments).
        self._evicted: dict[int, tuple[_Relay, threading.Thread]] = {}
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
        if self._on_record is not None:  # after the bind: a failed start leaves no thread
            self._display = _Display(self._on_record)
            self.tracer.on_record = self._display.put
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
        victim: _Relay | None = None
        with self._lock:
            full = len(self._relays) >= self.max_connections
            # Evicted relays end within moments; should they pile up (a flood while
            # the target is slow to connect), refuse rather than grow without bound.
            refuse = full and len(self._evicted) >= max(self.max_connections, _MIN_CLOSING)
            if full and not refuse:
                victim = min((r for r, _ in self._relays.values()), key=_silence_start)
                self._evicted[victim.conn] = self._relays.pop(victim.conn)
            if not refuse:
                self._relays[conn] = (relay, thread)
        if refuse:
            self._refuse(robot, conn, peer)
            return
        if victim is not None:
            silent = time.monotonic() - victim.last_active
            victim.end(f"closed to make room for #{conn} (silent for {silent:.1f} s)")
            self._evictions.event(
                "#%d from %s: %d connections open (max_connections); closed #%d from %s, "
                "silent for %.1f s, to make room",
                conn, peer, self.max_connections, victim.conn, victim.peer, silent,
            )  # fmt: skip
        thread.start()

    def _refuse(self, robot: socket.socket, conn: int, peer: str) -> None:
        robot.close()
        self._refusals.event(
            "#%d from %s refused: %d connections open and %d still closing",
            conn, peer, self.max_connections, max(self.max_connections, _MIN_CLOSING),
        )  # fmt: skip
        writer = self._writer
        if writer is not None:  # in the log file, not on the display: a flood stays quiet
            try:
                writer.write(make_record(
                    source="proxy", conn=conn, peer=peer, direction="error",
                    error=f"refused: already relaying max_connections={self.max_connections}",
                ))  # fmt: skip
            except (OSError, ValueError):
                log.exception("#%d: recording the refusal failed", conn)

    def _run_relay(self, relay: _Relay) -> None:
        try:
            relay.run()
        except Exception:  # never let one connection take the proxy down
            log.exception("#%d: relay failed", relay.conn)
            relay.abort()
        finally:
            with self._lock:
                self._relays.pop(relay.conn, None)
                self._evicted.pop(relay.conn, None)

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
            relays = list(self._relays.values()) + list(self._evicted.values())
        for relay, _ in relays:
            relay.abort()
        deadline = time.monotonic() + timeout
        for _, thread in relays:
            thread.join(max(0.0, deadline - time.monotonic()))
        self._evictions.close()
        self._refusals.close()
        if self._display is not None:
            self._display.close(max(0.5, deadline - time.monotonic()))
            self._display = None
            self.tracer.on_record = None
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


def _silence_start(relay: _Relay) -> float:
    return relay.last_active
