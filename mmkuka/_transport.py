"""Transport: the synchronous I/O loop around :class:`mmkuka.protocol.Connection`.

The KUKA routines open a connection per command, send one line, read one record and
close (``persistent=False``, the default). ``persistent=True`` keeps one connection
for many commands (a Python convenience; ABB/YASKAWA style). Framing, decoding and
the state of each connection belong to its :class:`~mmkuka.protocol.Connection`; this
module only moves bytes, keeps time and mirrors KUKA's flags.

Guarantees, by construction:

* One lock per transport: a routine waiting for another spends its own deadline.
* A routine's deadline is fixed when it is called; waiting for the lock, connecting
  (``connect_timeout`` is an inner bound, like ``EKI_Open``; 0: none), sending and
  receiving all spend it.
* Connect attempts are retried (tenacity) only on refused/reset/unreachable, and
  never once connected: a request is never sent twice. A persistent connection found
  closed by the peer is replaced *before* any byte is sent.
* Every socket is closed on every path; failures surface as
  :class:`~mmkuka.CommunicationError` subclasses, never bare ``OSError``.
"""

from __future__ import annotations

import _socket
import errno
import itertools
import logging
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from typing import Any, ClassVar, NoReturn, Protocol, TypeVar

import attrs
import tenacity

from mmkuka._errors import (
    CommunicationError,
    ConnectError,
    ConnectTimeout,
    RemoteProtocolError,
    ReplyTimeout,
)
from mmkuka.protocol._framing import DEFAULT_EOS, PADDING
from mmkuka.protocol.codec import Reply, Request, WireCodec, default_codec
from mmkuka.protocol.connection import NEED_DATA, Connection, Role
from mmkuka.protocol.profile import DEFAULT_PROFILE, WireProfile

__all__ = [
    "ConnectPolicy",
    "ConnectionListener",
    "Flags",
    "Link",
    "Transport",
    "WireObserver",
]

log = logging.getLogger("mmkuka.transport")
wire_log = logging.getLogger("mmkuka.wire")

WireObserver = Callable[[str, int, str, bytes], None]
"""``observer(event, connection_id, peer, data)``; event is open, tx, rx or close.

``tx`` carries a request's bytes as sent, ``rx`` a reply record's bytes as received
(terminator included; ``b""`` when the server closed).
"""


class ConnectionListener(Protocol):
    """Receives the events of a transport's connections (the trace writer is one).

    ``kind`` is ``open``, ``request`` (a :class:`~mmkuka.protocol.Request` as sent,
    bytes in ``raw``), ``reply`` (a :class:`~mmkuka.protocol.Reply` as received),
    ``error`` (a :class:`~mmkuka.RemoteProtocolError` whose ``raw`` holds the bytes at
    fault), ``eof`` (the server closed) or ``close``.
    """

    def __call__(
        self, kind: str, conn_id: int, peer: str, event: Request | Reply | Exception | None
    ) -> None: ...


_RETRYABLE_ERRNOS = frozenset(
    {errno.ECONNREFUSED, errno.ECONNRESET, errno.ECONNABORTED, errno.ENETUNREACH,
     errno.EHOSTUNREACH}
)  # fmt: skip
_connection_ids = itertools.count(1)
_READ_SIZE = 4096  # replies are a few dozen bytes; a larger one takes more reads


class Flags:
    """KUKA ``$FLAG[1..4096]``: booleans indexed from 1, all False at start.

    Thread-safe without a lock: every change is one operation on a set of ints, which
    is atomic. Each session has its own set.
    """

    SIZE = 4096

    def __init__(self) -> None:
        self._on: set[int] = set()

    def _check(self, index: int) -> None:
        if isinstance(index, bool) or not isinstance(index, int) or not 1 <= index <= self.SIZE:
            raise IndexError(f"$FLAG[{index!r}] does not exist: flags are 1..{self.SIZE}")

    def __getitem__(self, index: int) -> bool:
        self._check(index)
        return index in self._on

    def __setitem__(self, index: int, value: bool) -> None:
        if type(index) is not int or not 1 <= index <= self.SIZE:
            self._check(index)
        if value:
            self._on.add(index)
        else:
            self._on.discard(index)

    def __repr__(self) -> str:
        return f"Flags(on={sorted(self._on)})"


