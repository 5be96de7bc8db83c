"""The wire profile: every *(assumed)* wire detail in one declarative table.

:data:`COMMANDS` is fixed in code: which request fields and reply outputs each command
*can* have, and each field's rule. The :class:`WireProfile` chooses, per command, the
code, the success status, the order of request fields on the wire, which outputs the
success reply carries and in what order, and the terminators. A user overrides it from
a TOML file (:func:`load_profile`) when a real cell differs; client and emulator read
the same profile, so they always agree.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import attrs

from mmkuka._errors import ConfigError, InvalidArgument, LocalProtocolError
from mmkuka._toml import read_toml
from mmkuka.protocol import _fields as f

MAX_PROFILE_BYTES = 1 << 20
"""A profile file larger than this is refused (a real one is a few KiB)."""

__all__ = [
    "COMMANDS",
    "DEFAULT_PROFILE",
    "UNNAMED_FIELDS",
    "CommandProfile",
    "CommandSpec",
    "WireProfile",
    "load_profile",
    "profile_from_mapping",
    "reply_field",
]


@attrs.frozen
class CommandSpec:
    """What a command can carry (fixed in code; the profile picks from it).

    Attributes:
        routine: the KRL routine name, e.g. ``"MSR_Start_Measure"``.
        params: request fields in the routine's IN-parameter order, name -> rule.
        outputs: reply output fields, name -> rule.
    """

    routine: str
    params: Mapping[str, f.Field]
    outputs: Mapping[str, f.Field]

    def bind(self, values: tuple[object, ...]) -> dict[str, object]:
        """The IN parameters by name, from values given in the routine's order.

        Every front-end (the KRL routines, the Client, the KRL program runner) names
        arguments this one way, so no argument list is spelled twice.

        Raises:
            LocalProtocolError: more values than the routine has parameters.
        """
        if len(values) > len(self.params):
            raise LocalProtocolError(
                f"{self.routine} takes {len(self.params)} arguments, {len(values)} given"
            )
        return dict(zip(self.params, values, strict=False))  # trailing ones keep defaults


def _spec(routine: str, params: dict[str, f.Field], outputs: dict[str, f.Field]) -> CommandSpec:
    return CommandSpec(routine, MappingProxyType(params), MappingProxyType(outputs))


_POSE = {name: f.REAL for name in ("X", "Y", "Z", "A", "B", "C")}
_JOINTS = {f"A{i}": f.REAL for i in range(1, 7)}

COMMANDS: Mapping[str, CommandSpec] = MappingProxyType(
    {
        s.routine: s
        for s in (
            _spec("MSR_SW_PROJ", {"Robot_Id": f.ROBOT_ID, "Job": f.JOB}, {}),
            _spec(
                "MSR_Start_Measure",
                {
                    "RobotID": f.ROBOT_ID,
                    "Piece_Name": f.PIECE_NAME,
                    "Piece_SN": f.PIECE_SN_OPTIONAL,
                    "Qc_Mode": f.KRL_INT,
                    **{f"Custom_int{i}": f.KRL_INT for i in range(1, 9)},
                },
                {"MSR_Continuous_Mode": f.FLAG01},
            ),
            _spec("MSR_Measure_Feature", {"RobotID": f.ROBOT_ID, "Index_Num": f.INDEX_NUM}, {}),
            _spec(
                "MSR_End_Measure",
                {"Robot_ID": f.ROBOT_ID},
                {"Judge": f.FLAG01, **{f"Failed_Count{i}": f.COUNT for i in range(1, 4)}},
            ),
            _spec("MSR_Set_Piece_Info", {"Robot_Id": f.ROBOT_ID, "Piece_Sn": f.PIECE_SN}, {}),
            _spec("MSR_View_Piece_Data", {"Robot_Id": f.ROBOT_ID, "Piece_Sn": f.PIECE_SN}, {}),
            _spec(
                "MM_Calib",
                {"State": f.CALIB_STATE, **_POSE, **_JOINTS, "E1": f.REAL},
                {"Done": f.CALIB_DONE, **_POSE, **_JOINTS},
            ),
        )
    }
)

_TERMINATOR_CHARS = frozenset("\r\n")


@attrs.frozen
class CommandProfile:
    """How one command looks on the wire under a profile.

    Attributes:
        routine: the KRL routine name (key into :data:`COMMANDS`).
        code: the command code, first field of request and reply.
        success: the status code of a successful reply.
        request: request field names in wire order (a subset of the spec's params).
        reply: output names a success reply carries after the status, in wire order.
    """

    routine: str
    code: int
    success: int
    request: tuple[str, ...]
    reply: tuple[str, ...]

    @property
    def spec(self) -> CommandSpec:
        """The fixed :class:`CommandSpec` of this command."""
        return COMMANDS[self.routine]


def _check_terminator(name: str, value: object, source: str) -> bytes:
    if not isinstance(value, str) or not value or len(value) > 4 or set(value) - _TERMINATOR_CHARS:
        hint = ""
        if isinstance(value, str) and "\\" in value:
            # TOML 'single quotes' keep backslashes: '\r\n' is four characters, not CR LF.
            hint = ' (write it in double quotes, e.g. "\\r\\n": single quotes keep backslashes)'
        elif isinstance(value, str) and value.strip().upper() in _TERMINATOR_NAMES:
            hint = f' (write "{_TERMINATOR_NAMES[value.strip().upper()]}")'
        raise ConfigError(
            f"{source}: {name}={value!r} is a bad terminator: it must be 1..4 characters, "
            f"each CR (\\r) or LF (\\n){hint}"
        )
    return value.encode("ascii")


_TERMINATOR_NAMES = {"CRLF": "\\r\\n", "CR": "\\r", "LF": "\\n"}


def _unknown_command(routine: str) -> str:
    """A hint for a command table named by code or with the wrong case."""
    for known in COMMANDS:
        if known.lower() == routine.lower():
            return f" (did you mean [commands.{known}]? names are case-sensitive)"
    codes = {str(code): r for r, (code, _) in _DEFAULT_CODES.items()}
    if routine in codes:
        return f" (tables are named by KRL routine: code {routine} is [commands.{codes[routine]}])"
    return ""


@attrs.frozen
class WireProfile:
    """The complete wire profile: terminators and one :class:`CommandProfile` per command.

    Attributes:
        request_terminator: bytes that end a request line (default CR LF, *assumed*).
        reply_terminator: bytes a server (the emulator) ends a reply with.
        commands: routine name -> :class:`CommandProfile`.
        source: where it came from (``"default"`` or a file path), for messages.
    """

    request_terminator: bytes
    reply_terminator: bytes
    commands: Mapping[str, CommandProfile]
    source: str = attrs.field(default="default", eq=False)
    by_code: Mapping[int, CommandProfile] = attrs.field(init=False, eq=False, repr=False)

    def __attrs_post_init__(self) -> None:
        by_code: dict[int, CommandProfile] = {}
        for command in self.commands.values():
            if command.code in by_code:
                raise ConfigError(
                    f"{self.source}: commands {by_code[command.code].routine} and "
                    f"{command.routine} both use code {command.code}"
                )
            by_code[command.code] = command
        object.__setattr__(self, "by_code", MappingProxyType(by_code))

    def __getitem__(self, routine: str) -> CommandProfile:
        return self.commands[routine]

    def to_toml(self) -> str:
        """Render the profile as the TOML file a user edits (round-trips through load)."""
        lines = [
            "# mmkuka wire profile: how each KRL routine looks on the wire.",
            "# Edit and load with profile=PATH (or --profile PATH); unlisted keys keep defaults.",
            f'request_terminator = "{_escape(self.request_terminator)}"',
            f'reply_terminator = "{_escape(self.reply_terminator)}"',
        ]
        for command in self.commands.values():
            spec = command.spec
            lines += [
                "",
                f"[commands.{command.routine}]",
                f"code = {command.code}",
                f"success = {command.success}",
                f"# request fields available: {', '.join(spec.params)}",
                f"request = [{', '.join(_quote(n) for n in command.request)}]",
                f"# reply outputs available: {', '.join(spec.outputs) or '(none)'}"
                f"; unnamed fields: {', '.join(UNNAMED_FIELDS)}",
                f"reply = [{', '.join(_quote(n) for n in command.reply)}]",
            ]
        return "\n".join(lines) + "\n"


def _escape(data: bytes) -> str:
    return data.decode("ascii").replace("\r", "\\r").replace("\n", "\\n")


def _quote(name: str) -> str:
    return f'"{name}"'


# -- unnamed reply fields ---------------------------------------------------------------
# A real cell's reply may carry a field no KRL output reads (e.g. a second field after
# 801's Continuous_Mode). `reply` lists such a field by its kind; the client checks it
# against the kind and drops it, the emulator writes the kind's zero (0, 0.000000, "").


@attrs.frozen
class _AnyText(f.Field):
    """Any field text: an unnamed reply field that is neither an integer nor a number."""

    def validate(self, name: str, value: object) -> str:
        if not isinstance(value, str):
            raise InvalidArgument(name, value, f"must be a str, {self.rule}")
        return str.__str__(value)

    def parse(self, text: str) -> str:
        return text

    def format(self, value: f.FieldValue) -> str:
        return str(value)

    @property
    def default(self) -> str:
        return ""


UNNAMED_FIELDS: Mapping[str, f.Field] = MappingProxyType(
    {
        "_int": f.KRL_INT,
        "_float": f.REAL,
        "_text": _AnyText("any text (an unnamed field)"),
    }
)
"""Names usable in a command's ``reply`` for a field no KRL output reads, by kind.

Unlike output names they may be listed more than once.
"""


def reply_field(spec: CommandSpec, name: str) -> f.Field:
    """The rule of a ``reply`` entry: one of ``spec``'s outputs, or an unnamed kind."""
    unnamed = UNNAMED_FIELDS.get(name)
    return unnamed if unnamed is not None else spec.outputs[name]


def _reply_names(value: object, spec: CommandSpec, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: must be a list of reply output names")
    named = [name for name in value if name not in UNNAMED_FIELDS]
    _names(named, {**spec.outputs, **UNNAMED_FIELDS}, where, "reply output")
    return tuple(value)


_DEFAULT_CODES = {
    "MSR_SW_PROJ": (800, 8105),
    "MSR_Start_Measure": (801, 8100),
    "MSR_Measure_Feature": (802, 8101),
    "MSR_End_Measure": (803, 8102),
    "MSR_Set_Piece_Info": (804, 8103),
    "MSR_View_Piece_Data": (805, 8104),
    "MM_Calib": (701, 7101),
}


_OPT_IN: Mapping[str, tuple[str, ...]] = {"MM_Calib": ("E1",)}


def _default_profile() -> WireProfile:
    commands = {}
    for routine, spec in COMMANDS.items():
        code, success = _DEFAULT_CODES[routine]
        # Every field the spec has, in spec order, except what is opt-in: E1 on 701
        # (no source shows it on the wire; list it in the profile to send it).
        request = tuple(n for n in spec.params if n not in _OPT_IN.get(routine, ()))
        reply = tuple(spec.outputs)
        commands[routine] = CommandProfile(routine, code, success, request, reply)
    return WireProfile(b"\r\n", b"\r\n", MappingProxyType(commands))


DEFAULT_PROFILE: WireProfile = _default_profile()
"""The default wire profile: what mmkuka speaks unless told otherwise."""

_TOP_KEYS = frozenset({"request_terminator", "reply_terminator", "commands"})
_COMMAND_KEYS = frozenset({"code", "success", "request", "reply"})


def _names(value: object, allowed: Mapping[str, object], where: str, kind: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: must be a list of {kind} names")
    for name in value:
        if name not in allowed:
            raise ConfigError(
                f"{where}: unknown field {name!r}; available: {', '.join(allowed) or '(none)'}"
            )
    if len(set(value)) != len(value):
        raise ConfigError(f"{where}: a field is listed twice in {value!r}")
    return tuple(value)


def _code(value: object, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 99999:
        raise ConfigError(f"{where}: {value!r} must be an integer 0..99999")
    return value


def profile_from_mapping(
    data: Mapping[str, Any], *, source: str = "<mapping>", base: WireProfile = DEFAULT_PROFILE
) -> WireProfile:
    """Build a profile from parsed TOML: every key given overrides ``base``.

    Raises:
        ConfigError: unknown key or command, unknown field, bad terminator, bad code.
    """
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(
            f"{source}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_TOP_KEYS)}"
        )
    request_term = base.request_terminator
    reply_term = base.reply_terminator
    if "request_terminator" in data:
        request_term = _check_terminator("request_terminator", data["request_terminator"], source)
    if "reply_terminator" in data:
        reply_term = _check_terminator("reply_terminator", data["reply_terminator"], source)
    commands = dict(base.commands)
    overrides = data.get("commands", {})
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"{source}: [commands] must be a table")
    for routine, table in overrides.items():
        where = f"{source}: [commands.{routine}]"
        if routine not in COMMANDS:
            raise ConfigError(
                f"{where}: unknown command{_unknown_command(str(routine))}; "
                f"known: {', '.join(COMMANDS)}"
            )
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where}: must be a table")
        bad = set(table) - _COMMAND_KEYS
        if bad:
            raise ConfigError(
                f"{where}: unknown key(s) {sorted(bad)}; allowed: {sorted(_COMMAND_KEYS)}"
            )
        spec, current = COMMANDS[routine], commands[routine]
        commands[routine] = CommandProfile(
            routine,
            _code(table["code"], f"{where} code") if "code" in table else current.code,
            _code(table["success"], f"{where} success") if "success" in table else current.success,
            _names(table["request"], spec.params, f"{where} request", "request field")
            if "request" in table
            else current.request,
            _reply_names(table["reply"], spec, f"{where} reply")
            if "reply" in table
            else current.reply,
        )
    return WireProfile(request_term, reply_term, MappingProxyType(commands), source=source)


def load_profile(path: str | os.PathLike[str] | WireProfile | None) -> WireProfile:
    """Load a profile override from a TOML file (``None`` gives the default).

    Raises:
        ConfigError: unreadable file, invalid TOML, or any rule of
            :func:`profile_from_mapping`.
    """
    if path is None:
        return DEFAULT_PROFILE
    if isinstance(path, WireProfile):
        return path
    source = os.fspath(path)
    data = read_toml(source, what="wire profile", max_bytes=MAX_PROFILE_BYTES)
    return profile_from_mapping(data, source=source)
