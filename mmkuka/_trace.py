"""One JSON Lines trace format for client traces, proxy logs and emulator logs.

Each line is one *record* (one request or reply line as framed on the wire, or a
connection event) as a JSON object::

    {"ts": "2026-12-12T07:30:00.123456+00:00", "source": "client", "conn": 3,
     "peer": "127.0.0.1:4000", "dir": "request", "raw": "802,1,1\\r\\n",
     "record": "802,1,1", "decoded": {...} | null, "error": null}

* ``ts``: wall-clock time, ISO 8601 UTC, microseconds.
* ``source``: ``client``, ``proxy`` or ``emulator``.
* ``conn``: connection id, unique within the writing process.
* ``peer``: the other end, ``host:port`` (for the proxy: the robot's address).
* ``dir``: ``request`` (robot -> server), ``reply`` (server -> robot), or an event:
  ``open``, ``eof`` (one side finished sending: a half-close), ``close``, ``error``.
* ``raw``: the record's bytes exactly as seen, terminator included, decoded as
  Latin-1 (so any byte survives the JSON round trip: ``raw.encode("latin-1")``).
  Concatenating the ``raw`` of one connection and direction gives back the byte
  stream (blank padding between records, such as the LF of a CR LF split across two
  segments when CR alone is an end string, leads the next record's ``raw``).
* ``record``: the record without terminator and padding (empty for events).
* ``decoded``: what the wire profile makes of it, or null; ``error``: why it could
  not be decoded (or what went wrong, for ``error`` events), or null. A record the
  profile cannot decode is marked this way. ``decoded`` of a request is
  ``{"routine", "code", "args"}`` (``args``: the fields on the wire, by name); of a
  reply ``{"routine", "code", "status", "ok", "description", "outputs"}`` (``outputs``
  empty on an error status). A reply is decoded as the answer to the oldest
  unanswered request on its connection (it must echo that command), or by its own
  code when there is none.
* ``note`` (optional, events only): human-readable detail, e.g. who closed.
* ``partial`` (optional, ``true`` only): the record never got its end string (the
  connection closed mid-record, or more than BUFFSIZE bytes came without one); ``raw``
  holds the bytes seen and ``error`` says why.

Writers flush after every line, so a crash or ``kill -9`` leaves at most the line
being written incomplete. :class:`WireTracer` turns raw chunks into records (framing
each connection's two directions with a pair of :class:`~mmkuka.protocol.Connection`
objects); :class:`ClientTracer` records a client's connection events as they happen
(``Client(trace=...)``).
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import threading
from collections.abc import Callable, Hashable, Iterator, Mapping, Sequence
from typing import IO, Any, Generic, TypeVar

import attrs

from mmkuka._errors import MmkukaError, RemoteProtocolError, RequestError, TraceFormatError
from mmkuka._status import describe
from mmkuka.protocol._framing import DEFAULT_EOS, PADDING
from mmkuka.protocol.codec import Reply, Request, WireCodec
from mmkuka.protocol.connection import Connection, Role
from mmkuka.protocol.profile import WireProfile, load_profile

__all__ = [
    "EVENTS",
    "MAX_TRACE_LINE",
    "RECORD_DIRECTIONS",
    "ClientTracer",
    "RecordEnds",
    "SettledRecord",
    "TraceFormatError",
    "TraceProblem",
    "TraceWriter",
    "WireTracer",
    "client_tracer",
    "decode_record",
    "format_record",
    "gist",
    "iter_trace",
    "make_record",
    "name_terminator",
    "now",
    "read_trace",
    "scan_trace",
    "show_bytes",
]

log = logging.getLogger("mmkuka.trace")

RECORD_DIRECTIONS: tuple[str, ...] = ("request", "reply")
"""``dir`` values of records that carry a wire line."""
EVENTS: tuple[str, ...] = ("open", "eof", "close", "error")
"""``dir`` values of connection events."""

RecordSink = Callable[[dict[str, Any]], None]


def now(seconds: float | None = None) -> str:
    """A time in the trace format's ``ts`` form (ISO 8601 UTC, microseconds).

    Args:
        seconds: a :func:`time.time` value; default now.
    """
    if seconds is None:
        return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")
    moment = _dt.datetime.fromtimestamp(seconds, _dt.timezone.utc)
    return moment.isoformat(timespec="microseconds")


def make_record(
    *,
    source: str,
    conn: int,
    peer: str,
    direction: str,
    raw: bytes = b"",
    record: bytes | None = None,
    decoded: Mapping[str, Any] | None = None,
    error: str | None = None,
    ts: str | None = None,
    note: str | None = None,
    partial: bool = False,
) -> dict[str, Any]:
    """Build one trace record (a dict ready for :meth:`TraceWriter.write`).

    ``note`` and ``partial`` are added as keys only when given (they are optional in
    the format).
    """
    out: dict[str, Any] = {
        "ts": ts or now(),
        "source": source,
        "conn": conn,
        "peer": peer,
        "dir": direction,
        "raw": raw.decode("latin-1"),
        "record": (record if record is not None else raw.strip(PADDING)).decode("latin-1"),
        "decoded": dict(decoded) if decoded is not None else None,
        "error": error,
    }
    if note is not None:
        out["note"] = note
    if partial:
        out["partial"] = True
    return out


class TraceWriter:
    """Appends trace records to a JSON Lines file; thread-safe, flushed per line.

    Args:
        path: the file (appended to; created if missing), or an open text stream.
    """

    def __init__(self, path: str | os.PathLike[str] | IO[str]) -> None:
        self._owned = not hasattr(path, "write")
        if self._owned:
            self._stream: IO[str] = open(os.fspath(path), "a", encoding="utf-8")  # type: ignore[arg-type]  # noqa: SIM115
        else:
            self._stream = path  # type: ignore[assignment]
        self.path = getattr(self._stream, "name", "<stream>")
        self._lock = threading.Lock()

    def write(self, record: Mapping[str, Any]) -> None:
        """Write one record as one line and flush."""
        line = json.dumps(record, separators=(",", ":"), ensure_ascii=True) + "\n"
        with self._lock:
            if self._stream.closed:
                return
            self._stream.write(line)
            self._stream.flush()

    def close(self) -> None:
        """Close the file if this writer opened it; idempotent."""
        with self._lock:
            if self._owned and not self._stream.closed:
                self._stream.close()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_trace(path: str | os.PathLike[str]) -> Iterator[dict[str, Any]]:
    """Yield the records of a trace file; a truncated last line is skipped.

    The records of :func:`iter_trace`, without the line numbers (and checked the same
    way).

    Raises:
        TraceFormatError: a line is not a trace record, or is over the length limit.
        OSError: the file cannot be read.
    """
    for _, record in iter_trace(path):
        yield record


_NULL = type(None)
# key -> (the Python types its JSON value may take, how a message names them)
_FIELD_TYPES: dict[str, tuple[tuple[type, ...], str]] = {
    "ts": ((str,), "a string"),
    "source": ((str,), "a string"),
    "conn": ((int,), "an integer"),
    "peer": ((str,), "a string"),
    "dir": ((str,), "a string"),
    "raw": ((str,), "a string"),
    "record": ((str, _NULL), "a string or null"),
    "decoded": ((dict, _NULL), "an object or null"),
    "error": ((str, _NULL), "a string or null"),
    "note": ((str, _NULL), "a string or null"),
    "partial": ((bool,), "true or false"),
}
_LATIN1_FIELDS = ("raw", "record")
_DIRECTIONS = frozenset(RECORD_DIRECTIONS + EVENTS)


def _json_kind(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    return "an object"


def _check_record(record: object) -> str | None:
    """Why a parsed line is not a trace record, or ``None`` if it is one."""
    if not isinstance(record, dict):
        return f"not a trace record ({_json_kind(record)}, not an object)"
    if "dir" not in record:
        return "not a trace record (no 'dir' key)"
    for key, (types, what) in _FIELD_TYPES.items():
        if key not in record:
            continue
        value = record[key]
        # JSON true/false load as bool, a subclass of int: not a connection id.
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            return f"{key!r} must be {what}, not {_json_kind(value)}"
    if record["dir"] not in _DIRECTIONS:
        shown = record["dir"][:40]
        return f"'dir' {shown!r} is none of {', '.join(sorted(_DIRECTIONS))}"
    for key in _LATIN1_FIELDS:
        value = record.get(key)
        if isinstance(value, str) and not value.isascii() and max(map(ord, value)) > 0xFF:
            return f"{key!r} holds a character over U+00FF (it is Latin-1 decoded bytes)"
    return None


MAX_TRACE_LINE = 1 << 20
"""Longest trace line :func:`iter_trace` reads, in bytes (1 MiB).

