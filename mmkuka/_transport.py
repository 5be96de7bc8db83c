"""Transport: TCP connections, deadlines, connect retries and KUKA-style flags.

The KUKA routines open a connection per command, send one line, read one record and
close (``persistent=False``, the default). ``persistent=True`` keeps one connection
for many commands (a Python convenience; ABB/YASKAWA style).

Guarantees, by construction:

* Connect attempts are retried (tenacity) only on refused/reset/unreachable, and only
  until ``min(connect_timeout, call deadline)`` — like ``EKI_Open``
  (``connect_timeout`` 0: the call deadline alone).
* A request is never sent twice: there is no retry once connected. A persistent
  connection found closed by the peer is replaced *before* any byte is sent.
* Every wait is bounded by the call's deadline on :func:`time.monotonic`.
* Every socket is closed on every path; failures surface as
  :class:`~mmkuka._errors.CommunicationError` subclasses, never bare ``OSError``.
"""

from __future__ import annotations

import errno
import itertools
import logging
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import attrs
import tenacity

from mmkuka._errors import CommunicationError, ReplyTimeout
from mmkuka.protocol._framing import DEFAULT_EOS, LineBuffer

__all__ = [
    "Channel",
    "ConnectPolicy",
    "Flags",
    "Transport",
    "WireObserver",
]

log = logging.getLogger("mmkuka.transport")
wire_log = logging.getLogger("mmkuka.wire")

WireObserver = Callable[[str, int, str, bytes], None]
"""``observer(event, connection_id, peer, data)``; event is open, tx, rx or close."""

_RETRYABLE_ERRNOS = frozenset(
    {
        errno.ECONNREFUSED,
        errno.ECONNRESET,
        errno.ECONNABORTED,
        errno.ENETUNREACH,
        errno.EHOSTUNREACH,
    }
)
_connection_ids = itertools.count(1)


class Flags:
    """KUKA ``$FLAG[1..4096]``: booleans indexed from 1, all False at start.

    Thread-safe; each session has its own set.
    """

    SIZE = 4096

    def __init__(self) -> None:
        self._on: set[int] = set()
        self._lock = threading.Lock()

    def _check(self, index: int) -> None:
        if isinstance(index, bool) or not isinstance(index, int) or not 1 <= index <= self.SIZE:
            raise IndexError(f"$FLAG[{index!r}] does not exist: flags are 1..{self.SIZE}")

    def __getitem__(self, index: int) -> bool:
        self._check(index)
        return index in self._on

    def __setitem__(self, index: int, value: bool) -> None:
        if type(index) is not int or not 1 <= index <= self.SIZE:  # hot path: set per call
            self._check(index)
        with self._lock:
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
    """The connect window closed before another attempt could start."""


def _retryable(exc: BaseException) -> bool:
    return (
        isinstance(exc, OSError)
        and not isinstance(exc, TimeoutError)
        and (
            isinstance(exc, (ConnectionRefusedError, ConnectionResetError, ConnectionAbortedError))
            or exc.errno in _RETRYABLE_ERRNOS
        )
    )


def _literal_address(host: str, port: int) -> tuple[str, int, socket.AddressFamily, Any] | None:
    """``(host, port, family, sockaddr)`` when ``host`` is an IP address literal.

    That is what ``getaddrinfo`` answers for it (one address), worked out once instead
    of at every connect. None for a name (resolved at each connect) or an odd port.
    """
    if type(port) is not int or not 1 <= port <= 65535:
        return None
    try:
        socket.inet_pton(socket.AF_INET, host)
        return (host, port, socket.AF_INET, (host, port))
    except (OSError, ValueError, TypeError):
        pass
    try:
        socket.inet_pton(socket.AF_INET6, host)  # no "%scope": that is left to getaddrinfo
        return (host, port, socket.AF_INET6, (host, port, 0, 0))
    except (OSError, ValueError, TypeError):
        return None


