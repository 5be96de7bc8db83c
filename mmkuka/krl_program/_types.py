"""KRL data types and values: INT, REAL, BOOL, CHAR, arrays and the motion structures.

Values at run time are plain Python objects where KRL has a plain value (``int``,
``float``, ``bool``, a one-character ``str`` for a CHAR), :class:`KrlArray` and
:class:`KrlStruct` for arrays and structures, :class:`KrlEnum` for ``#NAME`` and
:class:`AggregateValue` for an evaluated ``{X 10, Y 20}``. ``None`` in a variable,
element or member means "no value yet": KRL stops a program that reads one.

Conversions follow KRL: an INT goes into a REAL; a REAL into an INT is rounded half
away from zero; BOOL, CHAR and numbers never convert into each other; a string
literal goes into a CHAR array; a structure goes into another of the same family
(POS/E6POS/FRAME, AXIS/E6AXIS), component by component.

Faults are raised as :class:`Fault` (an error class and a message); the interpreter
adds the file and line.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any

import attrs

from mmkuka.krl_program._errors import (
    KrlIndexError,
    KrlOverflowError,
    KrlRuntimeError,
    KrlTypeError,
    KrlUninitializedError,
)

__all__ = [
    "AXIS_TYPES",
    "CARTESIAN_TYPES",
    "INT_MAX",
    "INT_MIN",
    "SCALAR_TYPES",
    "STRUCT_MEMBERS",
    "AggregateValue",
    "Fault",
    "KrlArray",
    "KrlEnum",
    "KrlStruct",
    "KrlType",
    "Variable",
    "check_int",
    "coerce",
    "format_value",
    "kind_of",
    "new_value",
    "to_python",
]

INT_MIN = -(2**31)
INT_MAX = 2**31 - 1
MAX_ARRAY_ELEMENTS = 100_000
"""Most elements one array may hold (a guard against ``DECL INT a[99999,99999]``)."""

SCALAR_TYPES = ("INT", "REAL", "BOOL", "CHAR")

_POSE = tuple((m, "REAL") for m in ("X", "Y", "Z", "A", "B", "C"))
_AXES = tuple((f"A{i}", "REAL") for i in range(1, 7))
_EXTERNAL = tuple((f"E{i}", "REAL") for i in range(1, 7))
STRUCT_MEMBERS: dict[str, tuple[tuple[str, str], ...]] = {
    "FRAME": _POSE,
    "POS": (*_POSE, ("S", "INT"), ("T", "INT")),
    "E6POS": (*_POSE, ("S", "INT"), ("T", "INT"), *_EXTERNAL),
    "AXIS": _AXES,
    "E6AXIS": (*_AXES, *_EXTERNAL),
}
"""The components of each structure type, in KRL order, with their types."""

CARTESIAN_TYPES = frozenset({"FRAME", "POS", "E6POS"})
AXIS_TYPES = frozenset({"AXIS", "E6AXIS"})
_MEMBER_TYPES = {t: dict(m) for t, m in STRUCT_MEMBERS.items()}


class Fault(Exception):
    """A run-time fault without a position; the interpreter turns it into ``cls``."""

    def __init__(self, cls: type[KrlRuntimeError], message: str) -> None:
        self.cls = cls
        self.message = message
        super().__init__(message)


@attrs.frozen
class KrlType:
    """A declared type: ``name`` (INT, REAL, BOOL, CHAR or a structure) and array sizes.

    ``dims`` is ``()`` for a scalar; an array parameter declared ``x[]`` has
    ``open=True`` and takes the sizes of its argument.
    """

    name: str
    dims: tuple[int, ...] = ()
    open: bool = False

    @property
    def is_array(self) -> bool:
        return bool(self.dims) or self.open

    @property
    def element(self) -> KrlType:
        return KrlType(self.name)

    def __str__(self) -> str:
        if self.open:
            return f"{self.name}[]"
        if self.dims:
            return f"{self.name}[{','.join(str(d) for d in self.dims)}]"
        return self.name


@attrs.frozen
class KrlEnum:
    """An enumeration value such as ``#BASE`` (``name`` upper-case, without ``#``)."""

    name: str

    def __str__(self) -> str:
        return f"#{self.name}"


@attrs.frozen
class AggregateValue:
    """An evaluated aggregate: the components it names (upper-case) and their values."""

    type_name: str | None
    items: tuple[tuple[str, Any], ...]


class KrlStruct:
    """A POS, E6POS, FRAME, AXIS or E6AXIS value; a component is None until given."""

    __slots__ = ("type_name", "values")

    def __init__(self, type_name: str, values: Mapping[str, Any] | None = None) -> None:
        self.type_name = type_name
        self.values: dict[str, Any] = {m: None for m, _ in STRUCT_MEMBERS[type_name]}
        if values:
            self.values.update(values)

    def copy(self) -> KrlStruct:
        return KrlStruct(self.type_name, self.values)

    def __repr__(self) -> str:
        return f"KrlStruct({self.type_name}, {format_value(self)})"


