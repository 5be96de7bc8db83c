"""What a KRL program can call besides its own routines, and the system variables.

* the Mech-Mind routines (:data:`MECH_MIND`), run through mmkuka's KRL layer with KRL
  OUT semantics: IN parameters first, OUT parameters last, written back into the
  program's variables;
* the message routines (:data:`MESSAGES`), printed;
* the built-in functions (:data:`FUNCTIONS`);
* the system variables (:data:`SYSTEM_VARIABLES`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import attrs

from mmkuka.krl_program._errors import KrlTypeError, KrlZeroDivisionError
from mmkuka.krl_program._types import Fault, KrlArray, check_int, kind_of

__all__ = [
    "FUNCTIONS",
    "MECH_MIND",
    "MESSAGES",
    "SIGNAL_SIZE",
    "SYSTEM_VARIABLES",
    "Builtin",
    "RoutineParam",
    "RoutineSpec",
]

SIGNAL_SIZE = 4096
"""``$FLAG``, ``$IN`` and ``$OUT`` are numbered 1..4096."""


@attrs.frozen
class RoutineParam:
    """One parameter: ``kind`` is INT, REAL, STRING or INT_ARRAY; ``out`` for OUT."""

    name: str
    kind: str
    out: bool = False


@attrs.frozen
class RoutineSpec:
    """A routine the program calls as a statement; the last ``optional`` params may be left out."""

    name: str
    params: tuple[RoutineParam, ...]
    optional: int = 0

    @property
    def arity(self) -> tuple[int, int]:
        return len(self.params) - self.optional, len(self.params)

    def signature(self) -> str:
        parts = [
            f"{p.name}{'[]' if p.kind == 'INT_ARRAY' else ''}:{'OUT' if p.out else 'IN'}"
            for p in self.params
        ]
        return f"{self.name}({','.join(parts)})"


def _in(name: str, kind: str = "INT") -> RoutineParam:
    return RoutineParam(name, kind)


def _out(name: str, kind: str = "INT") -> RoutineParam:
    return RoutineParam(name, kind, out=True)


_CUSTOMS = tuple(_in(f"Custom_int{i}") for i in range(1, 9))

MECH_MIND: dict[str, RoutineSpec] = {
    spec.name.upper(): spec
    for spec in (
        RoutineSpec(
            "MM_Init_Socket",
            (
                _in("XML_Name", "STRING"),
                _in("Alive_Flag"),
                _in("Recv_Flag"),
                _in("Time_Out", "REAL"),
            ),
        ),
        RoutineSpec("MSR_SW_PROJ", (_in("Robot_Id"), _in("Job"), _out("MSR_Status"))),
        RoutineSpec(
            "MSR_Start_Measure",
            (
                _in("RobotID"),
                _in("Piece_Name", "STRING"),
                _in("Piece_SN", "STRING"),
                _in("Qc_Mode"),
                *_CUSTOMS,
                _out("MSR_Continuous_Mode"),
                _out("MSR_Status"),
            ),
        ),
        RoutineSpec("MSR_Measure_Feature", (_in("RobotID"), _in("Index_Num"), _out("MSR_Status"))),
        RoutineSpec(
            "MSR_End_Measure",
            (_in("Robot_ID"), _out("Judge"), _out("Failed_Count", "INT_ARRAY"), _out("MSR_Status")),
        ),
        RoutineSpec(
            "MSR_Set_Piece_Info", (_in("Robot_Id"), _in("Piece_Sn", "STRING"), _out("MSR_Status"))
        ),
        RoutineSpec(
            "MSR_View_Piece_Data", (_in("Robot_Id"), _in("Piece_Sn", "STRING"), _out("MSR_Status"))
        ),
        RoutineSpec(
            "MM_Calib",
            (
                _in("Move_Type"),
                _in("Pos_Jps"),
                _in("Wait_time", "REAL"),
                _in("Ext", "REAL"),
                _out("TOP_Status"),
            ),
            optional=1,
        ),
    )
}
"""The Mech-Mind routines by upper-case name (signatures as in the vendor's page)."""

MESSAGES: dict[str, RoutineSpec] = {
    spec.name.upper(): spec
    for spec in (
        RoutineSpec(
            name, (_in("Msg_Txt", "STRING"), _in("Msg_Module", "STRING"), _in("Msg_Nr")), optional=2
        )
        for name in ("MsgNotify", "MsgState", "MsgQuit")
    )
}
"""KUKA's message routines that mmkuka run prints (text, optional module and number)."""


@attrs.frozen
class Builtin:
    """A built-in function: its name, arity and implementation on evaluated arguments.

    ``out_first`` marks the string functions whose first argument is a CHAR array
    passed by reference (``StrAdd(Sn[], "01")``).
    """

    name: str
    arity: int
    impl: Callable[..., Any]
    result: str
    out_first: bool = False


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise Fault(KrlTypeError, f"{name} takes a number, not {kind_of(value)}")
    return float(value)


def _abs(x: Any) -> Any:
    if isinstance(x, int) and not isinstance(x, bool):
        return check_int(abs(x))
    return abs(_number("ABS", x))


def _sqrt(x: Any) -> float:
    value = _number("SQRT", x)
    if value < 0:
        raise Fault(KrlTypeError, f"SQRT of a negative number ({value:g})")
    return math.sqrt(value)


def _trig(name: str, fn: Callable[[float], float]) -> Callable[[Any], float]:
    def impl(x: Any) -> float:
        return fn(math.radians(_number(name, x)))

    return impl


def _acos(x: Any) -> float:
    value = _number("ACOS", x)
    if not -1.0 <= value <= 1.0:
        raise Fault(KrlTypeError, f"ACOS of {value:g}: outside -1..1")
    return math.degrees(math.acos(value))


def _atan2(y: Any, x: Any) -> float:
    yv, xv = _number("ATAN2", y), _number("ATAN2", x)
    if yv == 0 and xv == 0:
        raise Fault(KrlZeroDivisionError, "ATAN2(0, 0) is undefined")
    return math.degrees(math.atan2(yv, xv))


def _tan(x: Any) -> float:
    value = _number("TAN", x)
    if math.isclose(math.fmod(abs(value), 180.0), 90.0):
        raise Fault(KrlZeroDivisionError, f"TAN({value:g}) is undefined")
    return math.tan(math.radians(value))


def _text(name: str, value: Any) -> str:
    if isinstance(value, KrlArray) and value.type_name == "CHAR":
        return value.text()
    if isinstance(value, str):
        return value
    raise Fault(KrlTypeError, f"{name} takes a CHAR array or a string, not {kind_of(value)}")


def _chars(name: str, value: Any) -> KrlArray:
    if isinstance(value, KrlArray) and value.type_name == "CHAR" and len(value.dims) == 1:
        return value
    raise Fault(
        KrlTypeError, f"{name}'s first argument is a CHAR array (name[]), not {kind_of(value)}"
    )


def _str_len(s: Any) -> int:
    return len(_text("StrLen", s))


def _str_clear(s: Any) -> bool:
    target = _chars("StrClear", s)
    target.set_text("")
    return True


def _str_add(s: Any, extra: Any) -> int:
    target = _chars("StrAdd", s)
    text = target.text() + _text("StrAdd", extra)
    target.set_text(text)
    return len(text)


def _str_copy(s: Any, source: Any) -> bool:
    target = _chars("StrCopy", s)
    target.set_text(_text("StrCopy", source))
    return True


def _str_comp(a: Any, b: Any, case_sensitive: Any) -> bool:
    if not isinstance(case_sensitive, bool):
        raise Fault(
            KrlTypeError, f"StrComp's third argument is BOOL, not {kind_of(case_sensitive)}"
        )
    left, right = _text("StrComp", a), _text("StrComp", b)
    return left == right if case_sensitive else left.upper() == right.upper()


FUNCTIONS: dict[str, Builtin] = {
    b.name.upper(): b
    for b in (
        Builtin("ABS", 1, _abs, "number"),
        Builtin("SQRT", 1, _sqrt, "REAL"),
        Builtin("SIN", 1, _trig("SIN", math.sin), "REAL"),
        Builtin("COS", 1, _trig("COS", math.cos), "REAL"),
        Builtin("TAN", 1, _tan, "REAL"),
        Builtin("ACOS", 1, _acos, "REAL"),
        Builtin("ATAN2", 2, _atan2, "REAL"),
        Builtin("StrLen", 1, _str_len, "INT"),
        Builtin("StrClear", 1, _str_clear, "BOOL", out_first=True),
        Builtin("StrAdd", 2, _str_add, "INT", out_first=True),
        Builtin("StrCopy", 2, _str_copy, "BOOL", out_first=True),
        Builtin("StrComp", 3, _str_comp, "BOOL"),
    )
}
"""Built-in functions by upper-case name; angles in degrees, as in KRL."""

SYSTEM_VARIABLES: dict[str, tuple[str, bool, bool]] = {
    "$FLAG": ("BOOL", True, True),
    "$IN": ("BOOL", True, False),
    "$OUT": ("BOOL", True, True),
    "$POS_ACT": ("E6POS", False, False),
    "$AXIS_ACT": ("E6AXIS", False, False),
}
"""The system variables mmkuka run has: (type, indexed 1..4096, writable)."""
