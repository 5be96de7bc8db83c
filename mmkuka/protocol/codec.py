"""Encoding and decoding of request and reply lines (sans-IO: bytes in, values out).

A :class:`WireCodec` is built once per :class:`~mmkuka.protocol.profile.WireProfile`
and serves both sides: the client encodes requests and decodes replies, the emulator
decodes requests and encodes replies. Failures are split by blame, as in h11:

* :class:`~mmkuka.InvalidArgument` — our caller asked for something illegal;
* :class:`~mmkuka.RemoteProtocolError` — the server's reply breaks the protocol;
* :class:`~mmkuka.RequestError` — a client's request breaks it (a server answers it
  ``<echo>,8002``).

The codec works on single records; :class:`~mmkuka.protocol.Connection` frames the
byte stream and keeps the state of one connection.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import attrs

from mmkuka._errors import (
    FieldError,
    InvalidArgument,
    LocalProtocolError,
    RemoteProtocolError,
    RequestError,
)
from mmkuka._status import Status
from mmkuka.protocol._fields import KRL_INT, Field, FieldValue
from mmkuka.protocol.profile import DEFAULT_PROFILE, CommandProfile, WireProfile, reply_field

__all__ = ["Reply", "Request", "RequestError", "WireCodec", "default_codec"]

_COMMUNICATION_ERROR = int(Status.COMMUNICATION_ERROR)
_MEMO_SIZE = 1024  # distinct lines memoised per codec and direction


@attrs.frozen
class Request:
    """A request: the routine and its arguments by KRL parameter name.

    Attributes:
        routine: the KRL routine.
        code: its command code.
        args: every parameter of the routine by name (those not on the wire at their
            default).
        raw: the bytes as received or sent, terminator (and any padding before it)
            included; empty for a request built to be sent.
    """

    routine: str
    code: int
    args: Mapping[str, FieldValue]
    raw: bytes = attrs.field(default=b"", eq=False, repr=False)


@attrs.frozen
class Reply:
    """A decoded reply line.

    Attributes:
        routine: the KRL routine the reply answers.
        code: the echoed command code.
        status: the status code as received.
        outputs: every output of the command by name; all zero unless ``ok``.
        ok: ``status`` is the command's success code.
        raw: the bytes as received or sent, terminator (and any padding before it)
            included.
    """

    routine: str
    code: int
    status: int
    outputs: Mapping[str, FieldValue]
    ok: bool
    raw: bytes = attrs.field(default=b"", eq=False, repr=False)


def _text(record: bytes, what: str) -> str:
    try:
        return record.decode("ascii")
    except UnicodeDecodeError as exc:
        raise RemoteProtocolError(f"{what} {record[:80]!r} is not ASCII", raw=record) from exc


@attrs.frozen
class _Plan:
    """Per-command work done once per profile instead of once per call."""

    command: CommandProfile
    prefix: str  # "801,"
    code_text: str  # "801", the first field of a reply
    params: Mapping[str, Field]  # every parameter of the routine, by KRL name
    request: tuple[tuple[str, Field], ...]
    reply: tuple[tuple[str, Field], ...]
    zero_outputs: Mapping[str, FieldValue]
    default_args: Mapping[str, FieldValue]  # every parameter at its default (server side)
    param_names: frozenset[str]


class WireCodec:
    """Encoder/decoder for one wire profile.

    Args:
        profile: the wire profile; default :data:`~mmkuka.protocol.DEFAULT_PROFILE`.
    """

    def __init__(self, profile: WireProfile = DEFAULT_PROFILE) -> None:
        self.profile = profile
        self._plans: dict[str, _Plan] = {}
        self._by_code: dict[str, _Plan] = {}
        for routine, command in profile.commands.items():
            spec = command.spec
            plan = _Plan(
                command=command,
                prefix=f"{command.code},",
                code_text=str(command.code),
                params=spec.params,
                request=tuple((n, spec.params[n]) for n in command.request),
                reply=tuple((n, reply_field(spec, n)) for n in command.reply),
                zero_outputs=MappingProxyType({n: fl.default for n, fl in spec.outputs.items()}),
                default_args=MappingProxyType({n: fl.default for n, fl in spec.params.items()}),
                param_names=frozenset(spec.params),
            )
            self._plans[routine] = plan
            self._by_code[str(command.code)] = plan
        self._success_codes = {c.success: c.routine for c in profile.commands.values()}
        # Robots repeat the same few lines all day (802,1,1 / 802,8101): both directions
        # are memoised, bounded. Only exact int/str argument values are memoised, so a
        # bool or an int subclass never meets a cached line (True == 1 hashes alike).
        self._requests: dict[tuple[str, tuple[object, ...]], tuple[tuple[type, ...], Request]] = {}
        self._replies: dict[tuple[str | None, bytes, bytes], Reply] = {}

    def _plan(self, routine: str) -> _Plan:
        try:
            return self._plans[routine]
        except KeyError:
            raise LocalProtocolError(
                f"unknown routine {routine!r}; known: {', '.join(self._plans)}"
            ) from None

    def zero_outputs(self, routine: str) -> Mapping[str, FieldValue]:
        """Every output of ``routine`` at its zero value (what a failed routine returns)."""
        return self._plan(routine).zero_outputs

    # -- client side --------------------------------------------------------------

    def validate(self, routine: str, args: Mapping[str, object]) -> dict[str, FieldValue]:
        """Check every argument of ``routine`` against its rule.

        Raises:
            InvalidArgument: a value breaks its rule, or a sent field is missing.
            LocalProtocolError: an argument name the routine does not have.
        """
        plan = self._plan(routine)
        params = plan.params
        if not plan.param_names.issuperset(args):
            unknown = set(args) - plan.param_names
            raise LocalProtocolError(
                f"{routine} has no parameter(s) {sorted(unknown)}; parameters: {', '.join(params)}"
            )
        checked: dict[str, FieldValue] = {}
        for name, value in args.items():
            try:
                checked[name] = params[name].validate(name, value)
            except InvalidArgument as exc:
                raise InvalidArgument(f"{routine}.{name}", value, exc.rule) from None
        for name, _ in plan.request:
            if name not in checked:
                raise InvalidArgument(f"{routine}.{name}", None, "is required by the wire profile")
        return checked

    def encode_request(self, routine: str, args: Mapping[str, object]) -> bytes:
        """Validate ``args`` and return the complete request line, terminator included."""
        return self.request(routine, args).raw

    def request_for(self, routine: str, values: tuple[object, ...]) -> Request:
        """:meth:`request` with the IN parameters in the routine's order (memoised).

        Raises:
            InvalidArgument: a value breaks its rule, or a sent field is missing.
            LocalProtocolError: an unknown routine, or too many values.
        """
        key = (routine, values)
        try:
            kinds, request = self._requests[key]
        except (KeyError, TypeError):  # not seen yet, or an unhashable value
            pass
        else:
            if tuple(map(type, values)) == kinds:
                return request
        plan = self._plan(routine)
        request = self.request(routine, plan.command.spec.bind(values))
        kinds = tuple(map(type, values))
        if all(kind is int or kind is str for kind in kinds):
            if len(self._requests) >= _MEMO_SIZE:
                self._requests.clear()
            self._requests[key] = (kinds, request)
        return request

    def request(self, routine: str, args: Mapping[str, object]) -> Request:
        """Validate ``args`` and return the :class:`Request` with its wire bytes in ``raw``.

        Raises:
            InvalidArgument: a value breaks its rule, or a sent field is missing.
            LocalProtocolError: an unknown routine or parameter name.
        """
        checked = self.validate(routine, args)
        plan = self._plans[routine]
        body = plan.prefix + ",".join([fl.format(checked[n]) for n, fl in plan.request])
        if not plan.request:
            body = body[:-1]
        raw = body.encode("ascii") + self.profile.request_terminator
        return Request(routine, plan.command.code, MappingProxyType(checked), raw)

    def decode_reply(self, record: bytes, routine: str | None = None, raw: bytes = b"") -> Reply:
        """Decode one reply record (terminator already removed).

        Args:
            record: the reply line.
            routine: the routine that was asked; ``None`` looks it up by the code
                (for traces and the proxy, which did not send the request).
            raw: the record's bytes as received, kept on the :class:`Reply`.

        Raises:
            RemoteProtocolError: wrong echoed code, non-integer status, a status that
                never travels on the wire (-99) or that is another command's success
                code, or a success reply whose outputs do not match the profile.
        """
        key = (routine, record, raw)
        if raw:
            cached = self._replies.get(key)
            if cached is not None:
                return cached
        reply = self._decode_reply(record, routine, raw)
        if raw:
            if len(self._replies) >= _MEMO_SIZE:
                self._replies.clear()
            self._replies[key] = reply
        return reply

    def _decode_reply(self, record: bytes, routine: str | None, raw: bytes) -> Reply:
        try:
            fields = record.decode("ascii").split(",")
        except UnicodeDecodeError:
            fields = _text(record, "reply").split(",")  # raises the RemoteProtocolError
        if routine is None:
            plan = self._by_code.get(fields[0])
            if plan is None:
                raise RemoteProtocolError(
                    f"reply {record[:80]!r}: unknown command code {fields[0][:20]!r}", raw=record
                )
        else:
            plan = self._plan(routine)
            if fields[0] != plan.code_text:
                raise RemoteProtocolError(
                    f"reply {record[:80]!r} echoes command {fields[0][:20]!r}, "
                    f"expected {plan.command.code} ({plan.command.routine})",
                    raw=record,
                )
        command = plan.command
        if len(fields) < 2:
            raise RemoteProtocolError(f"reply {record[:80]!r} has no status field", raw=record)
        try:
            status = KRL_INT.parse(fields[1])
        except FieldError as exc:
            raise RemoteProtocolError(f"reply {record[:80]!r}: status {exc}", raw=record) from None
        if status != command.success:
            self._check_error_status(record, command, status)
            # On an error status the outputs may be missing; the KRL routine gives 0.
            return Reply(command.routine, command.code, status, plan.zero_outputs, False, raw)
        values = fields[2:]
        if len(values) != len(plan.reply):
            expected = ", ".join(n for n, _ in plan.reply) or "none"
            raise RemoteProtocolError(
                f"reply {record[:80]!r}: success reply carries {len(values)} output field(s), "
                f"the profile expects {len(plan.reply)} ({expected})",
                raw=record,
            )
        if not values:  # nothing to parse: the shared read-only zero outputs will do
            return Reply(command.routine, command.code, status, plan.zero_outputs, True, raw)
        outputs = dict(plan.zero_outputs)
        for (name, fl), text in zip(plan.reply, values, strict=True):
            try:
                value = fl.parse(text)
            except FieldError as exc:
                raise RemoteProtocolError(
                    f"reply {record[:80]!r}: output {name}: {exc}", raw=record
                ) from None
            if name in outputs:  # an unnamed field (profile.UNNAMED_FIELDS) is checked, not kept
                outputs[name] = value
        return Reply(command.routine, command.code, status, MappingProxyType(outputs), True, raw)

    def _check_error_status(self, record: bytes, command: CommandProfile, status: int) -> None:
        """Refuse statuses no server sends for this command.

        -99 is produced on the robot side only: a server sending it is broken, and
        passing it through would blur "the server said -99" with "we could not talk".
        Another command's success code (803 answered 8100) means the server answered
        something else than what was asked. Any other code is passed through as the
        server's error status (a newer server may have codes this version does not).
        """
        if status == _COMMUNICATION_ERROR:
            raise RemoteProtocolError(
                f"reply {record[:80]!r}: status -99 is robot-side only and never sent by a server",
                raw=record,
            )
        other = self._success_codes.get(status)
        if other is not None:
            raise RemoteProtocolError(
                f"reply {record[:80]!r} to {command.routine} carries {status}, the success "
                f"code of {other}, not of {command.routine} ({command.success})",
                raw=record,
            )

    # -- server side --------------------------------------------------------------

    def recall(self, raw: bytes) -> Request | None:
        """The request that ``raw``, one whole record's bytes as received, decoded to
        before, if this codec remembers its requests; None if not (the base codec
        remembers none). A server connection then skips framing and decoding a line
        it has seen (a robot sends the same few lines every cycle)."""
        return None

    def decode_request(self, record: bytes, raw: bytes = b"") -> Request:
        """Decode one request record for the server.

        Args:
            record: the request line, terminator and padding removed.
            raw: the record's bytes as received, kept on the :class:`Request`.

        Raises:
            RequestError: unknown command code, wrong field count or a field that
                breaks its rule (the server answers ``<code>,8002``).
        """
        try:
            text = record.decode("ascii")
        except UnicodeDecodeError:
            raise RequestError("0", "request is not ASCII", raw=raw or record) from None
        fields = text.split(",")
        head = fields[0]
        echo = head if head.isdigit() and len(head) <= 9 else "0"
        plan = self._by_code.get(head)
        if plan is None:
            raise RequestError(echo, f"unknown command code {head[:20]!r}", raw=raw or record)
        command = plan.command
        values = fields[1:]
        if len(values) != len(plan.request):
            raise RequestError(
                echo,
                f"{len(values)} field(s) after the code, "
                f"{command.routine} takes {len(plan.request)}",
                command.routine,
                raw=raw or record,
            )
        args = dict(plan.default_args)
        for (name, fl), value in zip(plan.request, values, strict=True):
            try:
                args[name] = fl.parse(value)
            except FieldError as exc:
                raise RequestError(
                    echo, f"{name}: {exc}", command.routine, raw=raw or record
                ) from None
        return Request(command.routine, command.code, MappingProxyType(args), raw)

    def encode_reply(
        self, routine: str, status: int, outputs: Mapping[str, FieldValue] | None = None
    ) -> bytes:
        """Return the reply line for ``routine``; outputs are written only on success."""
        plan = self._plan(routine)
        if status == plan.command.success:
            values = outputs or {}
            parts = [plan.prefix[:-1], str(status)]
            parts += [fl.format(values.get(n, fl.default)) for n, fl in plan.reply]
            body = ",".join(parts)
        else:
            body = f"{plan.command.code},{status}"
        return body.encode("ascii") + self.profile.reply_terminator

    def encode_error(self, echo: str, status: int) -> bytes:
        """Return ``<echo>,<status>`` for a request that could not be decoded."""
        return f"{echo},{status}".encode("ascii") + self.profile.reply_terminator


_DEFAULT_CODEC = WireCodec(DEFAULT_PROFILE)


def default_codec() -> WireCodec:
    """The shared codec of the default profile."""
    return _DEFAULT_CODEC