class KrlArray:
    """A KRL array: row-major elements, 1-based indices, at most three dimensions."""

    __slots__ = ("data", "dims", "type_name")

    def __init__(self, type_name: str, dims: tuple[int, ...]) -> None:
        self.type_name = type_name
        self.dims = dims
        size = math.prod(dims)
        if type_name in STRUCT_MEMBERS:
            self.data: list[Any] = [KrlStruct(type_name) for _ in range(size)]
        else:
            self.data = [None] * size

    def offset(self, indices: tuple[int, ...]) -> int:
        """The flat position of ``indices`` (1-based), or a Fault naming the bad one."""
        if len(indices) != len(self.dims):
            raise Fault(
                KrlIndexError,
                f"{len(indices)} index(es) for an array of {len(self.dims)} dimension(s)",
            )
        flat = 0
        for index, size in zip(indices, self.dims, strict=True):
            if not 1 <= index <= size:
                raise Fault(KrlIndexError, f"index {index} is outside 1..{size}")
            flat = flat * size + index - 1
        return flat

    def text(self) -> str:
        """A CHAR array as a string: its characters up to the first unset or NUL one."""
        chars: list[str] = []
        for c in self.data:
            if c is None or c == "\0":
                break
            chars.append(c)
        return "".join(chars)

    def set_text(self, text: str) -> None:
        """Store a string in a CHAR array; the rest of the array is cleared."""
        if self.type_name != "CHAR" or len(self.dims) != 1:
            raise Fault(KrlTypeError, f"a string goes into a CHAR array, not {self.describe()}")
        if len(text) > self.dims[0]:
            raise Fault(
                KrlIndexError,
                f"the string {text!r} has {len(text)} characters; the array holds {self.dims[0]}",
            )
        self.data[:] = [*text, *([None] * (self.dims[0] - len(text)))]

    def describe(self) -> str:
        return f"{self.type_name}[{','.join(str(d) for d in self.dims)}]"

    def __repr__(self) -> str:
        return f"KrlArray({self.describe()})"


class Variable:
    """A named storage place: a declared variable, or an alias an OUT parameter gets.

    ``value`` is the Python value (None = no value yet); arrays and structures hold
    their container, which is never None.
    """

    __slots__ = ("name", "type", "value")

    def __init__(self, name: str, type_: KrlType, value: Any = None) -> None:
        self.name = name
        self.type = type_
        self.value = value

    def get(self) -> Any:
        if self.value is None:
            raise Fault(KrlUninitializedError, f"{self.name} has no value yet")
        return self.value

    def set(self, value: Any) -> None:
        self.value = assign(self.type, self.value, value, self.name)


def new_value(type_: KrlType) -> Any:
    """The initial value of a new variable: a container for arrays and structures."""
    if type_.dims:
        if math.prod(type_.dims) > MAX_ARRAY_ELEMENTS:
            raise Fault(
                KrlOverflowError,
                f"array {type_} has more than {MAX_ARRAY_ELEMENTS} elements",
            )
        return KrlArray(type_.name, type_.dims)
    if type_.name in STRUCT_MEMBERS:
        return KrlStruct(type_.name)
    return None


def kind_of(value: Any) -> str:
    """The KRL name of a value's type, for messages."""
    if isinstance(value, bool):
        return "BOOL"
    if isinstance(value, int):
        return "INT"
    if isinstance(value, float):
        return "REAL"
    if isinstance(value, str):
        return "CHAR" if len(value) == 1 else "a string"
    if isinstance(value, KrlStruct):
        return value.type_name
    if isinstance(value, KrlArray):
        return f"an array {value.describe()}"
    if isinstance(value, KrlEnum):
        return "an enum value"
    if isinstance(value, AggregateValue):
        return "an aggregate"
    return type(value).__name__


def check_int(value: int) -> int:
    """An INT result, or a Fault outside -2147483648..2147483647."""
    if not INT_MIN <= value <= INT_MAX:
        raise Fault(KrlOverflowError, f"INT overflow: {value} is outside {INT_MIN}..{INT_MAX}")
    return value


def _round_half_away(value: float) -> int:
    if not math.isfinite(value):
        raise Fault(KrlOverflowError, f"{value} does not fit an INT")
    return check_int(math.floor(abs(value) + 0.5) * (1 if value >= 0 else -1))


