"""The asyncio I/O loop around :class:`mmkuka.protocol.Connection` (``mmkuka.aio``).

The twin of :mod:`mmkuka._transport`, and only its I/O loop: framing, decoding and the
state of each connection belong to its :class:`~mmkuka.protocol.Connection`; the
settings and the event wiring (KUKA's flags, the trace listener, the byte observer)
to the endpoint, a :class:`~mmkuka._transport.Transport` whose own sockets are never
used; opening, reporting and closing a connection to :class:`~mmkuka._transport.Link`.
This module moves bytes with ``loop.sock_connect`` / ``sock_sendall`` / ``sock_recv``
on non-blocking sockets and keeps time with one timer per routine.

The guarantees are the sync transport's:

* One :class:`asyncio.Lock` per transport: a routine waiting for another spends its
  own deadline.
* A routine's deadline is fixed when it is called (a ``time.monotonic()`` value, as
  in the sync API); waiting for the lock, connecting (within ``connect_timeout``),
  sending and receiving all spend it. One timer (:func:`asyncio.timeout_at`) bounds
  the whole routine; when it fires, the error names what was being waited for.
* Connect attempts are retried (tenacity) only on refused/reset/unreachable, never
  once connected: a request is never sent twice.
* Cancellation (``asyncio.timeout``, ``task.cancel()``) at any await point closes the
  connection before the :class:`asyncio.CancelledError` goes on: nothing leaks, and
  no half-read reply is left for the next call (a persistent connection is dropped).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import errno
import os
import socket
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import tenacity

from mmkuka._errors import CommunicationError, ReplyTimeout
from mmkuka._transport import Link, Transport, _DeadlinePassed, _retryable, log
from mmkuka.protocol.codec import Reply, Request

__all__ = ["AsyncLink", "AsyncTransport"]

if sys.version_info >= (3, 11):
    from asyncio import Timeout, timeout_at
else:  # pragma: no cover - exercised by the Python 3.10 run of the suite

    class Timeout:
        """:class:`asyncio.Timeout` for Python 3.10 (``expired``, ``reschedule``).

        Without ``Task.uncancel`` a cancel from outside that lands in the same loop
        step as the deadline is taken for the deadline.
        """

        def __init__(self, when: float) -> None:
            self._when = when
            self._handle: asyncio.TimerHandle | None = None
            self._task: asyncio.Task[Any] | None = None
            self._expired = False

        async def __aenter__(self) -> Timeout:
            self._task = asyncio.current_task()
            self.reschedule(self._when)
            return self

        async def __aexit__(self, exc_type: object, exc: object, tb: object) -> None:
            if self._handle is not None:
                self._handle.cancel()
                self._handle = None
            if self._expired and exc_type is asyncio.CancelledError:
                raise TimeoutError

        def _on_timeout(self) -> None:
            assert self._task is not None
            self._expired = True
            self._handle = None
            self._task.cancel()

        def reschedule(self, when: float) -> None:
            if self._expired:
                raise RuntimeError("cannot reschedule an expired timeout")
            if self._handle is not None:
                self._handle.cancel()
            self._handle = asyncio.get_running_loop().call_at(when, self._on_timeout)

        def expired(self) -> bool:
            return self._expired

    def timeout_at(when: float) -> Timeout:
        return Timeout(when)


def loop_time(loop: asyncio.AbstractEventLoop, deadline: float) -> float:
    """A ``time.monotonic()`` deadline on ``loop``'s clock (any loop: uvloop too)."""
    return loop.time() + (deadline - time.monotonic())


class _Phase(enum.Enum):
    LOCK = "waiting for another routine"
    CONNECT = "connecting"
    SEND = "sending"
    RECEIVE = "receiving"


class _Routine:
    """Where one routine stands, so that its deadline can say what it cut short."""

    __slots__ = ("attempting", "late", "phase", "refusal", "start")

    def __init__(self) -> None:
        self.phase = _Phase.LOCK
        self.start = 0.0  # when connecting began
        self.attempting = False  # a connect attempt is in flight (not a retry wait)
        self.refusal: OSError | None = None  # the last refused attempt
        self.late: CommunicationError | None = None  # built before the link closed

    def expired(self, endpoint: Transport) -> CommunicationError:
        """The error for this routine's deadline passing where it stood."""
        if self.late is not None:
            return self.late
        if self.phase is _Phase.LOCK:
            return endpoint.busy()
        if self.phase is _Phase.CONNECT:
            refused = self.refusal if not self.attempting else None
            return endpoint.connect_failed(refused or TimeoutError(), self.start)
        return ReplyTimeout(f"send to {endpoint.peer} timed out")