@attrs.frozen
class ConnectPolicy:
    """How connect attempts are retried.

    Attributes:
        first_wait_s: wait after the first refused attempt; doubles each time.
        max_wait_s: longest single wait.
        jitter_s: random extra wait, so that many robots do not retry in step.
    """

    first_wait_s: float = 0.02
    max_wait_s: float = 0.5
    jitter_s: float = 0.02


class _DeadlinePassed(TimeoutError):
    """No time was left to start another connect attempt."""


def _retryable(exc: BaseException) -> bool:
    """Refused, reset or unreachable: the server may come up; anything else is final."""
    return isinstance(exc, OSError) and (
        isinstance(exc, (ConnectionRefusedError, ConnectionResetError, ConnectionAbortedError))
        or (not isinstance(exc, TimeoutError) and exc.errno in _RETRYABLE_ERRNOS)
    )


def _literal_address(host: str, port: int) -> tuple[socket.AddressFamily, Any] | None:
    """``(family, sockaddr)`` when ``host`` is an IP address literal, else None.

    That is what ``getaddrinfo`` answers for it, worked out once instead of at every
    connect. None for a name (resolved at each connect) or an odd port.
    """
    if type(port) is not int or not 1 <= port <= 65535:
        return None
    for family, address in (
        (socket.AF_INET, (host, port)),
        (socket.AF_INET6, (host, port, 0, 0)),  # no "%scope": that is left to getaddrinfo
    ):
        try:
            socket.inet_pton(family, host)
        except (OSError, ValueError, TypeError):
            continue
        return family, address
    return None


# Linux makes a socket non-blocking as it creates it: one system call fewer per connection.
_NONBLOCK: int = getattr(socket, "SOCK_NONBLOCK", 0)
_NONBLOCKING_STREAM = socket.SOCK_STREAM | _NONBLOCK
_socket_close = _socket.socket.close
_monotonic = time.monotonic
_ROBOT = Role.ROBOT  # (an enum member read costs five plain reads on Python 3.11)
_POLLIN, _POLLOUT = select.POLLIN, select.POLLOUT
_IPPROTO_TCP, _TCP_NODELAY = socket.IPPROTO_TCP, socket.TCP_NODELAY
_IN_PROGRESS = frozenset({errno.EINPROGRESS, errno.EAGAIN, errno.EWOULDBLOCK})
_POLL_TROUBLE = select.POLLERR | select.POLLHUP | select.POLLNVAL


def connect_within(sock: socket.socket, address: Any, wait_ms: float) -> bool:
    """Start connecting the non-blocking ``sock`` and wait up to ``wait_ms`` for it.

    What ``sock.connect`` does with a timeout set, without the timeout's own system
    calls; the asyncio transport calls it with 0 (a look before it waits on the loop).

    Returns:
        True once connected; False while the connect is still in progress.

    Raises:
        OSError: the OS's error for a failed connect (``ConnectionRefusedError`` ...).
    """
    error = sock.connect_ex(address)
    if error in _IN_PROGRESS:
        waiter = select.poll()
        waiter.register(sock, _POLLOUT)
        ready = waiter.poll(wait_ms)
        if not ready:
            return False
        # A clean POLLOUT is a made connection; only an error bit needs SO_ERROR (the
        # refusal's errno): one system call fewer per connect.
        error = 0
        if ready[0][1] & _POLL_TROUBLE:
            error = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
    raise_connect_error(error)
    return True