def coerce(name: str, value: Any, what: str) -> Any:
    """Convert ``value`` for a scalar of type ``name`` (INT, REAL, BOOL, CHAR)."""
    if name == "INT":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise Fault(KrlTypeError, f"{what} is INT; {kind_of(value)} does not go into it")
        return check_int(value) if isinstance(value, int) else _round_half_away(value)
    if name == "REAL":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise Fault(KrlTypeError, f"{what} is REAL; {kind_of(value)} does not go into it")
        return float(value)
    if name == "BOOL":
        if not isinstance(value, bool):
            raise Fault(KrlTypeError, f"{what} is BOOL; {kind_of(value)} does not go into it")
        return value
    if name == "CHAR":
        if not isinstance(value, str) or len(value) != 1:
            raise Fault(KrlTypeError, f"{what} is CHAR; {kind_of(value)} does not go into it")
        return value
    raise Fault(KrlTypeError, f"{what} is {name}; {kind_of(value)} does not go into it")


def _same_family(a: str, b: str) -> bool:
    return (a in CARTESIAN_TYPES and b in CARTESIAN_TYPES) or (a in AXIS_TYPES and b in AXIS_TYPES)


def update_struct(target: KrlStruct, value: Any, what: str) -> None:
    """Assign a structure or an aggregate into ``target`` component by component.

    Components the source does not have (or has no value for) keep their value: a
    partial aggregate changes only what it names.
    """
    members = _MEMBER_TYPES[target.type_name]
    if isinstance(value, KrlStruct):
        if not _same_family(target.type_name, value.type_name):
            raise Fault(
                KrlTypeError, f"{what} is {target.type_name}; {value.type_name} does not go into it"
            )
        items: tuple[tuple[str, Any], ...] = tuple(value.values.items())
    elif isinstance(value, AggregateValue):
        if value.type_name is not None and not _same_family(target.type_name, value.type_name):
            raise Fault(
                KrlTypeError,
                f"{what} is {target.type_name}; a {value.type_name} aggregate does not go into it",
            )
        for member, _ in value.items:
            if member not in members:
                raise Fault(KrlTypeError, f"{target.type_name} has no component {member}")
        items = value.items
    else:
        raise Fault(
            KrlTypeError, f"{what} is {target.type_name}; {kind_of(value)} does not go into it"
        )
    for member, component in items:
        if member in members and component is not None:
            target.values[member] = coerce(members[member], component, f"{what}.{member}")


def assign(type_: KrlType, current: Any, value: Any, what: str) -> Any:
    """The new content of a place of ``type_`` after ``place = value``."""
    if type_.is_array:
        if isinstance(value, str) and isinstance(current, KrlArray):
            current.set_text(value)
            return current
        raise Fault(
            KrlTypeError, f"{what} is an array {type_}; {kind_of(value)} does not go into it"
        )
    if type_.name in STRUCT_MEMBERS:
        target = current if isinstance(current, KrlStruct) else KrlStruct(type_.name)
        update_struct(target, value, what)
        return target
    return coerce(type_.name, value, what)


def format_value(value: Any) -> str:
    """A value as KRL shows it: ``12``, ``1.5``, ``TRUE``, ``"A"``, ``{X 10.0, Y 20.0}``."""
    if value is None:
        return "(no value)"
    if isinstance(value, bool):
        return "TRUE" if value else "FALSE"
    if isinstance(value, float):
        return f"{value:g}" if abs(value) < 1e15 else repr(value)
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, KrlStruct):
        inner = ", ".join(
            f"{m} {format_value(v)}" for m, v in value.values.items() if v is not None
        )
        return "{" + inner + "}"
    if isinstance(value, KrlArray):
        if value.type_name == "CHAR" and len(value.dims) == 1:
            return f'"{value.text()}"'
        return "[" + ", ".join(format_value(v) for v in value.data) + "]"
    if isinstance(value, AggregateValue):
        return "{" + ", ".join(f"{m} {format_value(v)}" for m, v in value.items) + "}"
    return str(value)


def to_python(value: Any) -> Any:
    """A KRL value as plain Python data.

    INT, REAL, BOOL and CHAR as ``int``, ``float``, ``bool``, ``str``; a CHAR array
    as its string; other arrays as tuples (nested per dimension, ``None`` for unset
    elements); a structure as a dict of its components (``None`` where unset).
    """
    if isinstance(value, KrlStruct):
        return dict(value.values)
    if isinstance(value, KrlArray):
        if value.type_name == "CHAR" and len(value.dims) == 1:
            return value.text()
        items = [to_python(v) for v in value.data]
        for size in reversed(value.dims[1:]):
            items = [tuple(items[i : i + size]) for i in range(0, len(items), size)]
        return tuple(items)
    if isinstance(value, KrlEnum):
        return str(value)
    return value


def iter_members(type_name: str) -> Iterator[tuple[str, str]]:
    """The components of a structure type with their types."""
    return iter(STRUCT_MEMBERS[type_name])
