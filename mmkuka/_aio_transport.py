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
  sending and receiving all spend it. One timer per routine bounds it all (what
  :func:`asyncio.timeout_at` does, armed once); when it fires, the error names what
  was being waited for.
* Connect attempts are retried (tenacity) only on refused/reset/unreachable, never
  once connected: a request is never sent twice.
* Cancellation (``asyncio.timeout``, ``task.cancel()``) at any await point closes the
  connection before the :class:`asyncio.CancelledError` goes on: nothing leaks, and
  no half-read reply is left for the next call (a persistent connection is dropped).
"""

from __future__ import annotations

import asyncio
import asyncio.selector_events
import contextlib
import errno
import logging
import os
import socket
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Final, NoReturn, Protocol, cast

import tenacity

from mmkuka._errors import CommunicationError, ReplyTimeout
from mmkuka._transport import (
    _NONBLOCK,
    _NONBLOCKING_STREAM,
    _READ_SIZE,
    Link,
    Transport,
    _DeadlinePassed,
    _retryable,
    connect_within,
    kept,
    raise_connect_error,
    wire_log,
)
from mmkuka.protocol.codec import Reply, Request

__all__ = ["AsyncLink", "AsyncTransport"]


def _said_by_the_os(exc: OSError) -> OSError:
    """``exc`` with the operating system's words (asyncio says "Connect call failed
    (address)"; the sync transport says "Connection refused")."""
    if exc.errno is None or isinstance(exc, (_DeadlinePassed, socket.gaierror)):
        return exc  # a resolver error's number is not an errno
    return OSError(exc.errno, os.strerror(exc.errno))


class _SelectorWaits(Protocol):
    """What a routine uses of the standard library's selector loop (private, stable
    since Python 3.6: what its own ``sock_recv`` calls)."""

    def _add_reader(self, fd: int, callback: Callable[..., object], *args: Any) -> object: ...
    def _remove_reader(self, fd: int) -> bool: ...


def _selector_loop(loop: asyncio.AbstractEventLoop) -> _SelectorWaits | None:
    """``loop`` if it is the standard library's selector loop, else None.

    On it, a routine waits for a reply with the loop's own ``_add_reader`` (what
    ``sock_recv`` uses inside, without its per-call checks; the socket is this link's
    alone). Other loops (uvloop) do ``sock_recv`` in C.
    """
    if isinstance(loop, asyncio.selector_events.BaseSelectorEventLoop):
        return cast(_SelectorWaits, loop)
    return None


def _wake(future: asyncio.Future[None]) -> None:
    """The loop's callback for a socket that became ready."""
    if not future.done():
        future.set_result(None)


async def _ready(
    loop: asyncio.AbstractEventLoop,
    sock: socket.socket,
    add: Callable[..., object],
    remove: Callable[[int], object],
) -> None:
    """Wait until the loop finds ``sock`` ready (``add``/``remove``: the loop's
    reader or writer registration); a cancellation unregisters it too."""
    ready = loop.create_future()
    fd = sock.fileno()
    add(fd, _wake, ready)
    try:
        await ready
    finally:
        remove(fd)


class _Phase:
    """Where a routine stands: plain strings (an ``enum`` member read costs five times
    as much on Python 3.11, and the phase changes several times per routine)."""

    LOCK: Final = "waiting for another routine"
    CONNECT: Final = "connecting"
    SEND: Final = "sending"
    RECEIVE: Final = "receiving"


