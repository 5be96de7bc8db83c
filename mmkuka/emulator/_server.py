"""The emulator's TCP server: one :class:`asyncio.Protocol` per connection, in a background thread.

Each TCP connection is a :class:`_Link` driving one server-role
:class:`~mmkuka.protocol.Connection` (the same sans-IO object the robot side uses):
the connection frames and decodes each request once, :meth:`Emulator._reply_to` turns
it into reply bytes, and the connection notes the reply sent. The wire profile is the
client's, so a profile override applies to both sides. State lives in a
:class:`~mmkuka.emulator._state.CellState`, keyed by part ID and shared by every
connection; it knows nothing of I/O.

Fairness and back-pressure, by construction:

* a connection answers at most :data:`SLICE_RECORDS` requests per event-loop turn,
  then yields (reading paused until its held requests are answered): a client that
  pipelines thousands of requests delays every other connection by one slice per
  turn, never by its whole backlog;
* a client that pipelines without reading its replies is paused: once its unread
  replies pass the transport's high-water mark (64 KiB), its requests are neither
  read nor executed until it reads (and it is given up after ``idle_timeout``);
* each connection holds at most ``buffer_limit`` bytes without a record end (it
  takes no more than fits, plus one chunk read from the socket and held unread);
  one byte more is logged and that connection is closed.

Robustness:

* a connection that completes no request for ``idle_timeout`` seconds (counted from
  its opening or its last reply) is closed, however many bytes it trickles, and a
  reply the peer does not read within that time is given up;
* at most ``max_connections`` connections are served at once; more are closed at once;
* every complete request the emulator received is executed exactly once, in order,
  even when the client is already gone (closed, reset, or not reading): a robot that
  sends 803 and disconnects finds its part in the history. A request cut short by
  the disconnect is not executed;
* nothing in the event loop blocks on a peer: delays are timers, writes never wait;
* :attr:`Emulator.exchanges` and the history are bounded (``max_exchanges``,
  ``max_history``); the oldest entries are dropped beyond that.

The event loop is uvloop's when it is installed (``pip install 'mmkuka[fast]'``),
else the standard library's; ``Emulator(loop="asyncio")`` refuses uvloop.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Final

import attrs

from mmkuka._errors import RemoteProtocolError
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
from mmkuka.protocol._framing import PADDING
from mmkuka.protocol.codec import Reply, Request, RequestError, WireCodec
from mmkuka.protocol.connection import NEED_DATA, Connection, ConnectionClosed, Refusal, Role
from mmkuka.protocol.profile import WireProfile, load_profile

if TYPE_CHECKING:
    from mmkuka.emulator._web import WebView

__all__ = ["EVENT_LOOPS", "SLICE_RECORDS", "Emulator", "RecordedExchange", "is_loopback"]

log = logging.getLogger("mmkuka.emulator.server")

SLICE_RECORDS: Final = 16
"""Most requests one connection answers per event-loop turn before it yields.