Far above what a writer produces: a record of 65534 bytes (the robot's largest
BUFFSIZE) written with every byte escaped takes under 800 KiB. A longer line is
refused as a format error after reading ``max_line + 1`` bytes of it, never more.
"""


def iter_trace(
    path: str | os.PathLike[str], *, max_line: int = MAX_TRACE_LINE
) -> Iterator[tuple[int, dict[str, Any]]]:
    """Yield ``(line number, record)`` of a trace file, checking each line's shape.

    Each line must be a JSON object with a ``dir`` key naming a record direction or an
    event; every key of the format that is present must have its type (``conn`` an
    integer; ``ts``, ``source``, ``peer``, ``raw`` strings; ``record``, ``error`` and
    ``note`` strings or null; ``decoded`` an object or null; ``partial`` a boolean),
    and ``raw``/``record`` only characters up to U+00FF. Unknown keys are allowed.
    Bytes that are not UTF-8 are read as U+FFFD. Blank lines are skipped, and so is a
    truncated last line (no newline: a crash mid-write), as in :func:`read_trace`.
    :func:`scan_trace` reads the same way but goes on past a bad line.

    Args:
        path: the trace file.
        max_line: longest line accepted, in bytes, its newline not counted (see
            :data:`MAX_TRACE_LINE`).

    Raises:
        TraceFormatError: a line is not JSON, not a trace record, or longer than
            ``max_line`` bytes; the message starts with ``FILE:LINE:``.
        OSError: the file cannot be read.
    """
    for number, item in scan_trace(path, max_line=max_line):
        if isinstance(item, TraceProblem):
            if item.truncated:
                return  # cut off by a crash mid-write
            raise TraceFormatError(str(item))
        yield number, item


@attrs.frozen
class TraceProblem:
    """A line of a trace file that is not a trace record (see :func:`scan_trace`).

    Attributes:
        path: the file.
        line: the line number (from 1).
        reason: why it is not a record.
        truncated: it is the last line and has no newline: what a crash mid-write
            leaves (readers skip it).
    """

    path: str
    line: int
    reason: str
    truncated: bool = False

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.reason}"


def scan_trace(
    path: str | os.PathLike[str], *, max_line: int = MAX_TRACE_LINE
) -> Iterator[tuple[int, dict[str, Any] | TraceProblem]]:
    """Yield ``(line number, record or problem)`` for every non-blank line of a trace.

    Reads as :func:`iter_trace` does (streamed, at most ``max_line + 1`` bytes of a
    line held at once), but a line that is not a trace record yields a
    :class:`TraceProblem` and reading goes on with the next line. A truncated last
    line yields a problem with ``truncated=True``.

    Raises:
        OSError: the file cannot be read.
    """
    if max_line < 1:
        raise ValueError(f"max_line={max_line!r} must be >= 1")
    name = os.fspath(path)
    with open(name, "rb") as stream:
        number = 0
        while True:
            data = stream.readline(max_line + 1)
            if not data:
                return
            number += 1
            if not data.endswith(b"\n"):
                if len(data) <= max_line:
                    cut = f"last line cut off ({len(data)} bytes, no newline: a crash mid-write?)"
                    yield number, TraceProblem(name, number, cut, truncated=True)
                    return
                yield (
                    number,
                    TraceProblem(
                        name, number, f"line longer than {max_line} bytes; not a trace record"
                    ),
                )
                while data and not data.endswith(b"\n"):  # skip the rest, a chunk at a time
                    data = stream.readline(max_line + 1)
                continue
            line = data.decode("utf-8", errors="replace")
            if not line.strip():
                continue
            yield number, _parse_line(name, number, line)


def _parse_line(name: str, number: int, line: str) -> dict[str, Any] | TraceProblem:
    try:
        record = json.loads(line)
    except RecursionError:
        return TraceProblem(name, number, "not a JSON trace record: nested too deeply")
    except ValueError as exc:  # JSONDecodeError, or an integer of 5000 digits
        return TraceProblem(name, number, f"not a JSON trace record: {exc}")
    problem = _check_record(record)
    if problem is not None:
        return TraceProblem(name, number, problem)
    return record  # type: ignore[no-any-return]  # _check_record: a dict


# -- decoding -------------------------------------------------------------------------


def decode_record(
    codec: WireCodec, direction: str, record: bytes, routine: str | None = None
) -> tuple[dict[str, Any] | None, str | None, str | None]:
    """Decode one framed record with the profile, never raising.

    Args:
        codec: the codec of the profile to decode with.
        direction: ``"request"`` or ``"reply"``.
        record: the record, terminator and padding removed.
        routine: for a reply, the routine of the request it answers (the reply must
            then echo that command); ``None`` looks the routine up by the code.

    Returns:
        ``(decoded, error, routine)``: the ``decoded`` dict of the trace format or
        ``None``; why it does not decode or ``None``; and for a request the routine
        its code names even when the rest does not decode (to match the reply).
    """
    if direction == "request":
        try:
            request = codec.decode_request(record)
        except RequestError as exc:
            return None, exc.reason, exc.routine
        names = codec.profile[request.routine].request
        args = {name: request.args[name] for name in names}
        decoded = {"routine": request.routine, "code": request.code, "args": args}
        return decoded, None, request.routine
    try:
        reply = codec.decode_reply(record, routine)
    except MmkukaError as exc:  # ProtocolError, or an unknown routine asked for
        return None, str(exc), None
    decoded = {
        "routine": reply.routine,
        "code": reply.code,
        "status": reply.status,
        "ok": reply.ok,
        "description": describe(reply.status),
        "outputs": dict(reply.outputs) if reply.ok else {},
    }
    return decoded, None, reply.routine


# -- record ends, as read back from a trace -------------------------------------------

_T = TypeVar("_T")
_EOL = b"\r\n"


@attrs.frozen
class SettledRecord(Generic[_T]):
    """A trace record's own bytes, known once the next record of its stream is read.

    Attributes:
        item: what the caller attached to the record.
        data: the record's bytes: its ``raw`` without an LF that completed the previous
            record's CR, plus the LF that completed its own CR, if the next ``raw``
            starts with one (a CR LF split across two segments, CR alone an end string).
        terminator: the CR/LF bytes ``data`` ends with (empty: the writer kept none).
        last: nothing followed on its stream (its connection closed, or the trace
            ended), so a final CR may be the first half of a CR LF never seen.
    """

    item: _T
    data: bytes
    terminator: bytes
    last: bool


class RecordEnds(Generic[_T]):
    """Settles the bytes of each record of a trace, one stream (connection and direction) at a time.

    Sans-IO: :meth:`add` each request or reply record with its stream key (e.g.
    ``(source, peer, conn, dir)``); it returns the records it could settle: the
    previous one of that stream, whose end may continue in the new ``raw``. Call
    :meth:`end` when a stream's connection closes and :meth:`finish` at the end.

    Args:
        max_open: most streams held unsettled; beyond that the oldest is settled as
            ``last`` (memory stays bounded on a trace that never closes a connection).
    """

    def __init__(self, max_open: int = 65536) -> None:
        self.max_open = max_open
        self._open: dict[Hashable, tuple[_T, bytes]] = {}

    def add(self, stream: Hashable, raw: bytes, item: _T) -> list[SettledRecord[_T]]:
        """Add the next record of ``stream``; returns what is settled by it."""
        out: list[SettledRecord[_T]] = []
        previous = self._open.pop(stream, None)
        if previous is not None:
            before, data = previous
            if data.endswith(b"\r") and raw.startswith(b"\n"):
                data += b"\n"
                raw = raw[1:]
            out.append(self._settled(before, data, last=False))
        elif len(self._open) >= self.max_open:
            oldest = next(iter(self._open))
            out.append(self._settled(*self._open.pop(oldest), last=True))
        self._open[stream] = (item, raw)
        return out

    def end(self, *streams: Hashable) -> list[SettledRecord[_T]]:
        """The given streams ended (their connection closed); settle their last records."""
        out: list[SettledRecord[_T]] = []
        for stream in streams:
            held = self._open.pop(stream, None)
            if held is not None:
                out.append(self._settled(*held, last=True))
        return out

    def finish(self) -> list[SettledRecord[_T]]:
        """The trace ended: settle every record still held."""
        return self.end(*list(self._open))

    @staticmethod
    def _settled(item: _T, data: bytes, *, last: bool) -> SettledRecord[_T]:
        return SettledRecord(item, data, data[len(data.rstrip(_EOL)) :], last)


# -- records from connection events -------------------------------------------------


def _request_decoded(codec: WireCodec, request: Request) -> dict[str, Any]:
    names = codec.profile[request.routine].request
    return {
        "routine": request.routine,
        "code": request.code,
        "args": {name: request.args[name] for name in names},
    }


def _reply_decoded(reply: Reply) -> dict[str, Any]:
    return {
        "routine": reply.routine,
        "code": reply.code,
        "status": reply.status,
        "ok": reply.ok,
        "description": describe(reply.status),
        "outputs": dict(reply.outputs) if reply.ok else {},
    }


class _Observed:
    """One observed connection: the two protocol objects that decode its directions.

    The robot's bytes are read by a server-role :class:`Connection` (it yields the
    requests); the server's bytes by a robot-role one in relay mode, told of each
    request, so that a reply is decoded as the answer to the oldest unanswered one.
    """

    __slots__ = ("peer", "replies", "requests")

    def __init__(self, peer: str, codec: WireCodec, eos: Sequence[bytes], limit: int) -> None:
        self.peer = peer
        self.requests = Connection(Role.SERVER, codec, eos=eos, limit=limit)
        self.replies = Connection(Role.ROBOT, codec, eos=eos, limit=limit, relay=True)


class WireTracer:
    """Writes trace records from connection events, or from raw chunks it decodes.

    Sans-IO. The client hands it the events of its own connections (as a
    :class:`~mmkuka._transport.ConnectionListener`: :class:`ClientTracer`); the proxy
    feeds it the bytes it relays (:meth:`feed`), which it frames and decodes with one
    pair of :class:`~mmkuka.protocol.Connection` objects per connection. Thread-safe
    (one lock; a line is cheap next to a network round trip).

    Args:
        writer: where records go (a :class:`TraceWriter`), or ``None``.
        source: the ``source`` of every record: ``client``, ``proxy`` or ``emulator``.
        profile: the wire profile to decode with (path, object or ``None``: default).
        eos: end-string alternatives used to frame both directions (default
            CR LF | CR | LF, which frames what any profile sends).
        limit: most bytes held without a record end before an ``error`` record.
        on_record: also called with every record (e.g. the proxy's terminal output);
            an exception there is logged, never raised to the caller.
    """

    def __init__(
        self,
        writer: TraceWriter | None,
        *,
        source: str,
        profile: WireProfile | str | os.PathLike[str] | None = None,
        eos: Sequence[bytes] = DEFAULT_EOS,
        limit: int = 65534,
        on_record: RecordSink | None = None,
    ) -> None:
        self.writer = writer
        self.source = source
        self.profile = load_profile(profile)
        self.codec = WireCodec(self.profile)
        self.eos = tuple(eos)
        self.limit = limit
        self.on_record = on_record
        self._conns: dict[int, _Observed] = {}
        self._lock = threading.Lock()

    def _emit(self, record: dict[str, Any]) -> dict[str, Any]:
        if self.writer is not None:
            self.writer.write(record)
        if self.on_record is not None:
            try:
                self.on_record(record)
            except Exception:  # a display problem must not stop the trace
                log.exception("trace record callback failed")
        return record

    def _make(self, conn: int, peer: str, direction: str, **fields: Any) -> dict[str, Any]:
        return make_record(source=self.source, conn=conn, peer=peer, direction=direction,
                           **fields)  # fmt: skip

    # -- events ---------------------------------------------------------------------

    def event(
        self, conn: int, peer: str, kind: str, *, note: str | None = None, error: str | None = None
    ) -> dict[str, Any]:
        """Record a connection event (``open``, ``eof``, ``close`` or ``error``)."""
        with self._lock:
            return self._emit(self._make(conn, peer, kind, error=error, note=note))

    def request(
        self, conn: int, peer: str, request: Request, *, ts: str | None = None
    ) -> dict[str, Any]:
        """Record a request as sent or received (its ``raw`` bytes)."""
        decoded = _request_decoded(self.codec, request)
        with self._lock:
            return self._emit(
                self._make(conn, peer, "request", raw=request.raw, decoded=decoded, ts=ts)
            )

    def reply(self, conn: int, peer: str, reply: Reply, *, ts: str | None = None) -> dict[str, Any]:
        """Record a reply as received or sent (its ``raw`` bytes)."""
        with self._lock:
            return self._emit(
                self._make(conn, peer, "reply", raw=reply.raw, decoded=_reply_decoded(reply), ts=ts)
            )

    def undecoded(
        self,
        conn: int,
        peer: str,
        direction: str,
        error: RemoteProtocolError,
        *,
        ts: str | None = None,
    ) -> dict[str, Any]:
        """Record bytes that broke the protocol: a record that does not decode, or a
        partial one (cut off, or over the BUFFSIZE limit)."""
        with self._lock:
            return self._emit(self._bad(conn, peer, direction, error, ts))

    def _bad(
        self, conn: int, peer: str, direction: str, error: RemoteProtocolError, ts: str | None
    ) -> dict[str, Any]:
        reason = error.reason if isinstance(error, RequestError) else str(error)
        return self._make(conn, peer, direction, raw=error.raw, error=reason,
                          partial=error.partial, ts=ts)  # fmt: skip

    # -- raw chunks (the proxy) -------------------------------------------------------

    def open(self, conn: int, peer: str, *, note: str | None = None) -> dict[str, Any]:
        """A connection opened: start its decoding state and record ``open``."""
        with self._lock:
            self._conns[conn] = _Observed(peer, self.codec, self.eos, self.limit)
        return self.event(conn, peer, "open", note=note)

    def feed(
        self, conn: int, peer: str, direction: str, data: bytes, *, ts: str | None = None
    ) -> list[dict[str, Any]]:
        """Add a chunk seen in ``direction`` (``request``/``reply``); ``b""`` is its EOF.

        Args:
            conn, peer: the connection.
            direction: ``"request"`` or ``"reply"``.
            data: the bytes as received.
            ts: when they were received (default: now).

        Returns:
            The records completed by this chunk (already written).
        """
        if direction not in RECORD_DIRECTIONS:
            raise ValueError(f"direction {direction!r} must be one of {RECORD_DIRECTIONS}")
        with self._lock:
            observed = self._conns.get(conn)
            if observed is None:
                observed = self._conns[conn] = _Observed(peer, self.codec, self.eos, self.limit)
            side = observed.requests if direction == "request" else observed.replies
            if side.closed:
                return []  # data after EOF cannot happen on TCP; ignore rather than crash
            out: list[dict[str, Any]] = []
            try:
                side.receive_data(data)
            except RemoteProtocolError as exc:  # over BUFFSIZE: report, the bytes still flow
                out.append(self._emit(self._bad(conn, peer, direction, exc, ts)))
            self._drain(conn, observed, direction, out, ts)
            return out

    def _drain(
        self,
        conn: int,
        observed: _Observed,
        direction: str,
        out: list[dict[str, Any]],
        ts: str | None,
    ) -> None:
        side = observed.requests if direction == "request" else observed.replies
        peer = observed.peer
        while True:
            try:
                event = side.next_event()
            except RequestError as exc:
                observed.replies.expect(exc.routine)
                out.append(self._emit(self._bad(conn, peer, direction, exc, ts)))
                continue
            except RemoteProtocolError as exc:
                out.append(self._emit(self._bad(conn, peer, direction, exc, ts)))
                if exc.partial:
                    return  # the connection said all it had (cut off or over the limit)
                continue
            if isinstance(event, Request):
                observed.replies.expect(event.routine)
                decoded = _request_decoded(self.codec, event)
            elif isinstance(event, Reply):
                decoded = _reply_decoded(event)
            else:  # NEED_DATA or ConnectionClosed
                return
            out.append(self._emit(self._make(conn, peer, direction, raw=event.raw,
                                             decoded=decoded, ts=ts)))  # fmt: skip

    def close(self, conn: int, peer: str, *, note: str | None = None) -> list[dict[str, Any]]:
        """The connection closed: report unterminated leftovers, then record ``close``."""
        out: list[dict[str, Any]] = []
        with self._lock:
            observed = self._conns.pop(conn, None)
            if observed is not None:
                for direction in RECORD_DIRECTIONS:
                    side = observed.requests if direction == "request" else observed.replies
                    if not side.closed:
                        side.receive_data(b"")
                        self._drain(conn, observed, direction, out, None)
        out.append(self.event(conn, peer, "close", note=note))
        return out


class ClientTracer(WireTracer):
    """The trace writer of ``Client(trace=...)``: records its connections' events.

    A :class:`~mmkuka._transport.ConnectionListener`: the transport hands it each
    request as sent and each reply as decoded by the connection, so nothing is framed
    or decoded twice.
    """

    def __init__(
        self,
        writer: TraceWriter | None,
        *,
        profile: WireProfile | str | os.PathLike[str] | None = None,
        eos: Sequence[bytes] = DEFAULT_EOS,
        limit: int = 65534,
        on_record: RecordSink | None = None,
        source: str = "client",
    ) -> None:
        super().__init__(
            writer, source=source, profile=profile, eos=eos, limit=limit, on_record=on_record
        )

    owns_writer: bool = False
    """True when :func:`client_tracer` opened the writer (then :meth:`finish` closes it)."""

    def finish(self) -> None:
        """Close the writer if this tracer opened it; idempotent."""
        if self.owns_writer and self.writer is not None:
            self.writer.close()

    def __call__(
        self, kind: str, conn_id: int, peer: str, event: Request | Reply | Exception | None
    ) -> None:
        """Record one connection event (the ``ConnectionListener`` signature)."""
        if kind == "request" and isinstance(event, Request):
            if event.routine in self.profile.commands:
                self.request(conn_id, peer, event)
            else:  # a raw line from ``mmkuka send``: decoded as a server would
                decoded, error, _ = decode_record(self.codec, "request", event.raw.strip(PADDING))
                with self._lock:
                    self._emit(self._make(conn_id, peer, "request", raw=event.raw,
                                          decoded=decoded, error=error))  # fmt: skip
        elif kind == "reply" and isinstance(event, Reply):
            self.reply(conn_id, peer, event)
        elif kind == "error" and isinstance(event, RemoteProtocolError):
            if event.raw:
                self.undecoded(conn_id, peer, "reply", event)
        elif kind in ("open", "close"):
            self.event(conn_id, peer, kind)
        # "eof" is implied by what follows (a partial record or the close).


def client_tracer(
    trace: str | os.PathLike[str] | TraceWriter,
    *,
    profile: WireProfile | str | os.PathLike[str] | None = None,
) -> ClientTracer:
    """The tracer behind ``Client(trace=...)``: opens a path, or uses a given writer.

    A writer passed in stays its owner's to close; a path is opened (appended to)
    here and closed by :meth:`ClientTracer.finish`.

    Raises:
        OSError: the trace file cannot be opened.
    """
    if isinstance(trace, TraceWriter):
        return ClientTracer(trace, profile=profile)
    tracer = ClientTracer(TraceWriter(trace), profile=profile)
    tracer.owns_writer = True
    return tracer


# -- display ----------------------------------------------------------------------------

_ARROWS = {"request": "robot>server", "reply": "server>robot"}


def show_bytes(data: bytes) -> str:
    """Printable form of wire bytes: CR, LF, tab, NUL and non-ASCII escaped."""
    out = []
    for byte in data:
        if byte == 13:
            out.append("\\r")
        elif byte == 10:
            out.append("\\n")
        elif byte == 9:
            out.append("\\t")
        elif byte == 92:
            out.append("\\\\")
        elif 32 <= byte < 127:
            out.append(chr(byte))
        else:
            out.append(f"\\x{byte:02x}")
    return "".join(out)


def name_terminator(data: bytes) -> str:
    """Terminator bytes by name: ``"CR LF"``, ``"CR"``, ``"LF"`` (others in hex)."""
    names = {13: "CR", 10: "LF"}
    return " ".join(names.get(b, f"0x{b:02x}") for b in data) or "nothing"


def _clock(ts: object) -> str:
    try:
        moment = _dt.datetime.fromisoformat(str(ts)).astimezone()
    except ValueError:
        return str(ts)
    return moment.strftime("%H:%M:%S.") + f"{moment.microsecond // 1000:03d}"


def _values(values: Mapping[str, Any]) -> str:
    return " ".join(f"{name}={value}" for name, value in values.items())


def gist(decoded: Mapping[str, Any]) -> str:
    """A one-line reading of a ``decoded`` dict of the trace format."""
    routine = decoded.get("routine", "?")
    if "status" in decoded:
        verdict = "OK" if decoded.get("ok") else "ERROR"
        text = f"{routine} status {decoded['status']} {verdict} ({decoded.get('description')})"
        outputs = decoded.get("outputs") or {}
        return f"{text} {_values(outputs)}" if outputs else text
    args = decoded.get("args") or {}
    return f"{routine} {_values(args)}" if args else str(routine)


def format_record(record: Mapping[str, Any]) -> str:
    """One readable terminal line for a trace record.

    Example: ``12:00:00.123 #3 robot>server 802,1,1\\r\\n  MSR_Measure_Feature RobotID=1
    Index_Num=1``; a record that does not decode ends in ``[UNDECODED: reason]``.
    """
    head = f"{_clock(record.get('ts'))} #{record.get('conn')}"
    direction = str(record.get("dir"))
    if direction not in RECORD_DIRECTIONS:
        parts = [head, direction, str(record.get("peer", ""))]
        if record.get("note"):
            parts.append(f"({record['note']})")
        if record.get("error"):
            parts.append(f"[ERROR: {record['error']}]")
        return " ".join(parts)
    raw = str(record.get("raw", "")).encode("latin-1", errors="replace")
    line = f"{head} {_ARROWS[direction]} {show_bytes(raw)}"
    decoded = record.get("decoded")
    if record.get("error") or not isinstance(decoded, Mapping):
        return f"{line}  [UNDECODED: {record.get('error') or 'not decoded'}]"
    return f"{line}  {gist(decoded)}"