class _AliveFlag:
    """KUKA's alive flag for one transport: ON while any of its connections is open.

    A calibration runs on its own connection beside a persistent one, so a count of
    open connections decides the flag, not the last open or close.
    """

    __slots__ = ("_flags", "_index", "_lock", "_open")

    def __init__(self, flags: Flags, index: int) -> None:
        self._flags = flags
        self._index = index
        self._lock = threading.Lock()
        self._open = 0

    def opened(self) -> None:
        with self._lock:
            self._open += 1
            self._flags[self._index] = True

    def closed(self) -> None:
        with self._lock:
            self._open -= 1
            if self._open == 0:
                self._flags[self._index] = False


class Channel:
    """One open TCP connection with its own receive buffer.

    Use :meth:`send` and :meth:`receive`; both take an absolute deadline on
    :func:`time.monotonic`. Not thread-safe: one user at a time.
    """

    def __init__(
        self,
        sock: socket.socket,
        peer: str,
        buffer: LineBuffer,
        flags: Flags | None,
        alive: _AliveFlag | None,
        recv_flag: int | None,
        observer: WireObserver | None,
    ) -> None:
        self.id = next(_connection_ids)
        self.peer = peer
        self._sock: socket.socket | None = sock
        self._buffer = buffer
        self._flags = flags
        self._alive = alive
        self._recv_flag = recv_flag
        self._observer = observer
        if alive is not None:
            alive.opened()
        if observer is not None:
            self._emit("open", b"")

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._sock is None

    def _set_flag(self, index: int | None, value: bool) -> None:
        if self._flags is not None and index is not None:
            self._flags[index] = value

    def _emit(self, event: str, data: bytes) -> None:
        if self._observer is not None:
            try:
                self._observer(event, self.id, self.peer, data)
            except Exception:  # a broken trace must never break the robot's exchange
                log.exception("wire observer failed on %s", event)

    def _require(self) -> socket.socket:
        if self._sock is None:
            raise CommunicationError(f"connection {self.id} to {self.peer} is closed")
        return self._sock

    def send(self, data: bytes, deadline: float) -> None:
        """Send all of ``data`` before ``deadline``.

        Raises:
            ReplyTimeout: the deadline passed (some bytes may have been sent).
            CommunicationError: the send failed.
        """
        sock = self._require()
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise ReplyTimeout(f"deadline passed before sending to {self.peer}")
        if wire_log.isEnabledFor(logging.DEBUG):
            wire_log.debug("tx %s #%d %r", self.peer, self.id, data)
        if self._observer is not None:
            self._emit("tx", data)
        try:
            sock.settimeout(remaining)
            sock.sendall(data)
        except TimeoutError:
            raise ReplyTimeout(f"send to {self.peer} timed out") from None
        except OSError as exc:
            raise CommunicationError(f"send to {self.peer} failed: {exc}") from exc

    def receive(self, deadline: float) -> bytes:
        """Return the next complete record (stripped) before ``deadline``.

        Raises:
            ReplyTimeout: no complete record before the deadline.
            ~mmkuka._errors.ProtocolError: over the BUFFSIZE limit, or closed mid-record.
            CommunicationError: the peer closed or reset before replying.
        """
        sock = self._require()
        buffer = self._buffer
        while True:
            record = buffer.next_record()
            if record is not None:
                # The record is read now; the flag stays on only if another is waiting.
                flags, recv_flag = self._flags, self._recv_flag
                if flags is not None and recv_flag is not None:
                    flags[recv_flag] = buffer.has_record()
                return record
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ReplyTimeout(
                    f"no complete reply from {self.peer} before the deadline"
                    f" ({buffer.pending} byte(s) of an unfinished record held)"
                )
            try:
                sock.settimeout(remaining)
                data = sock.recv(65536)
            except TimeoutError:
                continue  # the loop re-checks the deadline and raises ReplyTimeout
            except OSError as exc:
                raise CommunicationError(f"receive from {self.peer} failed: {exc}") from exc
            if not data:
                self._emit("rx", b"")
                buffer.feed_eof()  # raises ProtocolError when a record was cut off
                raise CommunicationError(f"{self.peer} closed the connection before replying")
            if wire_log.isEnabledFor(logging.DEBUG):
                wire_log.debug("rx %s #%d %r", self.peer, self.id, data)
            if self._observer is not None:
                self._emit("rx", data)
            buffer.feed(data)

    def is_reusable(self) -> bool:
        """True if a new request can go out on this connection (checked without waiting).

        False when closed, when unread bytes are held (a stray extra reply would be
        taken for the answer to the next request), or when the peer closed, reset or
        sent something unasked.
        """
        sock = self._sock
        if sock is None or self._buffer.pending:
            return False
        try:
            # A non-blocking peek works for any descriptor number (select() does not
            # past 1023); the next send sets its own timeout again.
            sock.settimeout(0)
            sock.recv(1, socket.MSG_PEEK)
        except BlockingIOError:  # nothing to read: the healthy, usual case
            return True
        except OSError:
            return False
        return False  # b"": the peer closed; bytes: something unasked arrived

    def close(self) -> None:
        """Close the socket and drop the flags; idempotent."""
        sock, self._sock = self._sock, None
        if sock is None:
            return
        try:
            sock.close()
        finally:
            if self._alive is not None:
                self._alive.closed()
            if self._flags is not None:
                self._set_flag(self._recv_flag, False)
            if self._observer is not None:
                self._emit("close", b"")

    def __enter__(self) -> Channel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Transport:
    """Opens channels to one server and runs request/record exchanges.

    Args:
        host, port: the server.
        connect_timeout: seconds for all connect attempts together (XML ``TIMEOUT
            Connect``); a call's own deadline can cut it shorter.
        eos: end-string alternatives of a reply record.
        buffer_limit: most bytes held without a complete record (``BUFFSIZE``).
        flags, alive_flag, recv_flag: where to mirror KUKA's alive/receive flags.
        persistent: keep one connection open between exchanges.
        observer: called with every wire event (for traces).
        connect_policy: retry waits.
        sleep: the sleep used between connect attempts (tests inject a fake).

    Thread-safe: exchanges on one transport are serialised by a lock.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        connect_timeout: float = 2.0,
        eos: Sequence[bytes] = DEFAULT_EOS,
        buffer_limit: int = 65534,
        flags: Flags | None = None,
        alive_flag: int | None = None,
        recv_flag: int | None = None,
        persistent: bool = False,
        observer: WireObserver | None = None,
        connect_policy: ConnectPolicy | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.host = host
        self.port = port
        self.peer = f"{host}:{port}"
        self.connect_timeout = connect_timeout
        self.eos = tuple(eos)
        self.buffer_limit = buffer_limit
        self.flags = flags
        self.alive_flag = alive_flag
        self.recv_flag = recv_flag
        self.persistent = persistent
        self.observer = observer
        self.connect_policy = connect_policy or ConnectPolicy()
        self._sleep = sleep
        self._lock = threading.Lock()
        self._channel: Channel | None = None
        self._literal = _literal_address(host, port)
        self._alive = (
            _AliveFlag(flags, alive_flag) if flags is not None and alive_flag is not None else None
        )

    def _connect_once(self, connect_deadline: float) -> socket.socket:
        remaining = connect_deadline - time.monotonic()
        if remaining <= 0:
            raise _DeadlinePassed("connect deadline passed")
        literal = self._literal
        if literal is not None and literal[0] == self.host and literal[1] == self.port:
            # An IP address: what getaddrinfo would answer is known, so connect directly
            # (the KUKA way connects once per command; this is its hot path).
            sock = socket.socket(literal[2], socket.SOCK_STREAM)
            try:
                sock.settimeout(remaining)
                sock.connect(literal[3])
            except BaseException:
                sock.close()
                raise
        else:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=remaining)
            except UnicodeError as exc:  # the IDNA codec rejects the name; not an OSError
                raise OSError(errno.EINVAL, f"bad host name {self.host[:40]!r}: {exc}") from exc
        # Not every socket family supports it; it only costs latency if missing.
        try:  # noqa: SIM105 - once per connection; cheaper than contextlib.suppress
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
        return sock

    def open_channel(self, deadline: float) -> Channel:
        """Connect (with retries) before ``min(now + connect_timeout, deadline)``.

        Raises:
            ReplyTimeout: no connection before the deadline.
            CommunicationError: the last attempt failed (refused, unreachable, ...).
        """
        start = time.monotonic()
        # TIMEOUT Connect="0" sets no separate connect limit: the call's deadline bounds it.
        connect_deadline = (
            min(start + self.connect_timeout, deadline) if self.connect_timeout > 0 else deadline
        )
        try:
            # Fast path: almost every connect succeeds at once, so the retry machinery
            # is only built when the first attempt fails in a retryable way.
            sock = self._connect_once(connect_deadline)
        except OSError as exc:
            if not _retryable(exc):
                error = self._connect_error(exc, start)
                raise error from error.__cause__
            log.debug("connect to %s failed (%s); retrying", self.peer, exc)
            sock = self._connect_with_retries(connect_deadline, start, exc)
        buffer = LineBuffer(self.eos, self.buffer_limit)
        return Channel(
            sock, self.peer, buffer, self.flags, self._alive, self.recv_flag, self.observer
        )

    def _connect_error(self, exc: OSError, start: float) -> CommunicationError:
        if isinstance(exc, TimeoutError):
            elapsed = time.monotonic() - start
            return ReplyTimeout(f"connect to {self.peer} timed out after {elapsed:.3f} s")
        error = CommunicationError(f"connect to {self.peer} failed: {exc}")
        error.__cause__ = exc
        return error

    def _connect_with_retries(
        self, connect_deadline: float, start: float, first: OSError
    ) -> socket.socket:
        refused = [first]  # the latest retryable failure: the reason if time runs out

        def attempt() -> socket.socket:
            try:
                return self._connect_once(connect_deadline)
            except OSError as exc:
                if _retryable(exc):
                    refused[0] = exc
                raise

        policy = self.connect_policy
        base_wait = tenacity.wait_exponential(
            multiplier=policy.first_wait_s, max=policy.max_wait_s
        ) + tenacity.wait_random(0, policy.jitter_s)

        def wait(state: Any) -> float:
            # Never sleep past the connect deadline: the last attempt still gets a turn.
            return float(
                max(0.0, min(base_wait(state), connect_deadline - time.monotonic() - 0.001))
            )

        def stop(state: Any) -> bool:
            return time.monotonic() >= connect_deadline - 0.002

        retrying = tenacity.Retrying(
            retry=tenacity.retry_if_exception(_retryable),
            stop=stop,
            wait=wait,
            sleep=self._sleep,
            reraise=True,
            before_sleep=lambda s: log.debug(
                "connect to %s attempt %d failed (%s); retrying",
                self.peer,
                s.attempt_number,
                s.outcome.exception() if s.outcome else None,
            ),
        )
        try:
            return retrying(attempt)
        except OSError as exc:
            if isinstance(exc, _DeadlinePassed):
                # Time ran out between refused attempts: report the refusal, not a
                # connect timeout (no attempt ever timed out).
                exc = refused[0]
            error = self._connect_error(exc, start)
            raise error from error.__cause__

    def exchange(self, request: bytes, deadline: float) -> bytes:
        """Send one request and return its reply record, before ``deadline``.

        In per-command mode the connection is opened and closed here. In persistent
        mode it is reused, replaced beforehand if the peer closed it, and dropped after
        any failure (so the next call starts clean). A call waiting for another one
        on this transport waits no longer than its own deadline.

        Raises:
            ReplyTimeout: the deadline passed (also while waiting for another call).
            CommunicationError: connect, send or receive failed.
        """
        if not self._lock.acquire(timeout=max(0.0, deadline - time.monotonic())):
            raise ReplyTimeout(
                f"{self.peer}: another call on this connection was still running at the deadline"
            )
        try:
            if not self.persistent:
                once = self.open_channel(deadline)
                try:
                    once.send(request, deadline)
                    return once.receive(deadline)
                finally:
                    once.close()
            channel = self._channel
            if channel is not None and not channel.is_reusable():
                log.info("persistent connection to %s is stale; reconnecting", self.peer)
                channel.close()
                channel = None
            if channel is None:
                channel = self._channel = self.open_channel(deadline)
            try:
                channel.send(request, deadline)
                return channel.receive(deadline)
            except BaseException:
                channel.close()
                self._channel = None
                raise
        finally:
            self._lock.release()

    def close(self) -> None:
        """Close a persistent connection if one is open; idempotent."""
        with self._lock:
            if self._channel is not None:
                self._channel.close()
                self._channel = None