class AsyncLink(Link):
    """One open connection driven by the event loop; made by :class:`AsyncTransport`.

    A :class:`~mmkuka._transport.Link` (its socket non-blocking, its
    :class:`~mmkuka.protocol.Connection`, flags and events) whose exchanges are
    coroutines. Its sync ``exchange`` is not for use.
    """

    __slots__ = ()

    async def exchange_within(self, request: Request, deadline: float) -> Reply:
        """Send ``request`` and return its reply before ``deadline`` (a monotonic time).

        The 701 loop's exchanges, each with its own deadline, on a link it holds.

        Raises:
            ReplyTimeout: the deadline passed.
            RemoteProtocolError: the reply (or something before it) breaks the protocol.
            CommunicationError: send or receive failed, or the peer closed first.
        """
        routine = _Routine()
        scope = timeout_at(loop_time(asyncio.get_running_loop(), deadline))
        try:
            async with scope:
                try:
                    return await self.run(request, routine)
                except asyncio.CancelledError:
                    routine.late = self.cut_short(routine)
                    raise
        except TimeoutError:
            if not scope.expired():
                raise
            raise routine.expired(self._transport) from None

    async def run(self, request: Request, routine: _Routine) -> Reply:
        """Send ``request`` and read its reply; the caller's timer bounds it."""
        sock = self._sock
        if sock is None:
            raise CommunicationError(f"connection {self.id} to {self.peer} is closed")
        data = self.conn.send(request)
        self.outgoing(data, request)
        loop = asyncio.get_running_loop()
        routine.phase = _Phase.SEND
        try:
            await loop.sock_sendall(sock, data)
        except OSError as exc:
            self.conn.send_failed()
            raise CommunicationError(f"send to {self.peer} failed: {exc}") from exc
        except BaseException:  # cut short mid-send: the line may be half out
            self.conn.send_failed()
            raise
        routine.phase = _Phase.RECEIVE
        while (reply := self.next_reply()) is None:
            try:
                chunk = await loop.sock_recv(sock, 65536)
            except OSError as exc:
                raise CommunicationError(f"receive from {self.peer} failed: {exc}") from exc
            self.incoming(chunk)
        return reply

    def cut_short(self, routine: _Routine) -> CommunicationError | None:
        """The error to give if the deadline cut the exchange short (before closing)."""
        return self.reply_late() if routine.phase is _Phase.RECEIVE else None


