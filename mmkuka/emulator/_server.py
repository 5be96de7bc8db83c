"""The emulator's TCP server: asyncio in a background thread, one coroutine per connection.

Framing, decoding and encoding are the library's own (:class:`~mmkuka.protocol.LineBuffer`,
:class:`~mmkuka.protocol.WireCodec`), with the same wire profile as the client, so a
profile override applies to both sides. State lives in a
:class:`~mmkuka.emulator._state.CellState`, keyed by part ID and shared by every
connection.

Robustness, by construction:

* each connection holds at most ``buffer_limit`` bytes without a record end (it
  reads no more than fits); one byte more is logged and that connection is closed;
* a connection that completes no request for ``idle_timeout`` seconds (counted from
  its opening or its last reply) is closed, however many bytes it trickles, and a
  reply the peer does not read within that time is given up;
* at most ``max_connections`` connections are served at once; more are closed at once;
* every complete request the emulator received is executed exactly once, in order,
  even when the client is already gone (closed, reset, or not reading): a robot that
  sends 803 and disconnects finds its part in the history. A request cut short by
  the disconnect is not executed;
* nothing in the event loop blocks on a peer: delays are ``asyncio.sleep``, writes
  wait on ``drain`` with a timeout, so a slow or hostile client only slows itself;
* :attr:`Emulator.exchanges` and the history are bounded (``max_exchanges``,
  ``max_history``); the oldest entries are dropped beyond that.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

import attrs

from mmkuka._errors import ProtocolError
from mmkuka._net import is_loopback
from mmkuka._ratelimit import RateLimitedLog
from mmkuka._status import Status
from mmkuka._trace import TraceWriter, WireTracer
from mmkuka.emulator._calibration import CalibrationDriver, calibration_settings_from_toml
from mmkuka.emulator._cell import Cell, load_cell
from mmkuka.emulator._faults import Fault, FaultPlan
from mmkuka.emulator._history import HistoryFile
from mmkuka.emulator._replay import ReplayBook, replay_book
from mmkuka.emulator._state import PART_ID_PARAM, CellState, PartRecord, TaskView
from mmkuka.protocol._fields import FieldValue
from mmkuka.protocol._framing import DEFAULT_EOS, LineBuffer
from mmkuka.protocol.codec import Request, RequestError, WireCodec
from mmkuka.protocol.profile import WireProfile, load_profile

if TYPE_CHECKING:
    from mmkuka.emulator._web import WebView

__all__ = ["Emulator", "RecordedExchange", "is_loopback"]

log = logging.getLogger("mmkuka.emulator.server")

_CALIB = "MM_Calib"
_CALIB_PARAMETER_ERROR = int(Status.CALIB_PARAMETER_ERROR)
_READ_SIZE = 65536
_OVERSIZE_DEFAULT = 70_000  # over the robot's largest BUFFSIZE (65534)
_T = TypeVar("_T")

if sys.version_info >= (3, 11):

    async def _within(awaitable: Awaitable[_T], seconds: float) -> _T:
        """``asyncio.wait_for``, without the task 3.11's makes at every call.

        Three per connection (read, drain, close) were most of the emulator's cost per
        KUKA-style connection. A deadline already passed keeps ``wait_for`` exactly.
        """
        if seconds <= 0:
            return await asyncio.wait_for(awaitable, seconds)
        async with asyncio.timeout(seconds):
            return await awaitable

else:  # pragma: no cover - Python 3.10
    _within = asyncio.wait_for


@attrs.frozen
class RecordedExchange:
    """One request the emulator received and what it did about it.

    Attributes:
        conn: the connection id (1, 2, ... per emulator).
        peer: the client, ``host:port``.
        request: the request record as received (terminator and padding removed).
        reply: the bytes sent in answer, or None when nothing was sent.
        routine: the KRL routine of the request, or None if the code is unknown.
        status: the status of the reply that the state machine produced (or the
            ``status`` fault's), None if nothing was produced.
        fault: the kind of the fault that fired, or None.
        received_at: when the request was complete (``time.time()``).
        replied_at: when the reply was handed to the socket, or None.
    """

    conn: int
    peer: str
    request: bytes
    reply: bytes | None
    routine: str | None
    status: int | None
    fault: str | None
    received_at: float
    replied_at: float | None


@attrs.define
class _Conn:
    id: int
    peer: str
    writer: asyncio.StreamWriter
    # True once a reply could not be delivered: the requests still held are executed
    # without replies, then the connection ends.
    gone: bool = False


class _Reader(asyncio.StreamReader):
    """A StreamReader that hands out the bytes received before a reset, then ends.

    The stock reader raises a reset at the next ``read`` even when it holds bytes
    the kernel delivered before the reset: a complete 803 sent just before the
    client vanished would be lost. Here the reset becomes end-of-stream after the
    held bytes; :attr:`reset` keeps it for the log.
    """

    reset: BaseException | None = None

    def set_exception(self, exc: BaseException) -> None:
        self.reset = exc
        self.feed_eof()


def _resolve(host: str, port: int) -> tuple[socket.AddressFamily, tuple[Any, ...]]:
    # One address only: with port 0, binding every address of a name such as
    # "localhost" would give each its own random port.
    infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


class Emulator:
    """A Mech-Metrics server for tests, benches and classrooms.

    Args:
        cell: a :class:`~mmkuka.emulator._cell.Cell`, a cell file path, the name of
            a bundled cell (``"teaching"``, ``"example"``), or None for the built-in
            cell (:func:`~mmkuka.emulator._cell.default_cell`); see
            :func:`~mmkuka.emulator._cell.load_cell`.
        host: the address to bind; loopback by default (anything else is logged
            as a warning: the emulator has no authentication).
        port: the port; 0 picks a free one (read it from :attr:`port`).
        profile: a wire profile or a TOML path (both sides must use the same).
        log: a JSON Lines file (the :mod:`mmkuka._trace` format, source
            ``"emulator"``) appended with every request, reply and connection event.
        idle_timeout: seconds a connection may stay silent before it is closed.
        max_connections: connections served at once; more are closed at once.
        buffer_limit: most bytes held per connection without a record end.
        max_exchanges: most entries kept in :attr:`exchanges`.
        max_history: most entries kept in :attr:`history` (and in the history
            file, which is compacted to them; see :mod:`mmkuka.emulator._history`).
        history_file: a JSON Lines file keeping :attr:`history` across restarts:
            loaded here, appended (one line, fsynced) for every closed task before
            the reply is sent, locked while the emulator runs.
        replay: trace path(s) or a :class:`~mmkuka.emulator._replay.ReplayBook`:
            recorded requests are answered with the recorded reply bytes, the rest
            by the state machine (see :mod:`mmkuka.emulator._replay`); the report
            is ``replay.report()``, logged at :meth:`stop`.
        strict: strict mode (see :mod:`mmkuka.emulator._state`): 803 with no feature
            measured answers 8005, 805 during that part's measurement 8002. ``None``
            (the default) takes the cell's ``strict`` (itself false by default).
        web: serve the web view (page and JSON control API, see
            :mod:`mmkuka.emulator._web`) on this address from the emulator's own event
            loop: ``"[HOST:]PORT"``, a port, or ``(host, port)``; loopback unless a
            host says otherwise. Needs the ``web`` extra (``pip install "mmkuka[web]"``).
        web_token: the token control requests of the web view must carry; default:
            none on loopback, a random one (:attr:`web` ``.token``) beyond it.

    Attributes:
        listeners: callables run on the event loop with every
            :class:`RecordedExchange` as it is recorded (before its reply is written).
            They must be quick and must not raise: the web view's only appends.
        web: the :class:`~mmkuka.emulator._web.WebView`, or None without ``web``.

    Use it as a context manager, or call :meth:`start` and :meth:`stop`::

        with Emulator() as emulator:
            MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host=emulator.host, port=emulator.port)

    Thread-safe: inspection and :meth:`inject` may be called from any thread while
    the server runs in its own.

    Raises:
        ConfigError: the cell, the profile, the cell's calibration table or the
            history file is unusable.
        ValueError: a bad argument (port, an empty host, a limit below 1, a web
            address).
        ~mmkuka.MissingDependency: ``web`` is given and aiohttp is not installed.
    """

    def __init__(
        self,
        cell: Cell | str | os.PathLike[str] | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        profile: WireProfile | str | os.PathLike[str] | None = None,
        log: str | os.PathLike[str] | None = None,
        *,
        idle_timeout: float = 30.0,
        max_connections: int = 1024,
        buffer_limit: int = 65536,
        max_exchanges: int = 100_000,
        max_history: int = 100_000,
        history_file: str | os.PathLike[str] | None = None,
        replay: ReplayBook | str | os.PathLike[str] | Sequence[str] | None = None,
        strict: bool | None = None,
        web: str | int | tuple[str, int] | None = None,
        web_token: str | None = None,
    ) -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port={port!r} must be an integer 0..65535")
        if not isinstance(host, str) or not host.strip():
            # getaddrinfo(None) with AI_PASSIVE means every interface: an empty host
            # must not expose the server by accident. Say "0.0.0.0" to mean that.
            raise ValueError(
                f"host={host!r}: give an address to bind (default 127.0.0.1; "
                "'0.0.0.0' or '::' for every interface)"
            )
        if not idle_timeout > 0:
            raise ValueError(f"idle_timeout={idle_timeout!r} must be > 0 seconds")
        if max_connections < 1 or buffer_limit < 1 or max_exchanges < 1:
            raise ValueError("max_connections, buffer_limit and max_exchanges must be >= 1")
        self.cell = load_cell(cell)
        self.profile = load_profile(profile)
        self.codec = WireCodec(self.profile)
        self.state = CellState(self.cell, self.profile, max_history=max_history, strict=strict)
        self.history_file: HistoryFile | None = None
        if history_file is not None:
            self.history_file = HistoryFile(history_file, max_history)
            self.state.restore(self.history_file.load())
        self.calibration = CalibrationDriver(
            calibration_settings_from_toml(self.cell.calibration, self.cell.source)
        )
        self.replay = replay_book(replay, self.profile)
        self.faults = FaultPlan()
        for fault in self.cell.faults:
            self.faults.add(fault)
        self.idle_timeout = float(idle_timeout)
        self.max_connections = max_connections
        self.buffer_limit = buffer_limit
        self.log_path = os.fspath(log) if log is not None else None
        self._requested = (host, port)
        self._host = host
        self._port = port
        self._exchanges: collections.deque[RecordedExchange] = collections.deque(
            maxlen=max_exchanges
        )
        self._exchanges_lock = threading.Lock()
        self._conn_ids = itertools.count(1)
        self._writer: TraceWriter | None = None
        self._tracer: WireTracer | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._ready = threading.Event()
        self._failure: BaseException | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._connections = 0
        self._closing = False
        self._codes = {r: c.code for r, c in self.profile.commands.items()}
        # A flood of refusals must not become a flood of lines (see mmkuka._ratelimit).
        # (``log`` is the trace-file argument here; the module logger is named.)
        logger = logging.getLogger("mmkuka.emulator.server")
        self._refused = RateLimitedLog(logger, "connection(s) refused at the connection limit")
        self._oversize = RateLimitedLog(logger, "connection(s) closed over the buffer limit")
        self.listeners: list[Callable[[RecordedExchange], None]] = []
        self.web: WebView | None = None
        if web is not None:
            from mmkuka.emulator._web import WebView  # aiohttp only when asked for

            self.web = WebView(self, web, token=web_token)

    def __repr__(self) -> str:
        state = "running" if self.running else "stopped"
        return f"Emulator({self._host}:{self._port}, cell={self.cell.source!r}, {state})"

    # -- lifetime ---------------------------------------------------------------------

    @property
    def host(self) -> str:
        """The bound address (after :meth:`start`), else the one asked for."""
        return self._host

    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`), else the one asked for."""
        return self._port

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)``, ready for :func:`socket.create_connection`."""
        return (self._host, self._port)

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> Emulator:
        """Bind and start serving in a background thread; returns self.

        Raises:
            OSError: the address cannot be bound (in use, not local, ...), or the
                history file cannot be opened or is locked by another emulator.
            ConfigError: the history file changed since it was loaded and is now
                unusable.
            RuntimeError: already started.
        """
        if self._thread is not None:
            raise RuntimeError("this Emulator was already started; make a new one")
        self._open_history()
        try:
            self._start()
        except BaseException:
            self._close_history()
            raise
        if self.web is not None:
            try:
                self.web.start(self._loop)
            except BaseException:
                self.stop()
                raise
        return self

    def _open_history(self) -> None:
        history = self.history_file
        if history is None:
            return
        with self.state.lock:
            if history.changed():  # written by someone else since __init__ loaded it
                log.warning("history file %s changed since it was loaded; reloading", history.path)
                self.state.restore(history.load())
            history.open(lambda: self.state.history)
            self.state.sink = history.append

    def _close_history(self) -> None:
        history = self.history_file
        if history is None:
            return
        with self.state.lock:
            self.state.sink = None
            history.close()

    def _start(self) -> None:
        host, port = self._requested
        family, sockaddr = _resolve(host, port)
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            if os.name != "nt":  # on Windows SO_REUSEADDR would allow two servers per port
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(sockaddr)
            sock.listen(min(self.max_connections, socket.SOMAXCONN))
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        bound = sock.getsockname()
        self._host, self._port = str(bound[0]), int(bound[1])
        if not is_loopback(self._host):
            log.warning(
                "emulator listening on %s:%d, which is not a loopback address: anyone who "
                "can reach it can drive it (it has no authentication)",
                self._host,
                self._port,
            )
        try:
            if self.log_path is not None:
                self._writer = TraceWriter(self.log_path)
                self._tracer = WireTracer(
                    self._writer, source="emulator", profile=self.profile, limit=self.buffer_limit
                )
        except BaseException:
            sock.close()
            raise
        self._thread = threading.Thread(
            target=self._run, args=(sock,), name=f"mmkuka-emulator-{self._port}", daemon=True
        )
        self._thread.start()
        if not self._ready.wait(timeout=30):  # pragma: no cover - a wedged machine
            raise RuntimeError("emulator thread did not start within 30 s")
        if self._failure is not None:
            self._thread.join(timeout=5)
            if self._writer is not None:
                self._writer.close()
            raise RuntimeError(f"emulator failed to start: {self._failure}") from self._failure
        log.info("emulator listening on %s:%d (cell %s)", self._host, self._port, self.cell.source)

    def stop(self, timeout: float = 10.0) -> None:
        """Close every connection and the listening socket, join the thread; idempotent."""
        if self.web is not None:
            self.web.stop()
        thread, loop, event = self._thread, self._loop, self._stop_event
        if thread is not None and loop is not None and event is not None and thread.is_alive():
            with contextlib.suppress(RuntimeError):  # the loop already closed
                loop.call_soon_threadsafe(event.set)
            thread.join(timeout)
            if thread.is_alive():  # pragma: no cover - only if a handler hangs
                log.error("emulator thread did not stop within %.1f s", timeout)
            if self.replay is not None:
                self.replay.log_report()
        self._refused.close()
        self._oversize.close()
        if self._writer is not None:
            self._writer.close()
        self._close_history()

    def __enter__(self) -> Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self, sock: socket.socket) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main(sock))
        except BaseException as exc:  # pragma: no cover - reported to start()
            self._failure = exc
            log.exception("emulator loop failed")
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
                loop.run_until_complete(loop.shutdown_default_executor())
            finally:
                loop.close()
                sock.close()  # a no-op when the server closed it already
                self._ready.set()

    async def _main(self, sock: socket.socket) -> None:
        self._stop_event = asyncio.Event()
        loop = asyncio.get_running_loop()
        # The stream reader's own buffer pauses reading at twice its limit: tie it to
        # buffer_limit, so a connection holds a bounded amount whatever it sends.
        limit = max(self.buffer_limit, 4096)

        def protocol() -> asyncio.StreamReaderProtocol:
            reader = _Reader(limit=limit, loop=loop)
            return asyncio.StreamReaderProtocol(reader, self._on_client, loop=loop)

        # asyncio calls listen(backlog) again (default 100): keep the backlog start() chose,
        # so a burst of connections is not dropped at SYN time.
        server = await loop.create_server(
            protocol, sock=sock, backlog=min(self.max_connections, socket.SOMAXCONN)
        )
        self._ready.set()
        try:
            await self._stop_event.wait()
        finally:
            server.close()
            self._closing = True
            # A connection accepted just before close() may not have started its task
            # yet: let every such task run its first step (it sees _closing and closes
            # its socket), then cancel what is left. Bounded; one round is the rule.
            current = asyncio.current_task()
            for _ in range(100):
                for _ in range(3):
                    await asyncio.sleep(0)
                tasks = [t for t in self._tasks if not t.done()]
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                if not self._tasks and all(t is current for t in asyncio.all_tasks()):
                    break
            await server.wait_closed()

    # -- inspection -------------------------------------------------------------------

    @property
    def exchanges(self) -> list[RecordedExchange]:
        """Every request received and its reply, oldest first (a snapshot)."""
        with self._exchanges_lock:
            return list(self._exchanges)

    @property
    def history(self) -> list[PartRecord]:
        """Every closed task (judged parts and aborted tasks), oldest first."""
        return self.state.history

    @property
    def open_tasks(self) -> dict[int, TaskView]:
        """Part ID -> snapshot of its open measurement task."""
        return self.state.open_tasks

    @property
    def active_project(self) -> int | None:
        """The active Mech-Metrics project, or None."""
        return self.state.active_project

    @property
    def main_view(self) -> PartRecord | None:
        """The finished part last selected by 805, or None."""
        return self.state.main_view

    @property
    def strict(self) -> bool:
        """Whether strict mode is on (from ``strict=`` or the cell)."""
        return self.state.strict

    @property
    def connections(self) -> int:
        """Connections open now."""
        return self._connections

    def reset(self) -> None:
        """Back to the start: state, history, exchanges, calibration; cell faults re-armed.

        With a history file, the file is emptied too (it always holds what
        :attr:`history` holds).
        """
        with self.state.lock:
            self.state.reset()
            if self.history_file is not None:
                self.history_file.clear()
            self.calibration.reset()
        if self.replay is not None:
            self.replay.rewind()
        with self._exchanges_lock:
            self._exchanges.clear()
        self.faults.clear()
        for fault in self.cell.faults:
            self.faults.add(fault)

    # -- faults -----------------------------------------------------------------------

    def inject(
        self,
        command: str | int | None = None,
        fault: str = "no_reply",
        *,
        part: int | None = None,
        count: int | None = None,
        after: int = 0,
        **options: Any,
    ) -> Fault:
        """Arm a fault (see :mod:`mmkuka.emulator._faults` for the kinds).

        Args:
            command: the KRL routine (``"MSR_Measure_Feature"``), its command code
                under this emulator's profile (``802``), or None for every request.
            fault: the kind: ``no_reply``, ``delay``, ``close``, ``partial``,
                ``split``, ``garbage``, ``wrong_echo``, ``oversize``, ``status``.
            part: only for this part ID.
            count: fire this many times, then disarm; None = until cleared.
            after: let this many matching requests through first.
            **options: the kind's parameters: ``seconds`` (delay), ``chunk`` and
                ``pause`` (split), ``data`` (garbage, bytes), ``echo``
                (wrong_echo), ``size`` (oversize, partial), ``status`` (status),
                ``process`` (whether the request still changes the state).

        Returns:
            The :class:`~mmkuka.emulator._faults.Fault`, for :meth:`FaultPlan.remove`.

        Raises:
            ValueError: unknown kind, command or option, or a bad value.
        """
        routine: str | None
        if command is None or (isinstance(command, str) and command in self.profile.commands):
            routine = command
        else:
            code = command if isinstance(command, int) else None
            if isinstance(command, str) and command.isdigit():
                code = int(command)
            by_code = self.profile.by_code.get(code) if code is not None else None
            if by_code is None:
                raise ValueError(
                    f"command={command!r} is neither a KRL routine nor a command code of "
                    f"the profile; routines: {', '.join(self.profile.commands)}"
                )
            routine = by_code.routine
        try:
            made = Fault(fault, routine, part, count, after, **options)
        except TypeError as exc:
            raise ValueError(f"inject(): {exc}") from None
        log.info("fault armed: %s", made.describe())
        return self.faults.add(made)

    def clear_faults(self) -> None:
        """Disarm every fault (including those of the cell file)."""
        self.faults.clear()

    # -- connections ------------------------------------------------------------------

    def _trace(self, method: str, *args: Any, **kwargs: Any) -> None:
        tracer = self._tracer
        if tracer is None:
            return
        try:
            getattr(tracer, method)(*args, **kwargs)
        except (OSError, ValueError):  # a full disk must not stop the server
            log.exception("cannot write the emulator log %s", self.log_path)

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        conn_id = next(self._conn_ids)
        peername = writer.get_extra_info("peername")
        peer = f"{peername[0]}:{peername[1]}" if isinstance(peername, tuple) else str(peername)
        self._trace("open", conn_id, peer)
        note = "closed by the emulator"
        try:
            if self._closing:
                return
            if self._connections >= self.max_connections:
                self._refused.event(
                    "connection %d from %s refused: %d connections open (the limit)",
                    conn_id,
                    peer,
                    self._connections,
                )
                self._trace("event", conn_id, peer, "error", error="too many connections")
                return
            self._connections += 1
            try:
                log.debug("connection %d from %s", conn_id, peer)
                note = await self._serve(_Conn(conn_id, peer, writer), reader)
            finally:
                self._connections -= 1
        except asyncio.CancelledError:
            note = "emulator stopped"
            if not self._closing:
                raise
            # Cancelled by stop(): end normally. A connection task that ends cancelled
            # makes asyncio's StreamReaderProtocol done-callback (3.11+) call
            # task.exception() on it, which logs "Exception in callback ...
            # CancelledError" with a traceback for every open connection.
            if task is not None and sys.version_info >= (3, 11):
                task.uncancel()
        except Exception:
            # A bug must cost one connection, never the server.
            log.exception("connection %d from %s failed", conn_id, peer)
            self._trace("event", conn_id, peer, "error", error="internal error")
        finally:
            writer.close()
            with contextlib.suppress(Exception, asyncio.CancelledError):
                await _within(writer.wait_closed(), 1.0)
            self._trace("close", conn_id, peer, note=note)
            if task is not None:
                self._tasks.discard(task)

    async def _serve(self, conn: _Conn, reader: asyncio.StreamReader) -> str:
        """Answer the connection's requests until it ends; returns why (a trace note)."""
        buffer = LineBuffer(DEFAULT_EOS, self.buffer_limit)
        # The bytes not yet given to a record, so each record keeps its raw form
        # (terminator and skipped padding included) for the trace.
        mirror = bytearray()
        loop = asyncio.get_running_loop()
        # A request must be complete within idle_timeout of the opening or the last
        # reply, however it trickles in: a byte every second is no way to hold a
        # connection (slowloris).
        deadline = loop.time() + self.idle_timeout
        while True:
            # Never read more than fits under the limit: a 10 MiB line is refused
            # after buffer_limit + 1 bytes, and that is all it ever costs.
            size = min(_READ_SIZE, self.buffer_limit + 1 - buffer.pending)
            try:
                data = await _within(reader.read(size), deadline - loop.time())
            except asyncio.TimeoutError:
                log.info(
                    "connection %d from %s: no complete request for %.1f s: closed",
                    conn.id,
                    conn.peer,
                    self.idle_timeout,
                )
                self._trace("event", conn.id, conn.peer, "error", error="idle timeout")
                return "idle timeout"
            except OSError as exc:
                return f"reset by the client: {exc}"
            if not data:
                if mirror:  # an unfinished last request: the trace marks it partial
                    self._trace("feed", conn.id, conn.peer, "request", bytes(mirror))
                reset = reader.reset if isinstance(reader, _Reader) else None
                if reset is not None:
                    return f"reset by the client: {reset}"
                if conn.gone:
                    return "reply not taken"
                self._trace("feed", conn.id, conn.peer, "request", b"")
                self._trace("event", conn.id, conn.peer, "eof", note="client closed its side")
                with contextlib.suppress(ProtocolError):  # an unfinished last request
                    buffer.feed_eof()
                return "client closed"
            mirror += data
            try:
                buffer.feed(data)
                while (record := buffer.next_record()) is not None:
                    used = len(mirror) - buffer.pending
                    raw = bytes(mirror[:used])
                    del mirror[:used]
                    if not await self._answer(conn, record, raw):
                        return "closed by the emulator"
                    deadline = loop.time() + self.idle_timeout
            except ProtocolError as exc:
                self._oversize.event("connection %d from %s closed: %s", conn.id, conn.peer, exc)
                if mirror:
                    self._trace("feed", conn.id, conn.peer, "request", bytes(mirror))
                self._trace("event", conn.id, conn.peer, "error", error=str(exc))
                return "request over the buffer limit"

    def _decode(
        self, record: bytes
    ) -> tuple[Request | None, RequestError | None, str | None, int | None]:
        try:
            request = self.codec.decode_request(record)
        except RequestError as exc:
            return None, exc, exc.routine, None
        param = PART_ID_PARAM.get(request.routine)
        part = int(request.args[param]) if param is not None else None
        return request, None, request.routine, part

    def _process(self, request: Request | None, error: RequestError | None) -> tuple[bytes, int]:
        """Run the request through the state machine; returns (reply, status)."""
        if error is not None:
            if error.routine == _CALIB:
                # A calibration line that does not decode is a calibration parameter error.
                return self.codec.encode_reply(
                    _CALIB, _CALIB_PARAMETER_ERROR
                ), _CALIB_PARAMETER_ERROR
            return self.codec.encode_error(error.echo, error.status), error.status
        assert request is not None
        outputs: Mapping[str, FieldValue]
        if request.routine == _CALIB:
            with self.state.lock:
                status, outputs = self.calibration.handle(request.args)
        else:
            status, outputs = self.state.handle(request)
        return self.codec.encode_reply(request.routine, status, outputs), status

    def _dry_reply(self, routine: str | None, record: bytes) -> bytes:
        # What a fault mangles when the request was not processed: a success reply
        # with zero outputs, or the 8002 answer to an undecodable request.
        if routine is not None:
            command = self.profile.commands[routine]
            return self.codec.encode_reply(
                routine, command.success, self.codec.zero_outputs(routine)
            )
        head = record.split(b",", 1)[0]
        echo = head.decode("ascii") if head.isdigit() and len(head) <= 9 else "0"
        return self.codec.encode_error(echo, int(Status.INVALID_PARAMETER))

    def _remember(
        self,
        conn: _Conn,
        record: bytes,
        reply: bytes | None,
        routine: str | None,
        status: int | None,
        fault: Fault | None,
        received_at: float,
    ) -> None:
        if conn.gone:  # nothing will be written
            reply = None
        replied_at = time.time() if reply is not None else None
        kind = fault.kind if fault else None
        exchange = RecordedExchange(
            conn.id, conn.peer, record, reply, routine, status, kind, received_at, replied_at
        )
        with self._exchanges_lock:
            self._exchanges.append(exchange)
        for listener in self.listeners:
            listener(exchange)
        if log.isEnabledFor(logging.INFO):
            tag = f" [fault {fault.kind}]" if fault else ""
            log.info(
                "#%d %s: %s -> %s%s",
                conn.id,
                conn.peer,
                record.decode("latin-1"),
                reply.strip().decode("latin-1") if reply is not None else "(no reply)",
                tag,
            )

    async def _send(self, conn: _Conn, data: bytes) -> bool:
        """Write a reply; False (and the connection marked gone) if it cannot be."""
        writer = conn.writer
        if conn.gone:
            return False
        if writer.is_closing():  # the client reset or closed: nobody to answer
            conn.gone = True
            log.info("connection %d from %s: client gone; reply dropped", conn.id, conn.peer)
            return False
        # Logged before it is written, so that a client holding the reply finds it in
        # the log (and in exchanges) already.
        self._trace("feed", conn.id, conn.peer, "reply", data)
        writer.write(data)
        try:
            if writer.transport.get_write_buffer_size():
                await _within(writer.drain(), self.idle_timeout)
            else:  # written at once, the usual case: drain cannot wait, so no timer
                await writer.drain()
        except (asyncio.TimeoutError, OSError):
            log.info("connection %d from %s: reply not taken; closed", conn.id, conn.peer)
            conn.gone = True
            # Abort (no more waiting on this peer): the reader then ends after the
            # bytes it holds, whose requests are still executed.
            writer.transport.abort()
            return False
        return True

    async def _answer(self, conn: _Conn, record: bytes, raw: bytes) -> bool:
        """Answer one request record; returns False when the connection must close."""
        received_at = time.time()
        self._trace("feed", conn.id, conn.peer, "request", raw)
        request, error, routine, part = self._decode(record)
        if error is not None:
            log.info("#%d %s: %r refused: %s", conn.id, conn.peer, record[:80], error.reason)
        fault = self.faults.match(routine, part)
        reply: bytes | None = None
        status: int | None = None
        if fault is None or fault.processes:
            reply, status = self._process(request, error)
            if self.replay is not None:  # a recorded reply replaces the state machine's
                reply, status = self.replay.answer(record, reply, status)
        delay = self.cell.delays.get(routine) if routine is not None else None
        if delay:
            await asyncio.sleep(delay)
        if fault is None:
            assert reply is not None
            self._remember(conn, record, reply, routine, status, None, received_at)
            # A reply that cannot be delivered does not end the connection: the
            # requests it still holds are executed (see _send and _Reader).
            await self._send(conn, reply)
            return True
        return await self._apply(conn, fault, record, routine, reply, status, received_at)

    async def _apply(
        self,
        conn: _Conn,
        fault: Fault,
        record: bytes,
        routine: str | None,
        reply: bytes | None,
        status: int | None,
        received_at: float,
    ) -> bool:
        """Misbehave as ``fault`` says; returns False when the connection must close."""
        kind = fault.kind
        log.info("#%d %s: fault %s on %r", conn.id, conn.peer, fault.describe(), record[:80])
        base = reply if reply is not None else self._dry_reply(routine, record)
        terminator = self.profile.reply_terminator
        if kind in ("no_reply", "close"):
            self._remember(conn, record, None, routine, status, fault, received_at)
            return kind == "no_reply"  # no_reply keeps the connection open, silent
        if kind == "delay":
            await asyncio.sleep(fault.seconds)
            self._remember(conn, record, base, routine, status, fault, received_at)
            await self._send(conn, base)
            return True
        if kind == "split":
            self._remember(conn, record, base, routine, status, fault, received_at)
            for start in range(0, len(base), fault.chunk):
                if start:
                    await asyncio.sleep(fault.pause)
                if not await self._send(conn, base[start : start + fault.chunk]):
                    break
            return True
        if kind == "partial":
            body = base[: len(base) - len(terminator)] if base.endswith(terminator) else base
            size = fault.size if fault.size is not None else body.rfind(b",") + 1
            data = body[: min(size, len(body))]
            self._remember(conn, record, data, routine, status, fault, received_at)
            await self._send(conn, data)
            return False
        head = record.split(b",", 1)[0].decode("latin-1")
        code = str(self._codes[routine]) if routine is not None else head
        if kind == "garbage":
            data = fault.data
        elif kind == "wrong_echo":
            echo = fault.echo
            if echo is None:
                echo = str(int(code) + 1) if code.isdigit() and len(code) <= 9 else "999"
            comma = base.find(b",")
            data = echo.encode("ascii") + (base[comma:] if comma != -1 else b"," + base)
        elif kind == "oversize":
            size = fault.size if fault.size is not None else _OVERSIZE_DEFAULT
            head_bytes = f"{code},".encode("latin-1")
            fill = max(0, size - len(head_bytes) - len(terminator))
            data = head_bytes + b"9" * fill + terminator
        else:  # "status"
            status = fault.status
            if routine is not None:
                data = self.codec.encode_reply(routine, status, {})
            else:
                data = f"{code},{status}".encode("latin-1") + terminator
        self._remember(conn, record, data, routine, status, fault, received_at)
        await self._send(conn, data)
        return True
