"""One connection's protocol state, sans-IO (h11's ``Connection`` is the model).

A :class:`Connection` never touches a socket, a clock or a thread. Its driver (the
sync transport, the asyncio client, the emulator, the tracer, the proxy's decoder)
moves bytes; the connection frames and parses them and knows where the exchange
stands::

    robot = Connection(Role.ROBOT)
    data = robot.send(robot.request("MSR_Measure_Feature", {"RobotID": 1, "Index_Num": 2}))
    sock.sendall(data)                       # b"802,1,2\\r\\n"
    while (event := robot.next_event()) is NEED_DATA:
        robot.receive_data(sock.recv(65536))   # b"" when the peer closed
    # event is a Reply (status, outputs, raw bytes) or ConnectionClosed

The server side is the mirror image: feed it the robot's bytes, take
:class:`~mmkuka.protocol.codec.Request` events, ``send`` a
:class:`~mmkuka.protocol.codec.Reply` (or a :class:`Refusal` for a request that did
not decode).

Errors split by blame. :meth:`Connection.send` raises
:class:`~mmkuka.LocalProtocolError` (or :class:`~mmkuka.InvalidArgument`) for what
our side must not send; :meth:`Connection.next_event` and
:meth:`Connection.receive_data` raise :class:`~mmkuka.RemoteProtocolError` for what
the peer sent. On the robot side a remote error ends the connection's usefulness
(:attr:`Connection.reusable` turns False); on the server side a request that does not
decode raises :class:`~mmkuka.RequestError` (status hint 8002) and the connection
goes on with the next record, as a Mech-Metrics server answers ``<code>,8002`` and
keeps the connection.
"""

from __future__ import annotations

import collections
import enum
from collections.abc import Mapping, Sequence
from typing import Final

import attrs

from mmkuka._errors import LocalProtocolError, RemoteProtocolError
from mmkuka.protocol._framing import DEFAULT_EOS, PADDING, LineBuffer
from mmkuka.protocol.codec import Reply, Request, WireCodec, default_codec
from mmkuka.protocol.profile import DEFAULT_PROFILE, WireProfile

__all__ = [
    "NEED_DATA",
    "Connection",
    "ConnectionClosed",
    "Event",
    "Refusal",
    "Role",
]


class Role(enum.Enum):
    """Which end of the connection a :class:`Connection` is."""

    ROBOT = "robot"
    """The client end, which sends requests and receives replies."""
    SERVER = "server"
    """The Mech-Metrics (or emulator) end, which receives requests and sends replies."""


# Compared with at every event: a module global is cheaper to read than an enum member
# (Python 3.11's EnumType.__getattr__ runs on every ``Role.ROBOT``).
_ROBOT: Final = Role.ROBOT
_SERVER: Final = Role.SERVER


class _NeedData:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NEED_DATA"


NEED_DATA: Final = _NeedData()
"""What :meth:`Connection.next_event` returns when no complete record is held."""


@attrs.frozen
class ConnectionClosed:
    """The peer closed its side cleanly (no unfinished record was held)."""


@attrs.frozen
class Refusal:
    """A server's answer to a request that did not decode: ``<echo>,<status>``.

    Attributes:
        echo: the command code to echo (:attr:`~mmkuka.RequestError.echo`).
        status: the status (8002: invalid parameter).
    """

    echo: str
    status: int


Event = Request | Reply | ConnectionClosed
"""What :meth:`Connection.next_event` returns (besides :data:`NEED_DATA`)."""

_DEFAULT_CODECS: dict[int, WireCodec] = {}