class AsyncTransport:
    """Runs request/reply exchanges with one server from an asyncio event loop.

    Args:
        endpoint: the :class:`~mmkuka._transport.Transport` whose settings, flags and
            event subscribers this transport uses (its own I/O methods are not used).
        sleep: the wait between connect attempts (tests inject a fake).

    Task-safe: exchanges on one transport are serialised by its :class:`asyncio.Lock`.
    """

    def __init__(
        self, endpoint: Transport, *, sleep: Callable[[float], Awaitable[None]] = asyncio.sleep
    ) -> None:
        self.endpoint = endpoint
        self._sleep = sleep
        self._lock = asyncio.Lock()
        self._link: AsyncLink | None = None

    def __repr__(self) -> str:
        return f"<AsyncTransport {self.endpoint.peer} persistent={self.endpoint.persistent}>"

    # -- connecting -----------------------------------------------------------------

    async def _connect_once(self, limit: float, routine: _Routine) -> socket.socket:
        if limit - time.monotonic() <= 0:
            raise _DeadlinePassed("connect deadline passed")
        loop = asyncio.get_running_loop()
        literal = self.endpoint._literal
        routine.attempting = True  # the deadline now cuts an attempt, not a retry wait
        try:
            if literal is not None:
                sock = await self._connect_to(loop, literal[0], literal[1])
            else:
                sock = await self._connect_by_name(loop)
        except OSError:
            routine.attempting = False
            raise
        routine.attempting = False
        try:  # noqa: SIM105 - once per connection; cheaper than contextlib.suppress
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:  # not every socket family has it; it only costs latency
            pass
        return sock

    @staticmethod
    async def _connect_to(
        loop: asyncio.AbstractEventLoop, family: int, address: Any, kind: int = 0, proto: int = 0
    ) -> socket.socket:
        sock = socket.socket(family, kind or socket.SOCK_STREAM, proto)
        try:
            sock.setblocking(False)
            await loop.sock_connect(sock, address)
        except OSError as exc:
            sock.close()
            if exc.errno is None:
                raise
            # asyncio says "Connect call failed (address)"; say what the OS said, as the
            # sync transport does ("Connection refused").
            raise OSError(exc.errno, os.strerror(exc.errno)) from exc
        except BaseException:
            sock.close()
            raise
        return sock

    async def _connect_by_name(self, loop: asyncio.AbstractEventLoop) -> socket.socket:
        """Resolve the host and try its addresses in turn (``create_connection``'s way)."""
        endpoint = self.endpoint
        try:
            infos = await loop.getaddrinfo(endpoint.host, endpoint.port, type=socket.SOCK_STREAM)
        except UnicodeError as exc:  # the IDNA codec rejects the name; not an OSError
            raise OSError(errno.EINVAL, f"bad host name {endpoint.host[:40]!r}: {exc}") from exc
        last = OSError(errno.EADDRNOTAVAIL, f"{endpoint.host!r} has no address")
        for family, kind, proto, _, address in infos:
            try:
                return await self._connect_to(loop, family, address, kind, proto)
            except OSError as exc:
                last = exc
        raise last

    async def _connect(self, deadline: float, scope: Timeout, routine: _Routine) -> socket.socket:
        """Connect (retrying refusals) before ``min(now + connect_timeout, deadline)``.

        The routine's timer is moved to the connect window's end while connecting.

        Raises:
            ConnectTimeout: no connection before the deadline.
            ConnectError: the last attempt failed (refused, unreachable, ...).
        """
        endpoint = self.endpoint
        routine.phase = _Phase.CONNECT
        routine.start = start = time.monotonic()
        timeout = endpoint.connect_timeout
        limit = deadline if timeout <= 0 else min(deadline, start + timeout)
        loop = asyncio.get_running_loop()
        if limit < deadline:
            scope.reschedule(loop_time(loop, limit))
        try:
            sock = await self._connect_once(limit, routine)
        except OSError as first:
            sock = await self._retry(first, limit, routine)
        if limit < deadline:
            scope.reschedule(loop_time(loop, deadline))
        return sock

    async def _retry(self, first: OSError, limit: float, routine: _Routine) -> socket.socket:
        endpoint = self.endpoint
        if _retryable(first):
            routine.refusal = first
            routine.attempting = False
            retrying = tenacity.AsyncRetrying(sleep=self._sleep, **endpoint.retry_options(limit))
            try:
                sock: socket.socket = await retrying(self._connect_once, limit, routine)
                return sock
            except _DeadlinePassed:
                pass  # time ran out between refusals: report the refusal, not a timeout
            except OSError as exc:
                first = exc
        raise endpoint.connect_failed(first, routine.start) from (
            None if isinstance(first, TimeoutError) else first
        )

    # -- exchanges ------------------------------------------------------------------

    async def _open(self, deadline: float, scope: Timeout, routine: _Routine) -> AsyncLink:
        """Take the lock, then a link (the persistent one if healthy, else a new one).

        The lock is released again if no link could be had.
        """
        await self._lock.acquire()
        try:
            link, self._link = self._link, None
            if link is not None:
                if link.reusable():
                    return link
                log.info("persistent connection to %s is stale; reconnecting", link.peer)
                link.close()
            return AsyncLink(self.endpoint, await self._connect(deadline, scope, routine))
        except BaseException:
            self._lock.release()
            raise

    def _release(self, link: AsyncLink, ok: bool) -> None:
        """Keep a healthy persistent link, close any other; release the lock."""
        try:
            if ok and self.endpoint.persistent:
                self._link = link
            else:
                link.close()
        finally:
            self._lock.release()

    async def exchange(self, request: Request, deadline: float) -> Reply:
        """Send one request and return its reply, before ``deadline`` (monotonic).

        In per-command mode the connection is opened and closed here. In persistent
        mode it is reused, replaced beforehand if the peer closed it, and dropped after
        any failure or cancellation (so the next call starts clean).

        Raises:
            ReplyTimeout: the deadline passed (also while waiting for another call).
            ConnectError: no connection could be made (nothing was sent).
            CommunicationError: send or receive failed.
            RemoteProtocolError: the reply breaks the protocol.
            asyncio.CancelledError: the task was cancelled (the connection is closed).
        """
        routine = _Routine()
        scope = timeout_at(loop_time(asyncio.get_running_loop(), deadline))
        try:
            async with scope:
                link = await self._open(deadline, scope, routine)
                try:
                    reply = await link.run(request, routine)
                except BaseException as exc:
                    if isinstance(exc, asyncio.CancelledError):
                        routine.late = link.cut_short(routine)
                    self._release(link, False)
                    raise
        except TimeoutError:
            if not scope.expired():
                raise
            raise routine.expired(self.endpoint) from None
        self._release(link, True)
        return reply

    @contextlib.asynccontextmanager
    async def link(self, deadline: float) -> AsyncIterator[AsyncLink]:
        """Hold the lock and an open link for a whole 701 loop.

        Waiting for the lock and connecting must end before ``deadline``; the body's
        exchanges keep their own deadlines. The link is kept (persistent mode) when
        the body ends normally, else closed.

        Raises:
            ReplyTimeout: the deadline passed while waiting for another routine.
            ConnectError: no connection could be made (ConnectTimeout: in time).
        """
        routine = _Routine()
        scope = timeout_at(loop_time(asyncio.get_running_loop(), deadline))
        try:
            async with scope:
                link = await self._open(deadline, scope, routine)
        except TimeoutError:
            if not scope.expired():
                raise
            raise routine.expired(self.endpoint) from None
        ok = False
        try:
            yield link
            ok = True
        finally:
            self._release(link, ok)

    async def close(self) -> None:
        """Close a persistent connection if one is open; idempotent.

        Waits for a routine that is running (it ends by its own deadline).
        """
        async with self._lock:
            link, self._link = self._link, None
            if link is not None:
                link.close()