class _Routine:
    """One routine's deadline timer, and where the routine stands.

    :func:`asyncio.timeout_at`'s job, armed once: at the end of the connect window or
    at the deadline, whichever comes first; when it fires in a phase whose own limit
    is later (the connect finished, or has not begun), it moves to that limit instead
    of cancelling. When it does cancel, :meth:`expired` tells that cancellation from
    one asked by someone else, and :meth:`error` says what the deadline cut short.

    Args:
        loop: the running loop.
        deadline: the routine's deadline, a ``time.monotonic()`` value.
        connect_timeout: seconds for connecting (0: none); the window starts when
            connecting starts, and is first guessed to start now.
        phase: where the routine starts.
    """

    __slots__ = (
        "_armed", "_cancelling", "_handle", "_offset", "_task", "attempting", "connect_limit",
        "deadline", "fired", "late", "loop", "phase", "refusal", "start",
    )  # fmt: skip

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        deadline: float,
        connect_timeout: float = 0.0,
        phase: str = _Phase.LOCK,
    ) -> None:
        now = time.monotonic()
        self.loop = loop  # (each get_running_loop() costs a getpid() system call)
        self._offset = loop.time() - now  # monotonic -> loop clock (any loop: uvloop too)
        task = asyncio.current_task(loop)
        assert task is not None, "a routine runs in an asyncio task"
        self._task = task
        self._cancelling = 0  # cancellations asked before this routine began (3.11+)
        if sys.version_info >= (3, 11):
            self._cancelling = task.cancelling()
        self.deadline = deadline
        self.connect_limit = deadline
        self.phase = phase
        self.start = now  # when connecting began
        self.attempting = False  # a connect attempt is in flight (not a retry wait)
        self.refusal: OSError | None = None  # the last refused attempt
        self.late: CommunicationError | None = None  # built before the link closed
        self.fired = False
        first = min(deadline, now + connect_timeout) if connect_timeout > 0 else deadline
        # When the timer fires (monotonic): kept here, as uvloop hands back a plain
        # Handle without when() for a time already past.
        self._armed = first
        self._handle: asyncio.Handle | None = loop.call_at(first + self._offset, self._fire)

    def _fire(self) -> None:
        limit = self.connect_limit if self.phase is _Phase.CONNECT else self.deadline
        if time.monotonic() < limit:  # this phase's own limit is later: wait for it
            self._armed = limit
            self._handle = self.loop.call_at(limit + self._offset, self._fire)
            return
        self._handle = None
        self.fired = True
        self._task.cancel()

    def connecting(self, limit: float) -> None:
        """Connecting starts now; its window ends at ``limit`` (monotonic)."""
        self.phase = _Phase.CONNECT
        self.start = time.monotonic()
        self.connect_limit = limit
        handle = self._handle
        if handle is not None and limit < self._armed:
            handle.cancel()
            self._armed = limit
            self._handle = self.loop.call_at(limit + self._offset, self._fire)

    def done(self) -> None:
        """The routine ended: drop the timer."""
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None

    def expired(self) -> bool:
        """True if the CancelledError being handled is this routine's deadline.

        A cancellation asked from outside as well is left to go on (as
        :func:`asyncio.timeout` does, on Python 3.11+).
        """
        if not self.fired:
            return False
        if sys.version_info >= (3, 11):
            return self._task.uncancel() <= self._cancelling
        return True  # 3.10 counts no cancellations: one from outside now is taken as ours

    def reraise(self, endpoint: Transport) -> NoReturn:
        """In an ``except CancelledError`` block: raise the deadline's error if the
        cancellation was this routine's deadline, else let the cancellation go on."""
        if self.expired():
            raise self.error(endpoint) from None
        raise

    def error(self, endpoint: Transport) -> CommunicationError:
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
        routine = _Routine(asyncio.get_running_loop(), deadline, phase=_Phase.SEND)
        try:
            return await self.run(request, routine)
        except asyncio.CancelledError:
            routine.late = self.cut_short(routine)
            routine.reraise(self._transport)
        finally:
            routine.done()

    async def run(self, request: Request, routine: _Routine) -> Reply:
        """Send ``request`` and read its reply; the caller's timer bounds it."""
        sock = self._sock
        if sock is None:
            raise CommunicationError(f"connection {self.id} to {self.peer} is closed")
        conn = self.conn
        data = conn.send(request)
        watched = self._transport._listening or wire_log.isEnabledFor(logging.DEBUG)
        loop = routine.loop
        routine.phase = _Phase.SEND
        try:
            try:
                # A request of a few dozen bytes into an idle connection goes out at
                # once; sock_sendall() only for a rest.
                sent = sock.send(data)
            except BlockingIOError:
                sent = 0
            if sent != len(data):
                await loop.sock_sendall(sock, data[sent:])
        except OSError as exc:
            conn.send_failed()
            if watched:
                self.outgoing(data, request)
            raise CommunicationError(f"send to {self.peer} failed: {exc}") from exc
        except BaseException:  # cut short mid-send: the line may be half out
            conn.send_failed()
            if watched:
                self.outgoing(data, request)
            raise
        if watched:
            self.outgoing(data, request)  # after the send, while the server works
        routine.phase = _Phase.RECEIVE
        selector = _selector_loop(loop)
        while True:  # read first: the reply is often there by now (two turns saved)
            try:
                if selector is None:
                    chunk = await loop.sock_recv(sock, _READ_SIZE)
                else:
                    try:
                        chunk = sock.recv(_READ_SIZE)
                    except BlockingIOError:
                        # sock_recv()'s wait, without its per-call checks.
                        await _ready(loop, sock, selector._add_reader, selector._remove_reader)
                        continue
            except OSError as exc:
                raise CommunicationError(f"receive from {self.peer} failed: {exc}") from exc
            reply = self.received(chunk, watched)
            if reply is not None:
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
        loop = routine.loop
        literal = self.endpoint._literal
        routine.attempting = True  # the deadline now cuts an attempt, not a retry wait
        try:
            if literal is not None:  # an IP address: no resolver (the hot path)
                sock = socket.socket(literal[0], _NONBLOCKING_STREAM)
                try:
                    if not _NONBLOCK:
                        sock.setblocking(False)
                    # loop.sock_connect() without its resolver pass and checks (a
                    # third of a routine's event-loop work; the address is a literal,
                    # resolved once), and a look before waiting: on loopback the
                    # connect has mostly ended, and waiting costs two turns of the loop.
                    if not connect_within(sock, literal[1], 0):
                        await _ready(loop, sock, loop.add_writer, loop.remove_writer)
                        raise_connect_error(sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR))
                except BaseException:
                    sock.close()
                    raise
            else:
                sock = await self._connect_by_name(loop)
        except OSError as exc:
            routine.attempting = False
            said = _said_by_the_os(exc)
            if said is exc:
                raise
            raise said from exc
        routine.attempting = False
        try:  # noqa: SIM105 - once per connection; cheaper than contextlib.suppress
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:  # not every socket family has it; it only costs latency
            pass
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
            sock = socket.socket(family, kind, proto)
            try:
                sock.setblocking(False)
                await loop.sock_connect(sock, address)
            except OSError as exc:
                sock.close()
                last = exc
                continue
            except BaseException:
                sock.close()
                raise
            return sock
        raise last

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

    async def _open(self, deadline: float, routine: _Routine) -> AsyncLink:
        """Take the lock, then a link (the persistent one if healthy, else a new one).

        The lock is released again if no link could be had.

        Raises:
            ConnectTimeout: no connection before the deadline.
            ConnectError: the last attempt failed (refused, unreachable, ...).
        """
        await self._lock.acquire()
        try:
            link, self._link = self._link, None
            if link is not None and kept(link) is not None:
                return link
            # Connect (retrying refusals) before min(now + connect_timeout, deadline).
            # Inline, not a coroutine of its own: every await level here is resumed at
            # each suspension of the routine.
            timeout = self.endpoint.connect_timeout
            limit = deadline if timeout <= 0 else min(deadline, time.monotonic() + timeout)
            routine.connecting(limit)
            try:
                sock = await self._connect_once(limit, routine)
            except OSError as first:
                sock = await self._retry(first, limit, routine)
            return AsyncLink(self.endpoint, sock)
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
        endpoint = self.endpoint
        routine = _Routine(asyncio.get_running_loop(), deadline, endpoint.connect_timeout)
        try:
            link = await self._open(deadline, routine)
            try:
                reply = await link.run(request, routine)
            except BaseException as exc:
                if isinstance(exc, asyncio.CancelledError):
                    routine.late = link.cut_short(routine)
                self._release(link, False)
                raise
        except asyncio.CancelledError:
            routine.reraise(endpoint)
        finally:
            routine.done()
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
        routine = _Routine(asyncio.get_running_loop(), deadline, self.endpoint.connect_timeout)
        try:
            link = await self._open(deadline, routine)
        except asyncio.CancelledError:
            routine.reraise(self.endpoint)
        finally:
            routine.done()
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