class Connection:
    """The protocol state of one TCP connection, for either role.

    Args:
        role: :attr:`Role.ROBOT` or :attr:`Role.SERVER`.
        profile: the wire profile, or a prepared :class:`~mmkuka.protocol.WireCodec`.
        eos: end-string alternatives of a received record (the XML's EOS).
        limit: most bytes held without a complete record (the XML's BUFFSIZE).
        relay: (robot role) the connection observes a robot it does not drive — a
            relay or a tracer that sees the requests on another connection object and
            reports them with :meth:`expect`: requests may then be pipelined, bytes
            before a request are not refused, and a reply to a request whose routine
            was unknown is decoded by its own command code.

    Attributes:
        role: the role.
        codec: the codec of the profile.
        closed: the peer closed its side.
    """

    __slots__ = (
        "_asked", "_buffer", "_drives", "_early", "_failed", "_relay", "_serves", "closed",
        "codec", "role",
    )  # fmt: skip

    def __init__(
        self,
        role: Role,
        profile: WireProfile | WireCodec = DEFAULT_PROFILE,
        *,
        eos: Sequence[bytes] = DEFAULT_EOS,
        limit: int = 65534,
        relay: bool = False,
    ) -> None:
        self.role = role
        if isinstance(profile, WireCodec):
            self.codec = profile
        elif profile is DEFAULT_PROFILE:
            self.codec = default_codec()
        else:
            self.codec = WireCodec(profile)
        self._buffer = LineBuffer(eos, limit)
        # Routines asked and not yet answered, oldest first (None: a request whose
        # routine is unknown). A robot that drives the connection has at most one.
        self._asked: collections.deque[str | None] = collections.deque()
        self._relay = relay
        self._drives = role is _ROBOT and not relay  # a robot that sends its requests
        self._serves = role is _SERVER  # (asked per request received: decided once)
        self.closed = False
        self._failed = False
        self._early = False  # robot: bytes arrived while no request was outstanding

    def reset(self) -> None:
        """Make this object the state of a new TCP connection, as if just made (role,
        codec and limits kept): for a server that reuses one object per connection
        instead of making one for every connection."""
        self._buffer.reset()
        self._asked.clear()
        self.closed = False
        self._failed = False
        self._early = False

    def __repr__(self) -> str:
        state = "closed" if self.closed else "failed" if self._failed else "open"
        return f"<Connection {self.role.value} {state} outstanding={list(self._asked)}>"

    @property
    def outstanding(self) -> str | None:
        """The oldest routine asked (robot) or received (server) and not yet answered."""
        return self._asked[0] if self._asked else None

    # -- building events ------------------------------------------------------------

    def request(self, routine: str, args: Mapping[str, object]) -> Request:
        """A request event for ``routine``, validated and encoded now (``raw``).

        Raises:
            InvalidArgument: an argument breaks its rule.
            LocalProtocolError: an unknown routine or parameter name.
        """
        return self.codec.request(routine, args)

    # -- our side -------------------------------------------------------------------

    def send(self, event: Request | Reply | Refusal) -> bytes:
        """Return the bytes that put ``event`` on the wire, and note it was sent.

        A robot sends :class:`Request` events (one outstanding at a time); a server
        sends :class:`Reply` or :class:`Refusal` events. A request or reply that
        carries ``raw`` bytes is passed through as received (a relay forwarding it);
        otherwise it is encoded from its fields.

        Raises:
            LocalProtocolError: the event does not fit the role or the state.
            InvalidArgument: a request argument breaks its rule.
        """
        if self.role is _ROBOT:
            if not isinstance(event, Request):
                raise LocalProtocolError(f"a robot connection sends requests, not {event!r}")
            if self._relay:
                self._asked.append(event.routine)
                return event.raw or self.codec.encode_request(event.routine, event.args)
            if self._failed or self.closed or self._asked or self._early:
                self._check_can_send(event.routine)  # raises
            data = event.raw or self.codec.encode_request(event.routine, event.args)
            self._asked.append(event.routine)
            return data
        if isinstance(event, Refusal):
            return self.codec.encode_error(event.echo, event.status)
        if not isinstance(event, Reply):
            raise LocalProtocolError(f"a server connection sends replies, not {event!r}")
        if self._asked:
            self._asked.popleft()
        return event.raw or self.codec.encode_reply(event.routine, event.status, event.outputs)

    def send_raw(self, data: bytes, routine: str | None) -> bytes:
        """(robot role) Send a line as it is, for a probe that sends lines the profile
        may refuse (``mmkuka send``); the reply is matched to ``routine``, or decoded by
        its own command code when ``routine`` is None.

        Raises:
            LocalProtocolError: as for :meth:`send`.
            RemoteProtocolError: bytes arrived before anything was sent.
        """
        if self.role is not _ROBOT:
            raise LocalProtocolError("send_raw() is for the robot role")
        self._check_can_send(routine or "the line")
        self._asked.append(routine)
        return data

    def expect(self, routine: str | None) -> None:
        """(relay robot role) A request for ``routine`` went out; None if it did not decode."""
        if not self._relay:
            raise LocalProtocolError("expect() is for relay connections; send the request")
        self._asked.append(routine)

    def _check_can_send(self, what: str) -> None:
        """Raise if nothing may be sent now (the robot's state checks, in one place)."""
        if self._failed or self.closed:
            raise LocalProtocolError(f"{what}: the connection is closed or failed")
        if self._asked:
            raise LocalProtocolError(f"{what} sent while {self._asked[0]} is still unanswered")
        if self._early:
            # Bytes nobody asked for (a banner, a stale reply) would be read as the
            # answer: refuse before a measurement command goes out.
            self._failed = True
            held = self._buffer.take_rest()
            raise RemoteProtocolError(
                f"the server sent {held[:80]!r} before any request was sent; {what} was not sent",
                raw=held,
            )

    def send_failed(self) -> None:
        """Note that sending failed or was cut short: the connection cannot be reused."""
        self._failed = True

    # -- their side -----------------------------------------------------------------

    def receive_data(self, data: bytes) -> None:
        """Add bytes received from the peer; ``b""`` means the peer closed its side.

        Raises:
            RemoteProtocolError: more than BUFFSIZE bytes without a record end.
        """
        if not data:
            self.closed = True
            return
        if not self._asked and self.role is _ROBOT and not self._relay:
            if not self._buffer.pending and not data.strip(PADDING):
                # Padding, or the LF of a CR LF whose CR already ended the reply
                # (CR alone is an end string): part of no record, so dropped.
                return
            self._early = True
        try:
            self._buffer.feed(data)
        except RemoteProtocolError:
            self._failed = True
            raise

    def receive(self, data: bytes) -> Event | _NeedData:
        """:meth:`receive_data` then :meth:`next_event`, in one step: what a driver
        does when bytes arrive.

        Raises:
            RemoteProtocolError: as those two.
            RequestError: as :meth:`next_event`.
        """
        if data and self._drives and self._asked and not self._early:
            # The reply to the request outstanding: framed without a copy in the usual
            # case (see LineBuffer.take_record).
            try:
                found = self._buffer.take_record(data)
            except RemoteProtocolError:
                self._failed = True
                raise
            if found is not None:
                return self._reply(found[0], found[1], self._asked.popleft())
            if not self.closed:
                return NEED_DATA
            return self.next_event()
        if data and self._serves and not self.closed:
            # A request (the first of those received, when they are pipelined).
            buffer = self._buffer
            # (its state read directly: this runs for every request)
            if (
                not (buffer._buf or buffer._lead)
                and len(data) <= buffer._limit
                and type(data) is bytes  # (hashable: a bytearray is not)
            ):
                # Nothing held: a line decoded before is that request again.
                request = self.codec.recall(data)
                if request is not None:
                    self._asked.append(request.routine)
                    return request
            try:
                found = buffer.take_record(data)
            except RemoteProtocolError:
                self._failed = True
                raise
            if found is None:
                return NEED_DATA
            request = self.codec.decode_request(found[1], found[0])  # RequestError
            self._asked.append(request.routine)
            return request
        self.receive_data(data)
        return self.next_event()

    def next_event(self) -> Event | _NeedData:
        """The next event from the peer, or :data:`NEED_DATA`.

        Returns:
            A :class:`Request` (server role), a :class:`Reply` (robot role) — each
            with its ``raw`` bytes as received — :class:`ConnectionClosed` once the
            peer closed and every complete record was taken, or :data:`NEED_DATA`.

        Raises:
            RemoteProtocolError: a reply that breaks the protocol or was not asked
                for, a record over BUFFSIZE, or the peer closed mid-record (``raw``
                holds the offending bytes).
            RequestError: (server role) a request that does not decode; answer it
                with a :class:`Refusal` built from its ``echo`` and ``status``; the
                connection goes on (``raw`` holds the request's bytes).
        """
        try:
            found = self._buffer.next_raw_record()
            if found is None:
                if not self.closed:
                    return NEED_DATA
                if not self._buffer.eof:
                    self._buffer.feed_eof()  # raises for an unfinished record
                return ConnectionClosed()
        except RemoteProtocolError:
            self._failed = True
            raise
        raw, record = found
        if self.role is _SERVER:
            request = self.codec.decode_request(record, raw)  # RequestError: goes on
            self._asked.append(request.routine)
            return request
        if self._relay:
            routine = self._asked.popleft() if self._asked else None
        elif self._asked and not self._early:
            routine = self._asked.popleft()
        else:
            self._failed = True
            what = "before any request was sent" if self._early else "with no request outstanding"
            raise RemoteProtocolError(
                f"the server sent {raw[:80]!r} {what}; it cannot be the reply", raw=raw
            )
        return self._reply(raw, record, routine)

    def _reply(self, raw: bytes, record: bytes, routine: str | None) -> Reply:
        """The reply event for a record; one that does not decode fails the connection."""
        try:
            return self.codec.decode_reply(record, routine, raw)
        except RemoteProtocolError as exc:
            self._failed = True
            exc.raw = raw
            raise

    # -- state ----------------------------------------------------------------------

    @property
    def reusable(self) -> bool:
        """True if another request may go out on this connection now.

        False after the peer closed, after any failure, while a request is
        outstanding, and while unread bytes are held (a stray extra reply would be
        taken for the answer to the next request).
        """
        # (the buffer's bytes read directly: this is asked before every persistent call)
        return not (self.closed or self._failed or self._asked or self._buffer._buf)

    @property
    def pending(self) -> int:
        """Bytes received and not yet part of a returned event."""
        return len(self._buffer._buf)  # LineBuffer.pending, one property call fewer

    def has_record(self) -> bool:
        """True if a complete record is held unread (KUKA's receive flag)."""
        buffer = self._buffer
        return bool(buffer._buf) and buffer.has_record()  # (asked after every reply)

    def held(self) -> bytes:
        """A copy of the bytes received and not yet part of an event."""
        return self._buffer.held()

    def take_unfinished(self) -> bytes:
        """Remove and return the bytes of an unfinished record (for a trace)."""
        return self._buffer.take_rest()