def raise_connect_error(error: int) -> None:
    """Raise the OS's error for a connect that ended with ``error`` (0: none)."""
    if error:
        raise OSError(error, os.strerror(error))


class Link:
    """One open TCP connection and its :class:`~mmkuka.protocol.Connection`.

    What a routine talks over while it holds its transport's lock; made by
    :meth:`Transport.link`. Not thread-safe on its own (the lock makes it so).

    Attributes:
        conn: the protocol state.
        id: the connection id (unique in this process, used in traces).
        peer: ``host:port``.
    """

    __slots__ = ("_poll", "_sock", "_transport", "conn", "id", "peer")

    def __init__(self, transport: Transport, sock: socket.socket) -> None:
        self._transport = transport
        self._sock: socket.socket | None = sock
        self.conn = Connection(
            _ROBOT, transport.codec, eos=transport.eos, limit=transport.buffer_limit
        )
        self.id = next(_connection_ids)
        self.peer = transport.peer
        # The socket is non-blocking (every wait is a poll() bounded by the deadline).
        # One poll object per connection: it works for any descriptor number (select()
        # does not past 1023) and looks without an exception to build when nothing is
        # there (half the cost of a read() failing with EAGAIN).
        self._poll = poll = select.poll()
        poll.register(sock, _POLLIN)
        if transport._alive_flag is not None:
            transport._flags_on.add(transport._alive_flag)  # type: ignore[union-attr]
        if transport._listening:
            transport._notify("open", self, None, b"")
        # Bytes the server sent before any request (a banner, a stale reply) would be
        # read as the reply: one look without waiting, at once (a reused persistent
        # link is looked at by reusable()).
        if poll.poll(0):
            self._take_unasked(sock)

    def _take_unasked(self, sock: socket.socket) -> None:
        """Take bytes that came before any request; the connection then refuses to
        send (a RemoteProtocolError naming them)."""
        try:
            early = sock.recv(_READ_SIZE)
        except OSError:  # a reset: the send reports it
            return
        if early:
            self.conn.receive_data(early)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._sock is None

    def reusable(self) -> bool:
        """True if a new request may go out now (checked without waiting).

        False when closed, when the connection's state forbids it, or when the peer
        closed, reset or sent something unasked since the last reply.
        """
        sock = self._sock
        if sock is None or not self.conn.reusable:
            return False
        try:
            ready = self._poll.poll(0)
        except OSError:
            return False
        return not ready  # readable: the peer closed, reset or sent something unasked

    def exchange(self, request: Request, deadline: float) -> Reply:
        """Send ``request`` and return its reply, before ``deadline``.

        Raises:
            ReplyTimeout: the deadline passed.
            RemoteProtocolError: the reply (or something before it) breaks the protocol.
            CommunicationError: send or receive failed, or the peer closed first.
        """
        return self._exchange(self.conn.send(request), request, deadline)

    def exchange_line(self, data: bytes, routine: str | None, deadline: float) -> Reply:
        """Send a line as it is (``mmkuka send``); the reply is decoded as ``routine``'s
        or, for None, by its own command code. Raises as :meth:`exchange`."""
        return self._exchange(self.conn.send_raw(data, routine), None, deadline)

    def _exchange(self, data: bytes, request: Request | None, deadline: float) -> Reply:
        """The blocking I/O loop: send ``data``, then receive until the reply is held."""
        sock = self._sock
        if sock is None:
            raise CommunicationError(f"connection {self.id} to {self.peer} is closed")
        conn = self.conn
        # Asked once per exchange: with no trace and no wire log (the usual case), the
        # received bytes go straight to the connection.
        watched = self._transport._listening or wire_log.isEnabledFor(logging.DEBUG)
        if deadline <= _monotonic():
            conn.send_failed()
            raise ReplyTimeout(f"deadline passed before sending to {self.peer}")
        try:
            # A request of a few dozen bytes into an idle connection goes out at once.
            sent = sock.send(data)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self._send_failed(exc, data, request, watched)
        if sent != len(data):
            self._send_rest(sock, data, sent, deadline, watched, request)
        if watched:
            # After the send, not before: this is done while the server works.
            self.outgoing(data, request)
        poll = self._poll.poll
        while True:  # nothing is held after a send: wait, receive, then look
            remaining = deadline - _monotonic()
            if remaining <= 0:
                raise self.reply_late()
            try:
                if not poll(remaining * 1000.0):
                    continue  # the loop re-checks the deadline and raises ReplyTimeout
                chunk = sock.recv(_READ_SIZE)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise CommunicationError(f"receive from {self.peer} failed: {exc}") from exc
            reply = self.received(chunk, watched)
            if reply is not None:
                return reply

    def _send_rest(
        self,
        sock: socket.socket,
        data: bytes,
        sent: int,
        deadline: float,
        watched: bool,
        request: Request | None,
    ) -> None:
        """Send what the first send() did not take, waiting for room until ``deadline``."""
        view = memoryview(data)[sent:]
        waiter = select.poll()
        waiter.register(sock, select.POLLOUT)
        try:
            while view:
                with suppress(BlockingIOError):  # (the slow path: no need to save a call)
                    view = view[sock.send(view) :]
                remaining = deadline - time.monotonic()
                if view and (remaining <= 0 or not waiter.poll(remaining * 1000.0)):
                    raise TimeoutError("timed out")
        except OSError as exc:
            self._send_failed(exc, data, request, watched)

    def _send_failed(
        self, exc: OSError, data: bytes, request: Request | None, watched: bool
    ) -> NoReturn:
        self.conn.send_failed()
        if watched:
            self.outgoing(data, request)  # the trace shows what was being sent
        if isinstance(exc, TimeoutError):
            raise ReplyTimeout(f"send to {self.peer} timed out") from None
        raise CommunicationError(f"send to {self.peer} failed: {exc}") from exc

    # -- the steps of an exchange, shared by the blocking loop and the asyncio one -----

    def outgoing(self, data: bytes, request: Request | None) -> None:
        """Log and report the bytes of a request about to be sent."""
        if wire_log.isEnabledFor(logging.DEBUG):
            wire_log.debug("tx %s #%d %r", self.peer, self.id, data)
        transport = self._transport
        if transport._listening:
            transport._notify("request", self, request or Request("?", 0, {}, data), data)

    def received(self, chunk: bytes, watched: bool) -> Reply | None:
        """Take received bytes (``b""``: the peer closed); the reply once it is complete,
        None while more bytes are needed.

        ``watched``: a listener or the wire log wants the events (asked once per
        exchange; unwatched bytes go straight to the connection).

        Raises:
            RemoteProtocolError: what was received breaks the protocol.
            CommunicationError: the peer closed before replying.
        """
        conn = self.conn
        transport = self._transport
        try:
            if watched:
                self.incoming(chunk)
                event = conn.next_event()
            else:
                event = conn.receive(chunk)
        except RemoteProtocolError as exc:
            if transport._listening:
                transport._notify("error", self, exc, exc.raw)
            raise
        if event is NEED_DATA:
            return None
        if type(event) is Reply:
            if transport._recv_flag is not None and conn.has_record():
                # The record is read now; the flag is on only while another waits.
                transport._flags_on.add(transport._recv_flag)  # type: ignore[union-attr]
            if transport._listening:
                transport._notify("reply", self, event, event.raw)
            return event
        raise CommunicationError(f"{self.peer} closed the connection before replying")

    def incoming(self, chunk: bytes) -> None:
        """Hand received bytes to the connection (``b""``: the peer closed).

        Raises:
            RemoteProtocolError: more than BUFFSIZE bytes without a record end.
        """
        if wire_log.isEnabledFor(logging.DEBUG):
            wire_log.debug("rx %s #%d %r", self.peer, self.id, chunk)
        transport = self._transport
        if not chunk and transport._listening:
            transport._notify("eof", self, None, b"")
        self.conn.receive_data(chunk)  # an error is reported by received()

    def reply_late(self) -> ReplyTimeout:
        """The error for a reply not complete at the deadline (``raw``: the bytes held)."""
        error = ReplyTimeout(
            f"no complete reply from {self.peer} before the deadline"
            f" ({self.conn.pending} byte(s) of an unfinished record held)"
        )
        error.raw = self.conn.held()
        return error

    def close(self) -> None:
        """Close the socket and drop the flags; idempotent.

        Bytes of a record that never got its end are reported to the listener first
        (as a partial record), so a trace shows what the server did send.
        """
        sock, self._sock = self._sock, None
        if sock is None:
            return
        transport = self._transport
        if transport._listening and self.conn.pending and not self.conn.closed:
            held = self.conn.take_unfinished()
            if held.strip(PADDING):
                cut = RemoteProtocolError(
                    f"closed by us with {len(held)} byte(s) of an unfinished record held",
                    raw=held,
                    partial=True,
                )
                transport._notify("error", self, cut, held)
        try:
            # The C close: socket.socket.close() only adds makefile() reference
            # counting (two Python calls), and a link never makes a file.
            _socket_close(sock)
        finally:
            if transport._flags_down:
                transport._flags_on.difference_update(transport._flags_down)  # type: ignore[union-attr]
            if transport._listening:
                transport._notify("close", self, None, b"")