At a few microseconds per request, 20 connections each pipelining without pause hold
the loop for a few milliseconds per turn; a robot's request waits about one turn.
"""

EVENT_LOOPS: tuple[str, ...] = ("auto", "asyncio", "uvloop")
"""``Emulator(loop=...)`` values: ``auto`` takes uvloop when it is installed."""

_CALIB = "MM_Calib"
_CALIB_PARAMETER_ERROR = int(Status.CALIB_PARAMETER_ERROR)
_OVERSIZE_DEFAULT = 70_000  # over the robot's largest BUFFSIZE (65534)
_MEMO_SIZE = 4096  # distinct request lines (and replies) remembered; then forgotten at once
_STOP_ROUNDS = 100  # bounded shutdown: loop turns given to connections to close
_UNSET: Final[Any] = object()  # not asked for yet
_INFO = logging.INFO  # read per reply: a module global, not the logging module's
# Protocol objects of ended connections kept for the next ones: a robot opens one
# connection per command, so one is reused again and again; a burst needs a few.
_ENDED_LINKS_KEPT: Final = 16
_SERVER = Role.SERVER  # read per connection (an enum member costs more on Python 3.11)


def _resolve(host: str, port: int) -> tuple[socket.AddressFamily, tuple[Any, ...]]:
    # One address only: with port 0, binding every address of a name such as
    # "localhost" would give each its own random port.
    infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


def _loop_factory(choice: str) -> tuple[str, Callable[[], asyncio.AbstractEventLoop]]:
    """The event loop ``choice`` names: ``(name, factory)``.

    Raises:
        ValueError: an unknown choice, or ``"uvloop"`` when it is not installed.
    """
    if choice not in EVENT_LOOPS:
        raise ValueError(f"loop={choice!r} must be one of {', '.join(EVENT_LOOPS)}")
    if choice != "asyncio":
        try:
            import uvloop
        except ImportError:
            if choice == "uvloop":
                raise ValueError(
                    "loop='uvloop': uvloop is not installed (pip install 'mmkuka[fast]')"
                ) from None
        else:
            return "uvloop", uvloop.new_event_loop
    return "asyncio", asyncio.new_event_loop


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


def _peer_text(peername: Any) -> str:
    return f"{peername[0]}:{peername[1]}" if isinstance(peername, tuple) else str(peername)


def _exchange(conn: int, peername: Any, raw: bytes, *rest: Any) -> RecordedExchange:
    return RecordedExchange(conn, _peer_text(peername), raw.strip(PADDING), *rest)


class _MemoCodec(WireCodec):
    """The profile's codec, remembering the requests and replies it made.

    A robot repeats the same few lines (``802,1,1`` every cycle), so each distinct
    request line is decoded once and each distinct reply encoded once; the exchanges
    kept by :attr:`Emulator.exchanges` then share one bytes object per distinct line.
    Both memos are bounded (:data:`_MEMO_SIZE`), and forgotten at once when full.
    """

    def __init__(self, profile: WireProfile) -> None:
        super().__init__(profile)
        self._decoded: dict[bytes, Request] = {}
        self._encoded: dict[tuple[Any, ...], Reply] = {}
        self._success = {r: c.success for r, c in profile.commands.items()}

    def recall(self, raw: bytes) -> Request | None:
        known = self._decoded.get(raw)
        # (a record decoded without its raw bytes is remembered by the record: not this)
        return known if known is not None and known.raw else None

    def decode_request(self, record: bytes, raw: bytes = b"") -> Request:
        key = raw or record
        known = self._decoded.get(key)
        if known is not None:
            return known
        request = super().decode_request(record, raw)  # RequestError: not remembered
        if len(self._decoded) >= _MEMO_SIZE:
            self._decoded.clear()
        self._decoded[key] = request
        return request

    def reply_event(self, routine: str, status: int, outputs: Mapping[str, FieldValue]) -> Reply:
        """The reply event for ``(routine, status, outputs)``, its wire bytes in ``raw``."""
        key = (routine, status, *outputs.items()) if outputs else (routine, status)
        known = self._encoded.get(key)
        if known is not None:
            return known
        data = self.encode_reply(routine, status, outputs)
        command = self.profile.commands[routine]
        ok = status == command.success
        values = dict(self.zero_outputs(routine))
        if ok:  # what the wire carries, as a robot decoding it would see it
            values.update({n: outputs[n] for n in command.reply if n in outputs})
        reply = Reply(routine, command.code, status, MappingProxyType(values), ok, data)
        if len(self._encoded) >= _MEMO_SIZE:
            self._encoded.clear()
        self._encoded[key] = reply
        return reply

    def dry_reply(self, routine: str) -> Reply:
        """A success reply with zero outputs (what a fault mangles when the request
        was not processed)."""
        return self.reply_event(routine, self._success[routine], {})


class Emulator:
    """A Mech-Metrics server for tests, benches and classrooms.

    Args:
        cell: a :class:`~mmkuka.emulator._cell.Cell`, a cell file path, or None for
            the built-in cell (:func:`~mmkuka.emulator._cell.default_cell`).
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
        loop: the event loop: ``"auto"`` (uvloop when installed, else asyncio's),
            ``"asyncio"`` (the standard library's, even when uvloop is installed) or
            ``"uvloop"`` (an error when it is not installed). See :attr:`event_loop`.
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
        event_loop: the event loop serving, ``"uvloop"`` or ``"asyncio"``.
        listeners: callables run on the event loop with every
            :class:`RecordedExchange` as it is recorded (the usual one just after its
            reply is handed to the socket, in the same loop callback).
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
        ValueError: a bad argument (port, an empty host, a limit below 1, an unknown
            event loop or uvloop asked for and not installed, a web address).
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
        loop: str = "auto",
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
        # event_loop: which loop serves, "uvloop" or "asyncio" (see the Attributes).
        self.event_loop, self._new_loop = _loop_factory(loop)
        self.cell = load_cell(cell)
        self.profile = load_profile(profile)
        self._memo = _MemoCodec(self.profile)
        self.codec: WireCodec = self._memo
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
        # Kept as plain tuples and made RecordedExchange objects when first read (a
        # tuple costs a tenth of the object to make, per request).
        self._exchanges: collections.deque[RecordedExchange | tuple[Any, ...]] = collections.deque(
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
        self._links: set[_Link] = set()  # every connection not yet finished with
        self._connections = 0
        self._closing = False
        # Idle deadlines: each connection notes when it was last active (_Link.active,
        # one store per reply); one timer, armed for the earliest deadline that may
        # have come, sweeps the open connections (_expire) and re-arms for the next.
        self._idle_timer: asyncio.TimerHandle | None = None
        # The loop's clock (``loop.time()``): asyncio's is time.monotonic, read at once.
        self._clock: Callable[[], float] = time.monotonic
        # asyncio's transports keep the peer's address from their start, so it is asked
        # for when first needed (after the first reply); uvloop's ask the socket, which
        # may be closed by then: asked for as bytes arrive (_Link._ask_peer).
        self._peer_at_once = False
        # The protocol for the next connection, made ready while the last reply
        # travelled, and those of ended connections, to be made as new for that.
        # (Both off the path from a request to its reply: the connection's end and
        # the next one's start come in the same loop turn as its request.)
        self._spare: _Link | None = None
        self._ended_links: list[_Link] = []
        self._delays = dict(self.cell.delays)
        # No replay, no cell delay and (see _start) no log: a request is answered the
        # short way unless a fault is armed (_Link._answer).
        self._plain = self.replay is None and not self._delays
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
                self._plain = False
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
        log.info(
            "emulator listening on %s:%d (cell %s, %s event loop)",
            self._host,
            self._port,
            self.cell.source,
            self.event_loop,
        )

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
        loop = self._new_loop()
        self._loop = loop
        if not isinstance(loop, asyncio.BaseEventLoop):  # uvloop
            self._clock = loop.time
            self._peer_at_once = True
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
        # asyncio calls listen(backlog) again (default 100): keep the backlog start() chose,
        # so a burst of connections is not dropped at SYN time.
        server = await loop.create_server(
            self._new_link, sock=sock, backlog=min(self.max_connections, socket.SOMAXCONN)
        )
        self._ready.set()
        try:
            await self._stop_event.wait()
        finally:
            server.close()
            self._closing = True
            # A connection accepted just before close() may not have been made yet:
            # give every one a few turns (it sees _closing and closes), close the
            # others, and abort what is still open after that. Bounded.
            for round_ in range(_STOP_ROUNDS):
                for link in list(self._links):
                    link.stop(abort=round_ >= _STOP_ROUNDS // 2)
                for _ in range(3):
                    await asyncio.sleep(0)
                if not self._links:
                    break
                await asyncio.sleep(0.01)
            if self._idle_timer is not None:
                self._idle_timer.cancel()
            await server.wait_closed()

    def _new_link(self) -> _Link:
        """The protocol of a new connection: the one made ready while the last reply
        travelled (a connection per KUKA command: nothing to make before its answer)."""
        link = self._spare
        if link is None:
            return _Link(self)
        self._spare = None
        return link

    def _make_spare(self) -> None:
        """Ready the next connection's protocol (called once a reply is written): the
        object of a connection that ended, made as new, or a new one."""
        ended = self._ended_links
        if ended:
            link = ended.pop()
            link.renew()
            self._spare = link
        else:
            self._spare = _Link(self)

    # -- inspection -------------------------------------------------------------------

    @property
    def exchanges(self) -> list[RecordedExchange]:
        """Every request received and its reply, oldest first (a snapshot)."""
        with self._exchanges_lock:
            held = self._exchanges
            made = [x if isinstance(x, RecordedExchange) else _exchange(*x) for x in held]
            held.clear()  # each entry is made an object once
            held.extend(made)
            return made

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
        with self._exchanges_lock:
            self._exchanges.clear()
        self.faults.clear()
        for fault in self.cell.faults:
            self.faults.add(fault)
        if self.replay is not None:
            self.replay.rewind()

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

    # -- requests to replies --------------------------------------------------------

    def _reply_to(
        self,
        conn: Connection,
        request: Request | None,
        error: RequestError | None,
        process: bool = True,
    ) -> tuple[Reply | Refusal, bytes]:
        """Where a decoded request becomes reply bytes: the one place that does it.

        Runs ``request`` through the state machine (or the calibration driver) and
        has ``conn`` encode the answer; a request that did not decode (``error``) is
        refused with its echo and status (701: 7001). With ``process`` False (a fault
        that says so) the state is left alone and the bytes are a success reply with
        zero outputs, for the fault to mangle.

        Returns:
            The event sent (a :class:`Reply`, or a :class:`Refusal`) and its bytes.
        """
        if error is not None:
            status = _CALIB_PARAMETER_ERROR if error.routine == _CALIB else error.status
            refusal = Refusal(error.echo, status)
            return refusal, conn.send(refusal)
        assert request is not None
        routine = request.routine
        if not process:
            reply = self._memo.dry_reply(routine)
        else:
            outputs: Mapping[str, FieldValue]
            if routine == _CALIB:
                with self.state.lock:
                    status, outputs = self.calibration.handle(request.args)
            else:
                status, outputs = self.state.handle(request)
            reply = self._memo.reply_event(routine, status, outputs)
        return reply, conn.send(reply)

    def _remember(
        self,
        link: _Link,
        raw: bytes,
        reply: bytes | None,
        routine: str | None,
        status: int | None,
        fault: Fault | None,
        received_at: float,
    ) -> None:
        """Record an exchange now (a fault's, a logged one): see :meth:`_Link._flush`
        for the usual one, recorded as its reply is written."""
        if link.gone:  # nothing will be written
            reply = None
        replied_at = time.time() if reply is not None else None
        kind = fault.kind if fault else None
        # The request as received: RecordedExchange.request strips it when first read.
        exchange = (link.id, link.peername, raw, reply, routine, status, kind, received_at,
                    replied_at)  # fmt: skip
        made = None
        with self._exchanges_lock:
            if link.unrecorded:  # answered before this one, their replies not yet written
                made = self._record(link, time.time())
            self._exchanges.append(exchange)
        if made:
            self._recorded(link, made)
        self._recorded(link, (exchange,))

    def _record(self, link: _Link, replied_at: float | None) -> Sequence[tuple[Any, ...]]:
        """Append the exchanges of ``link`` that wait for their replies to be written
        (``_exchanges_lock`` held); returns them. ``replied_at`` None: the replies were
        not sent (the client gone), recorded as no reply."""
        unrecorded = link.unrecorded
        peername = link._peername
        if peername is _UNSET:  # asked for once (the property), then read as it is
            peername = link.peername
        sent = replied_at is not None
        if len(unrecorded) == 1:  # the usual case
            raw, reply, routine, status, received_at = unrecorded.pop()
            exchange = (link.id, peername, raw, reply if sent else None, routine, status, None,
                        received_at, replied_at)  # fmt: skip
            self._exchanges.append(exchange)
            return (exchange,)
        made = [
            (link.id, peername, raw, reply if sent else None, routine, status, None,
             received_at, replied_at)
            for raw, reply, routine, status, received_at in unrecorded
        ]  # fmt: skip
        unrecorded.clear()
        self._exchanges.extend(made)
        return made

    def _recorded(self, link: _Link, made: Sequence[tuple[Any, ...]]) -> None:
        """What follows an exchange recorded: the listeners, the INFO line."""
        if self.listeners:  # the web view: a RecordedExchange for it, made only then
            for exchange in made:
                recorded = _exchange(*exchange)
                for listener in self.listeners:
                    try:
                        listener(recorded)
                    except Exception:  # its reply is sent: the connection goes on
                        log.exception("emulator listener %r failed", listener)
        if log.isEnabledFor(logging.INFO):
            for _, _, raw, reply, _, _, kind, _, _ in made:
                log.info(
                    "#%d %s: %s -> %s%s",
                    link.id,
                    link.peer,
                    raw.strip(PADDING).decode("latin-1"),
                    reply.strip().decode("latin-1") if reply is not None else "(no reply)",
                    f" [fault {kind}]" if kind else "",
                )

    def _mangle(
        self, fault: Fault, request: Request | None, error: RequestError | None, base: bytes
    ) -> tuple[bytes, int | None]:
        """The bytes a sending fault puts on the wire instead of ``base`` (the reply or
        the dry reply), and the status it answers (``status`` fault), else None."""
        kind = fault.kind
        terminator = self.profile.reply_terminator
        if kind == "partial":
            body = base[: len(base) - len(terminator)] if base.endswith(terminator) else base
            size = fault.size if fault.size is not None else body.rfind(b",") + 1
            return body[: min(size, len(body))], None
        if kind == "garbage":
            return fault.data, None
        code = str(request.code) if request is not None else error.echo if error else "0"
        if kind == "wrong_echo":
            echo = fault.echo
            if echo is None:
                echo = str(int(code) + 1) if code.isdigit() and len(code) <= 9 else "999"
            comma = base.find(b",")
            return echo.encode("ascii") + (base[comma:] if comma != -1 else b"," + base), None
        if kind == "oversize":
            size = fault.size if fault.size is not None else _OVERSIZE_DEFAULT
            head = f"{code},".encode("ascii")
            fill = max(0, size - len(head) - len(terminator))
            return head + b"9" * fill + terminator, None
        # "status"
        if request is not None:
            return self.codec.encode_reply(request.routine, fault.status, {}), fault.status
        return self.codec.encode_error(code, fault.status), fault.status

    # -- the log ----------------------------------------------------------------------

    def _log(self, method: str, *args: Any, **kwargs: Any) -> None:
        tracer = self._tracer
        if tracer is None:
            return
        try:
            getattr(tracer, method)(*args, **kwargs)
        except (OSError, ValueError):  # a full disk must not stop the server
            log.exception("cannot write the emulator log %s", self.log_path)

    def _log_reply_bytes(self, link: _Link, routine: str | None, data: bytes, ends: bool) -> None:
        """Log bytes sent that are not a reply event (a refusal, a fault's mangled
        reply) as the robot reads them: framed and decoded as the answer to
        ``routine``; ``ends``: the connection closes after them."""
        reader = Connection(Role.ROBOT, self.codec, limit=self.buffer_limit, relay=True)
        reader.expect(routine)
        try:
            reader.receive_data(data)
        except RemoteProtocolError as exc:  # over BUFFSIZE without a record end
            self._log("undecoded", link.id, link.peer, "reply", exc)
            return
        if ends:
            reader.receive_data(b"")
        while True:
            try:
                event = reader.next_event()
            except RemoteProtocolError as exc:
                self._log("undecoded", link.id, link.peer, "reply", exc)
                if exc.partial:
                    return
                continue
            if isinstance(event, Reply):
                self._log("reply", link.id, link.peer, event)
                continue
            if reader.pending:  # sent without a record end, the connection goes on
                held = reader.take_unfinished()
                cut = RemoteProtocolError(
                    f"{len(held)} bytes sent without a record end", raw=held, partial=True
                )
                self._log("undecoded", link.id, link.peer, "reply", cut)
            return

    # -- idle deadlines ---------------------------------------------------------------

    def _watch(self, link: _Link) -> None:
        """(Re)start ``link``'s idle deadline (inline in _Link.connection_made and
        _Link._work, which run per request)."""
        link.active = active = self._clock()
        if self._idle_timer is None:
            self._arm_idle(active)

    def _arm_idle(self, active: float) -> None:
        """Arm the one idle timer for the deadline of a connection active at ``active``."""
        assert self._loop is not None
        self._idle_timer = self._loop.call_at(active + self.idle_timeout, self._expire)

    def _expire(self) -> None:
        """Close the connections whose deadline passed; re-arm for the earliest other."""
        now = self._clock()
        timeout = self.idle_timeout
        due: list[_Link] = []
        earliest: float | None = None
        for link in self._links:
            if link._closing or link._lost:  # going away: no deadline
                continue
            active = link.active
            if active + timeout <= now:
                due.append(link)
            elif earliest is None or active < earliest:
                earliest = active
        self._idle_timer = None
        if earliest is not None:
            self._arm_idle(earliest)
        for link in due:
            link.idle()


class _Link(asyncio.Protocol):
    """One TCP connection: bytes to a server-role :class:`Connection`, its requests to
    replies (:meth:`Emulator._reply_to`), replies to the transport.

    Requests are answered in order, at most :data:`SLICE_RECORDS` per loop turn; the
    replies of one slice go out in one write. Reading is paused while requests are
    held unanswered (more than one slice, a delayed reply, or a client that does not
    read its replies).
    """

    # Slots: every read of a connection's state (a dozen per request) is a slot read,
    # which Python 3.11 specialises; a class default read through an instance is not.
    __slots__ = (
        "_backlog", "_closing", "_counted", "_emu", "_eof", "_finished", "_lost", "_next",
        "_note", "_out", "_peer", "_peername", "_read_paused", "_wait", "_write_paused",
        "active", "conn", "gone", "id", "transport", "unrecorded",
    )  # fmt: skip

    def __init__(self, emulator: Emulator) -> None:
        self._emu = emulator
        self.conn = Connection(_SERVER, emulator.codec, limit=emulator.buffer_limit)
        # Exchanges answered whose replies wait in _out: (raw, reply, routine, status,
        # received_at), recorded as the reply is written (see _flush).
        self.unrecorded: list[tuple[bytes, bytes, str | None, int | None, float]] = []
        self._reset()

    def renew(self) -> None:
        """Make this object, whose connection ended, serve a new one (Emulator._make_spare)."""
        self.conn.reset()
        self._reset()

    def _reset(self) -> None:
        """The state of a new connection (this object made, or renewed)."""
        self.transport: asyncio.Transport | None = None
        self.id = 0
        self.active = 0.0  # the loop's clock at its opening and at each reply (idle deadline)
        self._peername: Any = _UNSET  # as the transport gives it, asked for when first needed
        self._peer: str | None = None  # its text, made when needed
        self.gone = False  # a reply could not be delivered: the rest are not sent
        self._backlog = b""  # read from the socket, not yet given to the connection
        self._out = b""  # replies of the current slice, written at its end
        self._next: asyncio.Handle | None = None  # the next slice, scheduled
        self._wait: asyncio.Task[None] | None = None  # a reply being delayed
        self._eof = False  # the peer closed its side (or the transport is gone)
        self._lost = False  # the transport is gone
        self._closing = False  # this side ends the connection; held requests are dropped
        self._finished = False
        self._counted = False  # counts against max_connections
        self._note: str | None = None  # why it ended (the log's close note)
        self._read_paused = False
        self._write_paused = False

    @property
    def peername(self) -> Any:
        """The client's address as the transport gives it (asked for once; see
        ``Emulator._peer_at_once``)."""
        peername = self._peername
        if peername is _UNSET:
            transport = self.transport
            peername = transport.get_extra_info("peername") if transport is not None else None
            self._peername = peername
        return peername

    def _ask_peer(self) -> None:
        """On uvloop, ask for the peer's address now, while the socket is open: bytes
        were received, and an exchange may now be recorded after the client left.

        (Not as the connection opens: a reply goes out first, the address after it.)
        """
        if self._peername is _UNSET and self._emu._peer_at_once:
            self.peername  # noqa: B018 - asked for and kept

    @property
    def peer(self) -> str:
        """The client, ``host:port``."""
        if self._peer is None:
            self._peer = _peer_text(self.peername)
        return self._peer

    # -- transport callbacks --------------------------------------------------------

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # uvloop's transports have the methods, not the base class: no isinstance.
        self.transport = transport  # type: ignore[assignment]
        emu = self._emu
        self.id = next(emu._conn_ids)
        emu._links.add(self)
        if emu._tracer is not None:
            emu._log("event", self.id, self.peer, "open")
        if emu._closing:
            self._close("emulator stopped")
            return
        if emu._connections >= emu.max_connections:
            emu._refused.event(
                "connection %d from %s refused: %d connections open (the limit)",
                self.id,
                self.peer,
                emu._connections,
            )
            emu._log("event", self.id, self.peer, "error", error="too many connections")
            self._close("closed by the emulator")
            return
        emu._connections += 1
        self._counted = True
        self.active = active = emu._clock()  # emu._watch(self), inline
        if emu._idle_timer is None:
            emu._arm_idle(active)

    def data_received(self, data: bytes) -> None:
        if self._closing:
            return
        if self._backlog:  # a chunk read just before reading paused
            self._backlog += data
            return
        conn = self.conn
        event: Any
        try:
            if len(data) + conn.pending > self._emu.buffer_limit:
                self._ask_peer()
                self._feed(data)
            elif self._wait is None and self._next is None and not self._write_paused:
                # The usual case: it all fits and it is answered now; the first request
                # is framed in ``data`` itself (Connection.receive).
                try:
                    event = conn.receive(data)
                except RequestError as exc:  # answered <echo>,8002; the connection goes on
                    event = exc
                self._work(event)
                if self._peername is _UNSET:  # (a lone request's reply asks for it)
                    self._ask_peer()
                return
            else:
                self._ask_peer()
                conn.receive_data(data)  # answered once the reply delayed is out
        except RemoteProtocolError as exc:
            self._overflow(exc)
            return
        if self._wait is None and self._next is None:
            self._work()

    def eof_received(self) -> bool:
        self._eof = True
        if not self._backlog:  # else it is noted once the backlog is fed
            self.conn.receive_data(b"")
        if not self._closing and self._wait is None and self._next is None:
            if self._backlog or self.conn.pending:
                self._work()  # what is held first
            elif self.gone or self._out or self.unrecorded or self._emu._tracer is not None:
                self._ended_by_client()
            else:  # every request answered, nothing to log (the usual end)
                # _ended_by_client, in short: the transport closes itself (False below).
                self._closing = True
                if self._note is None:
                    self._note = "client closed"
        # Keep the transport while replies to what was received may still go out; once
        # this side closed, False lets the transport finish closing (no second step).
        return not self._closing

    def connection_lost(self, exc: Exception | None) -> None:
        self._lost = self._eof = True
        if self._note is None:  # not ended by this side: the client went away
            self._note = f"reset by the client: {exc}" if exc is not None else "client gone"
        if self._closing:
            self._finish()
            ended = self._emu._ended_links
            # Kept for a next connection (a few: a burst), unless something of it runs on.
            if self._wait is None and not self.unrecorded and len(ended) < _ENDED_LINKS_KEPT:
                ended.append(self)
            return
        # Every complete request received is still executed (without replies).
        self.gone = True
        if self._wait is None and self._next is None:
            self._work()

    def pause_writing(self) -> None:
        # The client does not read its replies: stop executing and reading its requests.
        self._write_paused = True
        self._pause_reading()

    def resume_writing(self) -> None:
        self._write_paused = False
        self._later()

    # -- the work -------------------------------------------------------------------

    def _work(self, first: Any = None) -> None:
        """Answer the requests held, at most one slice; then yield or wait for more.

        ``first``: the event :meth:`Connection.receive` just gave (data_received).
        """
        self._next = None
        conn = self.conn
        answered = 0
        while not self._closing and self._wait is None:
            event: Any = first
            if event is not None:
                first = None
            else:
                if self._write_paused and not self.gone:
                    break  # resume_writing() goes on
                if answered == SLICE_RECORDS:
                    self._later()  # the rest in the next loop turn
                    break
                try:
                    event = conn.next_event()
                except RequestError as exc:  # answered <echo>,8002; the connection goes on
                    event = exc
                except RemoteProtocolError as exc:
                    if not self._eof:  # a tail held over the limit
                        self._overflow(exc)
                        break
                    # The client closed in the middle of a record: it is not executed.
                    self._emu._log("undecoded", self.id, self.peer, "request", exc)
                    self._ended_by_client()
                    break
            if event is NEED_DATA:
                if self._backlog:
                    data, self._backlog = self._backlog, b""
                    try:
                        self._feed(data)
                    except RemoteProtocolError as exc:
                        self._overflow(exc)
                        break
                    continue
                if self._eof and not conn.closed:
                    conn.receive_data(b"")
                    continue
                if self._read_paused:
                    self._resume_reading()
                break
            if isinstance(event, ConnectionClosed):
                self._ended_by_client()
                break
            answered += 1
            try:
                self._answer(event)
            except Exception:
                log.exception("connection %d from %s failed", self.id, self.peer)
                self._failed()
                break
            if not conn.pending:
                # Nothing more held (a lone request, the usual case): the reply goes out
                # now, and the bookkeeping below is done while it travels.
                if self._out or self.unrecorded:
                    self._flush()
                if not (self._eof or self._backlog or self._read_paused):
                    break  # next_event() would say NEED_DATA, with nothing to resume
        if self._out or self.unrecorded:
            self._flush()
        emu = self._emu
        if answered and not self._lost:
            # emu._watch(self), inline (once per slice: every request of a connection
            # per command, or of a persistent one, passes here)
            self.active = active = emu._clock()
            if emu._idle_timer is None:
                emu._arm_idle(active)
        if emu._spare is None:  # the next connection's protocol, made while this travels
            emu._make_spare()

    def _feed(self, data: bytes) -> None:
        """Give the connection what fits under the buffer limit; hold the rest unread."""
        room = self._emu.buffer_limit + 1 - self.conn.pending
        if len(data) > room:
            if room <= 0:  # complete requests fill the buffer: wait for them to go
                self._backlog = data
                self._pause_reading()
                return
            self._backlog = data[room:]
            data = data[:room]
            self._pause_reading()
        self.conn.receive_data(data)

    def _answer(self, event: Request | RequestError) -> None:
        emu = self._emu
        received_at = time.time()
        if emu._plain and isinstance(event, Request) and not (emu.faults.armed or self.gone):
            # The usual case, in short: no log, replay, delay or fault; the client there.
            answered, data = emu._reply_to(self.conn, event, None)
            unrecorded = self.unrecorded
            # Recorded as the reply is written (_flush), not before: the reply first.
            unrecorded.append((event.raw, data, event.routine, answered.status, received_at))
            if self._out or len(unrecorded) > 1 or self.conn.pending:  # more in this slice
                self._out += data
                return
            # A lone request (the usual case of all): _flush, with the write inline
            # (what the client waits for).
            transport = self.transport
            assert transport is not None
            lock = emu._exchanges_lock
            lock.acquire()  # (not `with`, as in _flush)
            try:
                written = not transport.is_closing()
                if written:  # self._write(data), inline: the client is there
                    transport.write(data)
                else:
                    self._write(data)  # the client is gone: noted and logged there
                made = emu._record(self, time.time() if written else None)
            finally:
                lock.release()
            if emu.listeners or log.isEnabledFor(_INFO):
                emu._recorded(self, made)
            return
        routine: str | None
        raw = event.raw
        if isinstance(event, Request):
            request, error, routine = event, None, event.routine
            if emu._tracer is not None:
                emu._log("request", self.id, self.peer, event)
        else:
            request, error, routine = None, event, event.routine
            emu._log("undecoded", self.id, self.peer, "request", event)
            log.info("#%d %s: %r refused: %s", self.id, self.peer, _shown(raw), event.reason)
        fault = None
        if emu.faults.armed:
            fault = emu.faults.match(routine, _part_id(request))
        processed = fault is None or fault.processes
        answered, data = emu._reply_to(self.conn, request, error, processed)
        status = answered.status if processed else None
        reply: Reply | Refusal | None = answered
        if emu.replay is not None and processed:  # a recorded reply replaces the state's
            recorded, status = emu.replay.answer(raw.strip(PADDING), data, status)
            if recorded is not data:  # logged as the bytes sent, not the state's reply
                data, reply = recorded, None
        delay = emu._delays.get(routine) if emu._delays and routine is not None else None
        if delay or fault is not None:
            self._answer_slowly(
                _Answer(request, error, routine, raw, reply, data, status, received_at, fault),
                delay,
            )
            return
        if emu._tracer is None and not self.gone:  # the usual case, in short
            # Recorded as the reply is written (_flush), not before: the reply first.
            self.unrecorded.append((raw, data, routine, status, received_at))
            self._out += data
        else:
            emu._remember(self, raw, data, routine, status, None, received_at)
            self._send(data, reply, routine)

    def _answer_slowly(self, x: _Answer, delay: float | None) -> None:
        """Answer a request a fault or a cell delay applies to."""
        fault = x.fault
        if fault is not None:
            log.info("#%d %s: fault %s on %r", self.id, self.peer, fault.describe(), _shown(x.raw))
        if delay or (fault is not None and fault.kind in ("delay", "split")):
            # Replies so far go out now; the rest of the connection waits for this one.
            self._flush()
            loop = self._emu._loop
            assert loop is not None
            self._wait = loop.create_task(self._answer_late(x, delay or 0.0))
            return
        self._misbehave(x)

    def _misbehave(self, x: _Answer) -> None:
        """Answer as the fault says (every kind but the waiting ones, delay and split)."""
        emu = self._emu
        fault = x.fault
        kind = fault.kind if fault is not None else None
        if kind is None or kind == "delay":  # after its wait, the real reply
            emu._remember(self, x.raw, x.data, x.routine, x.status, fault, x.received_at)
            self._send(x.data, x.reply, x.routine)
            return
        assert fault is not None
        if kind in ("no_reply", "close"):
            emu._remember(self, x.raw, None, x.routine, x.status, fault, x.received_at)
            if kind == "close":
                self._close("closed by the emulator")
            return  # no_reply: the connection stays open, silent
        mangled, fault_status = emu._mangle(fault, x.request, x.error, x.data)
        status = fault_status if fault_status is not None else x.status
        emu._remember(self, x.raw, mangled, x.routine, status, fault, x.received_at)
        self._send(mangled, None, x.routine, ends=kind == "partial")
        if kind == "partial":
            self._close("closed by the emulator")

    async def _answer_late(self, x: _Answer, delay: float) -> None:
        """Answer one request after the cell's delay and a delay or split fault."""
        fault = x.fault
        try:
            if delay:
                await asyncio.sleep(delay)
            if fault is not None and fault.kind == "delay":
                await asyncio.sleep(fault.seconds)
            if fault is not None and fault.kind == "split":
                self._emu._remember(self, x.raw, x.data, x.routine, x.status, fault, x.received_at)
                self._send(b"", x.reply, x.routine, log_only=x.data)
                for start in range(0, len(x.data), fault.chunk):
                    if start:
                        await asyncio.sleep(fault.pause)
                    if not self._write(x.data[start : start + fault.chunk]):
                        break
            else:
                self._misbehave(x)
            self._flush()
        except asyncio.CancelledError:
            return  # stopped
        except Exception:
            log.exception("connection %d from %s failed", self.id, self.peer)
            self._failed()
            return
        finally:
            self._wait = None
        if not self._closing:
            self._work()

    def _send(
        self,
        data: bytes,
        reply: Reply | Refusal | None,
        routine: str | None,
        *,
        ends: bool = False,
        log_only: bytes = b"",
    ) -> None:
        """Log a reply (before it is sent) and queue its bytes for the slice's write."""
        if self.gone:
            return
        emu = self._emu
        if emu._tracer is not None:
            if isinstance(reply, Reply):
                emu._log("reply", self.id, self.peer, reply)
            else:
                emu._log_reply_bytes(self, routine, log_only or data, ends)
        self._out += data

    def _flush(self) -> None:
        """Write the replies queued, then record their exchanges.

        The exchanges lock is held from before the write until they are recorded: a
        thread that reads :attr:`Emulator.exchanges` once its client holds a reply
        finds that reply's exchange, as when it was recorded before the write.
        """
        unrecorded = self.unrecorded
        if not unrecorded:
            if self._out:
                data, self._out = self._out, b""
                self._write(data)
            return
        emu = self._emu
        lock = emu._exchanges_lock
        lock.acquire()  # not `with`: half the cost on Python 3.11, and this runs per reply
        try:
            written = False  # (replies dropped, the client gone: recorded as not sent)
            if self._out:
                data, self._out = self._out, b""
                written = self._write(data)
            made = emu._record(self, time.time() if written else None)
        finally:
            lock.release()
        if emu.listeners or log.isEnabledFor(_INFO):
            emu._recorded(self, made)

    def _write(self, data: bytes) -> bool:
        """Hand ``data`` to the transport; False (the connection marked gone) if the
        client is gone."""
        if self.gone:
            return False
        transport = self.transport
        assert transport is not None
        if transport.is_closing():  # the client reset or closed: nobody to answer
            self.gone = True
            log.info("connection %d from %s: client gone; reply dropped", self.id, self.peer)
            return False
        transport.write(data)
        return True

    # -- flow -----------------------------------------------------------------------

    def _later(self) -> None:
        """Go on in the next loop turn (other connections get theirs first)."""
        if self._next is None and self._wait is None and not self._finished:
            self._pause_reading()
            loop = self._emu._loop
            assert loop is not None
            self._next = loop.call_soon(self._work)

    def _pause_reading(self) -> None:
        if not (self._read_paused or self._lost or self._closing):
            self._read_paused = True
            assert self.transport is not None
            self.transport.pause_reading()

    def _resume_reading(self) -> None:
        if self._read_paused and not (
            self._lost or self._eof or self._write_paused or self._closing
        ):
            self._read_paused = False
            assert self.transport is not None
            self.transport.resume_reading()

    # -- the end --------------------------------------------------------------------

    def idle(self) -> None:
        """The idle deadline passed (called by the emulator's one idle timer)."""
        if self._closing or self._lost:
            return
        if self._write_paused:  # replies unread for idle_timeout: give the client up
            log.info("connection %d from %s: reply not taken; closed", self.id, self.peer)
            self._note = "reply not taken"
            self.gone = True
            self._out = b""
            self._flush()  # the exchanges answered are still recorded
            assert self.transport is not None
            # Abort (no more waiting on this peer); the requests held are still executed.
            self.transport.abort()
            return
        if self._wait is not None or self._next is not None:
            self._emu._watch(self)  # busy answering (a delay): not idle
            return
        log.info(
            "connection %d from %s: no complete request for %.1f s: closed",
            self.id,
            self.peer,
            self._emu.idle_timeout,
        )
        self._emu._log("event", self.id, self.peer, "error", error="idle timeout")
        self._close("idle timeout")

    def _overflow(self, exc: RemoteProtocolError) -> None:
        self._emu._oversize.event("connection %d from %s closed: %s", self.id, self.peer, exc)
        emu = self._emu
        emu._log("undecoded", self.id, self.peer, "request", exc)
        emu._log("event", self.id, self.peer, "error", error=str(exc))
        self._close("request over the buffer limit")

    def _ended_by_client(self) -> None:
        """Every request the client sent was answered and it closed its side (or left)."""
        if self._lost:
            self._finish()
            return
        if self.gone:
            self._close("reply not taken")
            return
        if self._emu._tracer is not None:
            self._emu._log("event", self.id, self.peer, "eof", note="client closed its side")
        self._close("client closed")

    def _failed(self) -> None:
        # A bug must cost one connection, never the server.
        self._emu._log("event", self.id, self.peer, "error", error="internal error")
        self._close("closed by the emulator")

    def _close(self, note: str) -> None:
        """End the connection from this side: replies queued go out, then FIN."""
        if self._closing:
            return
        self._closing = True
        if self._note is None:
            self._note = note
        if self._next is not None:
            self._next.cancel()
            self._next = None
        if self._wait is not None and self._wait is not asyncio.current_task():
            self._wait.cancel()
        if self._out or self.unrecorded:
            self._flush()
        if self._lost:
            self._finish()
        else:
            assert self.transport is not None
            self.transport.close()

    def stop(self, abort: bool) -> None:
        """The emulator stops: close (``abort``: reset) whatever is still open."""
        self._close("emulator stopped")
        if abort and not self._lost and self.transport is not None:
            self.transport.abort()

    def _finish(self) -> None:
        if self._finished:
            return
        self._finished = True
        if self.unrecorded:  # (not expected: every path out flushes)
            self._flush()
        emu = self._emu
        emu._links.discard(self)
        if self._counted:
            emu._connections -= 1
        if self._next is not None:
            self._next.cancel()
            self._next = None
        if emu._tracer is not None:
            emu._log("event", self.id, self.peer, "close", note=self._note)


@attrs.define
class _Answer:
    """A request on its way to an answer a fault or a delay applies to."""

    request: Request | None
    error: RequestError | None
    routine: str | None
    raw: bytes
    reply: Reply | Refusal | None  # None: replayed bytes, logged as sent
    data: bytes  # the reply's bytes (the dry reply's, for a fault that does not process)
    status: int | None
    received_at: float
    fault: Fault | None


def _shown(raw: bytes) -> bytes:
    """A request as a log line quotes it."""
    return raw.strip(PADDING)[:80]


def _part_id(request: Request | None) -> int | None:
    if request is None:
        return None
    param = PART_ID_PARAM.get(request.routine)
    return int(request.args[param]) if param is not None else None
