"""Encoding and decoding of request and reply lines (sans-IO: bytes in, values out).

A :class:`WireCodec` is built once per :class:`~mmkuka.protocol.profile.WireProfile`
and serves both sides: the client encodes requests and decodes replies, the emulator
decodes requests and encodes replies. Failures are split by blame, as in h11:

* :class:`~mmkuka._errors.InvalidArgument` — our caller asked for something illegal;
* :class:`~mmkuka._errors.ProtocolError` — the server's reply breaks the protocol;
* :class:`RequestError` — a client's request breaks it (the emulator answers it).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import attrs

from mmkuka._errors import InvalidArgument, LocalProtocolError, ProtocolError
from mmkuka._status import Status
from mmkuka.protocol._fields import KRL_INT, Field, FieldError, FieldValue
from mmkuka.protocol.profile import DEFAULT_PROFILE, CommandProfile, WireProfile

__all__ = ["Reply", "Request", "RequestError", "WireCodec", "default_codec"]


@attrs.frozen
class Request:
    """A decoded request line: the routine and its arguments by KRL parameter name."""

    routine: str
    code: int
    args: Mapping[str, FieldValue]


@attrs.frozen
class Reply:
    """A decoded reply line.

    Attributes:
        routine: the KRL routine the reply answers.
        code: the echoed command code.
        status: the status code as received.
        outputs: every output of the command by name; all zero unless ``ok``.
        ok: ``status`` is the command's success code.
    """

    routine: str
    code: int
    status: int
    outputs: Mapping[str, FieldValue]
    ok: bool


class RequestError(Exception):
    """A received request breaks the protocol; the server answers ``echo,status``.

    Attributes:
        echo: the command code to echo (the request's first field when it is a
            decimal integer, else ``"0"``).
        status: the status to answer with (8002: invalid parameter).
        reason: why, for logs.
        routine: the routine if the command code was recognised.
    """

    def __init__(self, echo: str, reason: str, routine: str | None = None) -> None:
        self.echo = echo
        self.status = int(Status.INVALID_PARAMETER)
        self.reason = reason
        self.routine = routine
        super().__init__(f"request {echo}: {reason}")


def _text(record: bytes, what: str) -> str:
    try:
        return record.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"{what} {record[:80]!r} is not ASCII") from exc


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
                reply=tuple((n, spec.outputs[n]) for n in command.reply),
                zero_outputs=MappingProxyType({n: fl.default for n, fl in spec.outputs.items()}),
                default_args=MappingProxyType({n: fl.default for n, fl in spec.params.items()}),
                param_names=frozenset(spec.params),
            )
            self._plans[routine] = plan
            self._by_code[str(command.code)] = plan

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
        checked = self.validate(routine, args)
        plan = self._plans[routine]
        body = plan.prefix + ",".join([fl.format(checked[n]) for n, fl in plan.request])
        if not plan.request:
            body = body[:-1]
        return body.encode("ascii") + self.profile.request_terminator

    def decode_reply(self, record: bytes, routine: str | None = None) -> Reply:
        """Decode one reply record (terminator already removed).

        Args:
            record: the reply line.
            routine: the routine that was asked; ``None`` looks it up by the code
                (for traces and the proxy, which did not send the request).

        Raises:
            ProtocolError: wrong echoed code, non-integer status, or a success reply
                whose outputs do not match the profile.
        """
        try:
            fields = record.decode("ascii").split(",")
        except UnicodeDecodeError:
            fields = _text(record, "reply").split(",")  # raises the ProtocolError
        if routine is None:
            plan = self._by_code.get(fields[0])
            if plan is None:
                raise ProtocolError(f"reply {record[:80]!r}: unknown command code {fields[0]!r}")
        else:
            plan = self._plan(routine)
            if fields[0] != plan.code_text:
                raise ProtocolError(
                    f"reply {record[:80]!r} echoes command {fields[0][:20]!r}, "
                    f"expected {plan.command.code} ({plan.command.routine})"
                )
        command = plan.command
        if len(fields) < 2:
            raise ProtocolError(f"reply {record[:80]!r} has no status field")
        try:
            status = KRL_INT.parse(fields[1])
        except FieldError as exc:
            raise ProtocolError(f"reply {record[:80]!r}: status {exc}") from None
        if status != command.success:
            # On an error status the outputs may be missing; the KRL routine gives 0.
            return Reply(command.routine, command.code, status, plan.zero_outputs, False)
        values = fields[2:]
        if len(values) != len(plan.reply):
            expected = ", ".join(n for n, _ in plan.reply) or "none"
            raise ProtocolError(
                f"reply {record[:80]!r}: success reply carries {len(values)} output field(s), "
                f"the profile expects {len(plan.reply)} ({expected})"
            )
        if not values:  # nothing to parse: the shared read-only zero outputs will do
            return Reply(command.routine, command.code, status, plan.zero_outputs, True)
        outputs = dict(plan.zero_outputs)
        for (name, fl), text in zip(plan.reply, values, strict=True):
            try:
                outputs[name] = fl.parse(text)
            except FieldError as exc:
                raise ProtocolError(f"reply {record[:80]!r}: output {name}: {exc}") from None
        return Reply(command.routine, command.code, status, MappingProxyType(outputs), True)

    # -- server side --------------------------------------------------------------

    def decode_request(self, record: bytes) -> Request:
        """Decode one request record for the server.

        Raises:
            RequestError: unknown command code, wrong field count or a field that
                breaks its rule (the server answers ``<code>,8002``).
        """
        try:
            text = record.decode("ascii")
        except UnicodeDecodeError:
            raise RequestError("0", "request is not ASCII") from None
        fields = text.split(",")
        head = fields[0]
        echo = head if head.isdigit() and len(head) <= 9 else "0"
        plan = self._by_code.get(head)
        if plan is None:
            raise RequestError(echo, f"unknown command code {head[:20]!r}")
        command = plan.command
        values = fields[1:]
        if len(values) != len(plan.request):
            raise RequestError(
                echo,
                f"{len(values)} field(s) after the code, "
                f"{command.routine} takes {len(plan.request)}",
                command.routine,
            )
        args = dict(plan.default_args)
        for (name, fl), value in zip(plan.request, values, strict=True):
            try:
                args[name] = fl.parse(value)
            except FieldError as exc:
                raise RequestError(echo, f"{name}: {exc}", command.routine) from None
        return Request(command.routine, command.code, MappingProxyType(args))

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