_L = TypeVar("_L", bound=Link)


def kept(link: _L | None) -> _L | None:
    """A persistent ``link`` if it can carry another request now; a stale one is closed."""
    if link is None:
        return None
    if link.reusable():
        return link
    log.info("persistent connection to %s is stale; reconnecting", link.peer)
    link.close()
    return None


class Transport:
    """Opens links to one server and runs request/reply exchanges over them.

    Args:
        host, port: the server.
        profile: the wire profile (or a prepared codec) the connections speak.
        connect_timeout: seconds for all connect attempts together (XML ``TIMEOUT
            Connect``); a call's own deadline can cut it shorter; 0: no separate bound.
        eos: end-string alternatives of a reply record.
        buffer_limit: most bytes held without a complete record (``BUFFSIZE``).
        flags, alive_flag, recv_flag: where to mirror KUKA's alive/receive flags.
        persistent: keep one connection open between exchanges.
        observer: called with every wire event as bytes (:data:`WireObserver`).
        listener: called with every connection event (:class:`ConnectionListener`).
        connect_policy: retry waits.
        sleep: the sleep used between connect attempts (tests inject a fake).

    Thread-safe: exchanges on one transport are serialised by its one lock.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        profile: WireProfile | WireCodec = DEFAULT_PROFILE,
        connect_timeout: float = 2.0,
        eos: Sequence[bytes] = DEFAULT_EOS,
        buffer_limit: int = 65534,
        flags: Flags | None = None,
        alive_flag: int | None = None,
        recv_flag: int | None = None,
        persistent: bool = False,
        observer: WireObserver | None = None,
        listener: ConnectionListener | None = None,
        connect_policy: ConnectPolicy | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.host = host
        self.port = port
        self.peer = f"{host}:{port}"
        if isinstance(profile, WireCodec):
            self.codec = profile
        else:
            self.codec = default_codec() if profile is DEFAULT_PROFILE else WireCodec(profile)
        self.connect_timeout = connect_timeout
        self.eos = tuple(eos)
        self.buffer_limit = buffer_limit
        self.flags = flags
        self.persistent = persistent
        self.observer = observer
        self.listener = listener
        self.connect_policy = connect_policy or ConnectPolicy()
        self._sleep = sleep
        self._lock = threading.Lock()
        self._link: Link | None = None
        self._literal = _literal_address(host, port)
        self._alive_flag = alive_flag if flags is not None else None
        self._recv_flag = recv_flag if flags is not None else None
        # The flag set itself, for the links' one-operation updates (see Flags).
        self._flags_on = flags._on if flags is not None else None
        self._flags_down = tuple(f for f in (self._alive_flag, self._recv_flag) if f is not None)
        self._listening = observer is not None or listener is not None

    # -- events ---------------------------------------------------------------------

    def _notify(
        self, kind: str, link: Link, event: Request | Reply | Exception | None, data: bytes
    ) -> None:
        """Hand one connection event to the listener and the byte observer."""
        for call in (self._notify_listener, self._notify_observer):
            try:
                call(kind, link, event, data)
            except Exception:  # a broken trace must never break the robot's exchange
                log.exception("wire observer failed on %s", kind)

    def _notify_listener(
        self, kind: str, link: Link, event: Request | Reply | Exception | None, data: bytes
    ) -> None:
        if self.listener is not None:
            self.listener(kind, link.id, link.peer, event)

    _OBSERVED: ClassVar[dict[str, str]] = {
        "open": "open", "request": "tx", "reply": "rx", "error": "rx", "eof": "rx",
        "close": "close",
    }  # fmt: skip

    def _notify_observer(
        self, kind: str, link: Link, event: Request | Reply | Exception | None, data: bytes
    ) -> None:
        if self.observer is not None and (kind != "error" or data):
            self.observer(self._OBSERVED[kind], link.id, link.peer, data)

    # -- connecting -----------------------------------------------------------------

    def _connect_once(self, connect_deadline: float) -> socket.socket:
        remaining = connect_deadline - _monotonic()
        if remaining <= 0:
            raise _DeadlinePassed("connect deadline passed")
        literal = self._literal
        if literal is not None:
            # An IP address: what getaddrinfo would answer is known, so connect directly
            # (the KUKA way connects once per command; this is its hot path).
            family, address = literal
            sock = socket.socket(family, _NONBLOCKING_STREAM)
            try:
                if not _NONBLOCK:
                    sock.setblocking(False)
                if not connect_within(sock, address, remaining * 1000.0):
                    raise TimeoutError("timed out")
            except BaseException:
                sock.close()
                raise
        else:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=remaining)
            except UnicodeError as exc:  # the IDNA codec rejects the name; not an OSError
                raise OSError(errno.EINVAL, f"bad host name {self.host[:40]!r}: {exc}") from exc
            sock.settimeout(0)  # non-blocking, as a link's socket is
        try:  # noqa: SIM105 - once per connection; cheaper than contextlib.suppress
            sock.setsockopt(_IPPROTO_TCP, _TCP_NODELAY, 1)
        except OSError:  # not every socket family has it; it only costs latency
            pass
        return sock

    def _connect(self, deadline: float) -> socket.socket:
        """Connect (retrying refusals) before ``min(now + connect_timeout, deadline)``.

        Raises:
            ConnectTimeout: no connection before the deadline.
            ConnectError: the last attempt failed (refused, unreachable, ...).
        """
        start = time.monotonic()
        limit = (
            deadline if self.connect_timeout <= 0 else min(deadline, start + self.connect_timeout)
        )
        try:
            return self._connect_once(limit)  # nearly every connect succeeds at once
        except OSError as exc:
            first = exc
        if _retryable(first):
            retrying = tenacity.Retrying(sleep=self._sleep, **self.retry_options(limit))
            try:
                return retrying(self._connect_once, limit)
            except _DeadlinePassed:
                pass  # time ran out between refusals: report the refusal, not a timeout
            except OSError as exc:
                first = exc
        raise self.connect_failed(first, start) from (
            None if isinstance(first, TimeoutError) else first
        )

    def retry_options(self, limit: float) -> dict[str, Any]:
        """The tenacity options for retrying a refused connect until ``limit``.

        Retries only what :func:`_retryable` allows, with :attr:`connect_policy`'s
        waits, never sleeping past the connect window (the last attempt comes at its
        end); the last error is re-raised as it is.
        """
        policy = self.connect_policy
        backoff = tenacity.wait_exponential(
            multiplier=policy.first_wait_s, max=policy.max_wait_s
        ) + tenacity.wait_random(0, policy.jitter_s)

        def wait(state: tenacity.RetryCallState) -> float:
            return min(backoff(state), max(0.0, limit - time.monotonic()))

        return {
            "stop": tenacity.stop_after_delay(max(0.0, limit - time.monotonic())),
            "wait": wait,
            "retry": tenacity.retry_if_exception(_retryable),
            "before_sleep": tenacity.before_sleep_log(log, logging.DEBUG),
            "reraise": True,
        }

    def connect_failed(self, first: OSError, start: float) -> ConnectError:
        """The error for a connect that failed with ``first`` (timed out or refused)."""
        elapsed = time.monotonic() - start
        if isinstance(first, TimeoutError):
            return ConnectTimeout(f"connect to {self.peer} timed out after {elapsed:.3f} s")
        return ConnectError(f"connect to {self.peer} failed after {elapsed:.3f} s: {first}")

    # -- exchanges ------------------------------------------------------------------

    def _acquire(self, deadline: float) -> None:
        lock = self._lock
        if not lock.acquire(blocking=False) and not lock.acquire(
            timeout=max(0.0, deadline - time.monotonic())
        ):
            raise self.busy()

    def busy(self) -> ReplyTimeout:
        """The error for a routine whose deadline passed while another one ran."""
        return ReplyTimeout(
            f"another routine on this connection to {self.peer} was still running at the deadline"
        )

    @contextmanager
    def link(self, deadline: float) -> Iterator[Link]:
        """Hold the lock and an open link for one routine (or a whole 701 loop).

        The persistent link is reused when it is still healthy; a per-command link,
        and any link after a failure, is closed on the way out.

        Raises:
            ReplyTimeout: the deadline passed while waiting for another routine.
            ConnectError: no connection could be made (ConnectTimeout: in time).
        """
        self._acquire(deadline)
        try:
            link = self._take_link(deadline)
            kept = False
            try:
                yield link
                kept = True
            finally:
                self._put_back(link, kept)
        finally:
            self._lock.release()

    def _take_link(self, deadline: float) -> Link:
        link, self._link = self._link, None
        if link is not None and kept(link) is not None:
            return link
        return Link(self, self._connect(deadline))

    def _put_back(self, link: Link, healthy: bool) -> None:
        if healthy and self.persistent:
            self._link = link
        else:
            link.close()

    def exchange(self, request: Request, deadline: float) -> Reply:
        """Send one request and return its reply, before ``deadline``.

        In per-command mode the connection is opened and closed here. In persistent
        mode it is reused, replaced beforehand if the peer closed it, and dropped after
        any failure (so the next call starts clean).

        Raises:
            ReplyTimeout: the deadline passed (also while waiting for another call).
            ConnectError: no connection could be made (nothing was sent).
            CommunicationError: send or receive failed.
            RemoteProtocolError: the reply breaks the protocol.
        """
        # link() spelled out: this is every routine's path, and a generator-based
        # context manager costs more than the rest of the bookkeeping together.
        lock = self._lock
        if not lock.acquire(False):  # (positional: a keyword costs the C call more)
            self._acquire(deadline)
        try:
            link = self._take_link(deadline)
            reply = None
            try:
                reply = link._exchange(link.conn.send(request), request, deadline)  # exchange()
            finally:
                self._put_back(link, reply is not None)
            return reply
        finally:
            lock.release()

    def close(self) -> None:
        """Close a persistent connection if one is open; idempotent."""
        with self._lock:
            link, self._link = self._link, None
            if link is not None:
                link.close()
