"""The tree-walking interpreter: runs a checked :class:`~mmkuka.krl_program._program.Program`.

One statement at a time, like the controller in its step view: each statement
counts one step (a loop's header counts once per pass), is reported to the observer
with its line, and checks the stop request first, so Ctrl-C and ``--max-steps``
stop the program *between* statements, never in the middle of a routine.

Control flow that leaves a block (``EXIT``, ``RETURN``, ``GOTO``, ``HALT``) is an
internal exception caught where it lands: the loop, the call, the block that holds
the label, the run.

A fault (undeclared name, type mismatch, index out of range, division by zero ...)
becomes a :class:`~mmkuka.krl_program.KrlRuntimeError` naming the file and line of
the statement; the run stops there and sends nothing more.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from mmkuka import (
    CalibrationPoint,
    CalibrationStep,
    ConfigError,
    Flags,
    InvalidArgument,
    Joints,
    KrlSession,
    MoveError,
    MoveKind,
    Pose,
    RobotMotion,
    describe,
)
from mmkuka.krl_program import _ast as ast
from mmkuka.krl_program._errors import (
    KrlArgumentError,
    KrlIndexError,
    KrlNameError,
    KrlOverflowError,
    KrlRuntimeError,
    KrlTypeError,
    KrlUninitializedError,
    KrlWaitTimeout,
    KrlZeroDivisionError,
)
from mmkuka.krl_program._events import (
    CalibrationEvent,
    Event,
    LineEvent,
    Message,
    MessageEvent,
    MotionEvent,
    MotionRecord,
    PendingAction,
    RoutineCall,
    RoutineEvent,
    SessionEvent,
)
from mmkuka.krl_program._program import Program
from mmkuka.krl_program._routines import (
    FUNCTIONS,
    MECH_MIND,
    MESSAGES,
    SIGNAL_SIZE,
    RoutineParam,
    RoutineSpec,
)
from mmkuka.krl_program._types import (
    CARTESIAN_TYPES,
    STRUCT_MEMBERS,
    AggregateValue,
    Fault,
    KrlArray,
    KrlEnum,
    KrlStruct,
    KrlType,
    Variable,
    assign,
    check_int,
    coerce,
    format_value,
    kind_of,
    new_value,
)

__all__ = ["MAX_CALL_DEPTH", "Interpreter", "SessionOpener", "Signals"]

log = logging.getLogger("mmkuka.krl_program")

MAX_CALL_DEPTH = 50
"""Most routine calls active at once (recursion is allowed, up to this)."""

SessionOpener = Callable[[str, int, int, float], tuple[KrlSession, str]]
"""``open(XML_Name, Alive_Flag, Recv_Flag, Time_Out) -> (session, origin)`` for MM_Init_Socket."""


class Signals:
    """The program's ``$IN[1..4096]``, ``$OUT[1..4096]`` and ``$FLAG[1..4096]``.

    Each is a :class:`mmkuka.Flags` (1-based, thread-safe): set inputs before the run
    (``--set '$IN[3]=TRUE'``), or from another thread while the program waits in
    ``WAIT FOR``. ``$FLAG`` numbers that ``MM_Init_Socket`` names as its alive and
    receive flags read the session's flags instead.

    Args:
        inputs, outputs, flags: numbers that start TRUE.
    """

    def __init__(
        self, inputs: Iterable[int] = (), outputs: Iterable[int] = (), flags: Iterable[int] = ()
    ) -> None:
        self.inputs = Flags()
        self.outputs = Flags()
        self.flags = Flags()
        for bank, numbers in ((self.inputs, inputs), (self.outputs, outputs), (self.flags, flags)):
            for n in numbers:
                bank[n] = True

    @staticmethod
    def on(bank: Flags) -> tuple[int, ...]:
        """The numbers of ``bank`` that are TRUE."""
        return tuple(n for n in range(1, SIGNAL_SIZE + 1) if bank[n])

    def __repr__(self) -> str:
        return (
            f"Signals(inputs={self.on(self.inputs)}, outputs={self.on(self.outputs)}, "
            f"flags={self.on(self.flags)})"
        )


class _Halt(Exception):
    def __init__(self, line: int) -> None:
        self.line = line


class _Stop(Exception):
    """Stopped from outside (Ctrl-C, the step prompt) or by --max-steps."""

    def __init__(self, reason: str, max_steps: bool = False) -> None:
        self.reason = reason
        self.max_steps = max_steps


class _Goto(Exception):
    def __init__(self, key: str) -> None:
        self.key = key


class _Exit(Exception):
    pass


class _Return(Exception):
    def __init__(self, value: Any) -> None:
        self.value = value


class _Frame:
    __slots__ = ("routine", "vars")

    def __init__(self, routine: ast.Routine | None, variables: dict[str, Any]) -> None:
        self.routine = routine
        self.vars = variables


class _Element:
    """An array element as a place (an OUT argument, an assignment's target)."""

    __slots__ = ("array", "name", "offset", "type")

    def __init__(self, array: KrlArray, offset: int, name: str) -> None:
        self.array, self.offset, self.name = array, offset, name
        self.type = KrlType(array.type_name)

    @property
    def value(self) -> Any:
        return self.array.data[self.offset]

    def get(self) -> Any:
        value = self.array.data[self.offset]
        if value is None:
            raise Fault(KrlUninitializedError, f"{self.name} has no value yet")
        return value

    def set(self, value: Any) -> None:
        data = self.array.data
        data[self.offset] = assign(self.type, data[self.offset], value, self.name)


class _Component:
    """A structure's component (``P1.X``) as a place."""

    __slots__ = ("member", "name", "struct", "type")

    def __init__(self, struct: KrlStruct, member: str, name: str) -> None:
        self.struct, self.member, self.name = struct, member, name
        self.type = KrlType(dict(STRUCT_MEMBERS[struct.type_name])[member])

    @property
    def value(self) -> Any:
        return self.struct.values[self.member]

    def get(self) -> Any:
        value = self.struct.values[self.member]
        if value is None:
            raise Fault(KrlUninitializedError, f"{self.name} has no value yet")
        return value

    def set(self, value: Any) -> None:
        self.struct.values[self.member] = coerce(self.type.name, value, self.name)


class _Signal:
    """``$IN[n]``, ``$OUT[n]`` or ``$FLAG[n]`` as a place."""

    __slots__ = ("bank", "index", "name", "type", "writable")

    def __init__(self, bank: Flags, index: int, name: str, writable: bool) -> None:
        self.bank, self.index, self.name, self.writable = bank, index, name, writable
        self.type = KrlType("BOOL")

    @property
    def value(self) -> bool:
        return self.bank[self.index]

    def get(self) -> bool:
        return self.bank[self.index]

    def set(self, value: Any) -> None:
        if not self.writable:
            raise Fault(KrlTypeError, f"{self.name} is read-only")
        self.bank[self.index] = coerce("BOOL", value, self.name)


Place = Variable | _Element | _Component | _Signal


def _int_div(a: int, b: int) -> int:
    # KRL truncates toward zero (7 / -2 = -3); Python's // floors.
    q = abs(a) // abs(b)
    return check_int(q if (a >= 0) == (b >= 0) else -q)


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _binary(op: str, a: Any, b: Any) -> Any:
    if op in ("+", "-", "*", "/"):
        if not (_number(a) and _number(b)):
            raise Fault(KrlTypeError, f"'{op}' needs numbers, not {kind_of(a)} and {kind_of(b)}")
        if op == "/" and b == 0:
            raise Fault(KrlZeroDivisionError, f"division by zero ({format_value(a)} / 0)")
        if isinstance(a, int) and isinstance(b, int):
            if op == "+":
                return check_int(a + b)
            if op == "-":
                return check_int(a - b)
            if op == "*":
                return check_int(a * b)
            return _int_div(a, b)  # INT / INT is an INT in KRL
        result = {"+": a + b, "-": a - b, "*": a * b}[op] if op != "/" else a / b
        if not math.isfinite(result):
            raise Fault(
                KrlOverflowError, f"REAL overflow in {format_value(a)} {op} {format_value(b)}"
            )
        return float(result)
    if op in ("DIV", "MOD"):
        if (
            not (isinstance(a, int) and isinstance(b, int))
            or isinstance(a, bool)
            or isinstance(b, bool)
        ):
            raise Fault(KrlTypeError, f"{op} needs INT operands, not {kind_of(a)} and {kind_of(b)}")
        if b == 0:
            raise Fault(KrlZeroDivisionError, f"division by zero ({a} {op} 0)")
        quotient = _int_div(a, b)
        return quotient if op == "DIV" else check_int(a - b * quotient)
    if op in ("==", "<>", "<", ">", "<=", ">="):
        comparable = (
            (_number(a) and _number(b))
            or (op in ("==", "<>") and type(a) is type(b) and isinstance(a, (bool, KrlEnum)))
            or (isinstance(a, str) and isinstance(b, str) and len(a) == len(b) == 1)
        )
        if not comparable:
            raise Fault(KrlTypeError, f"'{op}' cannot compare {kind_of(a)} with {kind_of(b)}")
        return {
            "==": a == b, "<>": a != b, "<": a < b, ">": a > b, "<=": a <= b, ">=": a >= b,
        }[op]  # fmt: skip
    if op in ("AND", "OR", "EXOR"):
        if not (isinstance(a, bool) and isinstance(b, bool)):
            raise Fault(
                KrlTypeError,
                f"{op} needs BOOL operands, not {kind_of(a)} and {kind_of(b)} "
                "(comparisons bind last in KRL: write (a==1) AND (b==2))",
            )
        return {"AND": a and b, "OR": a or b, "EXOR": a != b}[op]
    # B_AND, B_OR, B_EXOR: on the 32-bit patterns
    if (
        not (isinstance(a, int) and isinstance(b, int))
        or isinstance(a, bool)
        or isinstance(b, bool)
    ):
        raise Fault(KrlTypeError, f"{op} needs INT operands, not {kind_of(a)} and {kind_of(b)}")
    bits = {"B_AND": a & b, "B_OR": a | b, "B_EXOR": a ^ b}[op]
    return check_int(bits)


def _unary(op: str, a: Any) -> Any:
    if op in ("-", "+"):
        if not _number(a):
            raise Fault(KrlTypeError, f"'{op}' needs a number, not {kind_of(a)}")
        return (check_int(-a) if isinstance(a, int) else -a) if op == "-" else a
    if op == "NOT":
        if not isinstance(a, bool):
            raise Fault(KrlTypeError, f"NOT needs a BOOL, not {kind_of(a)}")
        return not a
    if not isinstance(a, int) or isinstance(a, bool):  # B_NOT
        raise Fault(KrlTypeError, f"B_NOT needs an INT, not {kind_of(a)}")
    return ~a


def _decl_type(decl: ast.Decl, item: ast.DeclItem) -> KrlType:
    if item.dims is None:
        return KrlType(decl.type_name)
    return KrlType(decl.type_name, item.dims, open=item.dims == ())


class Interpreter:
    """Runs one program once; see :func:`mmkuka.krl_program.run` for the options."""

    def __init__(
        self,
        program: Program,
        *,
        open_session: SessionOpener,
        robot: RobotMotion,
        signals: Signals,
        observer: Callable[[Event], None] | None = None,
        before: Callable[[PendingAction], bool] | None = None,
        stop: threading.Event | None = None,
        max_steps: int | None = None,
        wait_timeout: float = 5.0,
        sleep: Callable[[float], None] | None = time.sleep,
    ) -> None:
        self.program = program
        self.open_session = open_session
        self.robot = robot
        self.signals = signals
        self.observer = observer
        self.before = before
        self.stop = stop
        self.max_steps = max_steps
        self.wait_timeout = wait_timeout
        self.sleep = sleep  # None: WAIT SEC and Wait_time take no time
        self.module: dict[str, Any] = {}
        self.main_frame: _Frame | None = None
        self.session: KrlSession | None = None
        self.sessions: list[KrlSession] = []
        self.calls: list[RoutineCall] = []
        self.motions: list[MotionRecord] = []
        self.messages: list[Message] = []
        self.steps = 0
        self.line = 0
        self.depth = 0
        self._file = program.path
        self._setting = False
        self._dispatch: dict[type, Callable[[Any, _Frame], None]] = {
            ast.Assign: self._assign, ast.CallStmt: self._call_stmt, ast.If: self._if,
            ast.While: self._while, ast.Loop: self._loop, ast.For: self._for,
            ast.Repeat: self._repeat, ast.Switch: self._switch, ast.Goto: self._goto,
            ast.Label: self._label, ast.WaitSec: self._wait_sec, ast.WaitFor: self._wait_for,
            ast.Halt: self._halt, ast.Return: self._return, ast.Exit: self._exit,
            ast.Continue: self._continue, ast.Motion: self._motion,
        }  # fmt: skip
        self._evaluators: dict[type, Callable[[Any, _Frame], Any]] = {
            ast.IntLit: self._literal, ast.RealLit: self._literal, ast.BoolLit: self._literal,
            ast.StrLit: self._literal, ast.EnumLit: self._enum, ast.Name: self._eval_name,
            ast.Index: self._eval_place, ast.Member: self._eval_place,
            ast.WholeArray: self._eval_whole, ast.Call: self._eval_call,
            ast.Aggregate: self._eval_aggregate, ast.Unary: self._eval_unary,
            ast.Binary: self._eval_binary,
        }  # fmt: skip

    # -- the run -------------------------------------------------------------------

    def load_data(self) -> None:
        """Create the ``.dat`` variables with their values (before the program runs)."""
        module = self.program.dat
        if module is None:
            return
        frame = _Frame(None, self.module)
        self._file = self.program.dat_path or ""
        try:
            for decl in module.decls:
                if decl.type_name not in (*STRUCT_MEMBERS, "INT", "REAL", "BOOL", "CHAR"):
                    continue  # refused by the checker wherever the program uses it
                for item in decl.items:
                    self._declare(decl, item, frame, where=item)
            for init in module.assigns:
                self._set(init.target, init.value, frame, init)
        finally:
            self._file = self.program.path

    def apply_setting(self, setting: ast.Assign) -> None:
        """Apply one ``--set`` assignment to a signal or a ``.dat`` variable."""
        frame = _Frame(None, self.module)
        self._file, self._setting = "--set", True
        try:
            self._set(setting.target, setting.value, frame, setting)
        finally:
            self._file, self._setting = self.program.path, False

    def _set(self, target: ast.Expr, value: ast.Expr, frame: _Frame, node: Any) -> None:
        try:
            self._place(target, frame).set(self._eval(value, frame))
        except Fault as fault:
            raise self._fault(node, fault) from None

    def run(self) -> tuple[str, int, KrlRuntimeError | None, str]:
        """Run the main routine; returns ``(outcome, line, error, reason)``.

        ``outcome`` is ``"end"``, ``"halt"``, ``"error"``, ``"max_steps"`` or ``"stopped"``.
        """
        main = self.program.main
        try:
            try:
                self._call(main, (), None, main)
            except RecursionError:
                raise KrlOverflowError(
                    self._file, self.line, 0,
                    "the program nests calls and blocks too deeply for this interpreter",
                ) from None  # fmt: skip
            return "end", main.end_line, None, f"END of {main.name}"
        except _Halt as halt:
            return "halt", halt.line, None, f"HALT at line {halt.line}"
        except _Stop as stop:
            return ("max_steps" if stop.max_steps else "stopped"), self.line, None, stop.reason
        except KrlRuntimeError as error:
            return "error", error.line, error, error.reason
        finally:
            self.close()

    def close(self) -> None:
        """Close every session the program opened; idempotent."""
        for session in self.sessions:
            session.close()
        self.sessions.clear()

    # -- helpers -------------------------------------------------------------------

    def _emit(self, event: Event) -> None:
        if self.observer is not None:
            self.observer(event)

    def _fault(self, node: Any, fault: Fault) -> KrlRuntimeError:
        return fault.cls(
            self._file, int(getattr(node, "line", 0)), int(getattr(node, "col", 0)), fault.message
        )

    def _guard(self, node: Any, action: Callable[[], Any]) -> Any:
        try:
            return action()
        except Fault as fault:
            raise self._fault(node, fault) from None

    def _step(self, line: int, frame: _Frame) -> None:
        """Count one step at ``line``: stop first if asked to, then report the line."""
        if self.stop is not None and self.stop.is_set():
            raise _Stop("stopped by Ctrl-C")
        if self.max_steps is not None and self.steps >= self.max_steps:
            raise _Stop(f"--max-steps {self.max_steps} reached", max_steps=True)
        self.steps += 1
        self.line = line
        routine = frame.routine.name if frame.routine is not None else ""
        self._emit(LineEvent(line, self.program.line_text(line), routine, self.depth))

    def _ask(self, kind: str, line: int) -> None:
        if self.before is not None and not self.before(
            PendingAction(kind, line, self.program.line_text(line))
        ):
            raise _Stop("stopped at the step prompt")

    def _wait(self, seconds: float) -> None:
        """Sleep ``seconds`` in short slices, giving up at a stop request."""
        if self.sleep is None:
            return
        remaining = seconds
        while remaining > 0:
            if self.stop is not None and self.stop.is_set():
                raise _Stop("stopped by Ctrl-C")
            chunk = min(0.05, remaining)
            self.sleep(chunk)
            remaining -= chunk

    def _calibration_wait(self, seconds: float) -> None:
        # MM_Calib's Wait_time: the routine runs to its end once started (a stop
        # request waits for the next statement), so no stop check here.
        if self.sleep is not None and seconds > 0:
            self.sleep(seconds)

    # -- blocks and calls ------------------------------------------------------------

    def _block(self, block: ast.Block, frame: _Frame) -> None:
        stmts = block.stmts
        count = len(stmts)
        dispatch = self._dispatch
        i = 0
        while i < count:
            stmt = stmts[i]
            try:
                dispatch[type(stmt)](stmt, frame)
            except Fault as fault:
                raise self._fault(stmt, fault) from None
            except _Goto as goto:
                target = block.labels.get(goto.key)
                if target is None:
                    raise
                i = target
                continue
            i += 1

    def _declare(self, decl: ast.Decl, item: ast.DeclItem, frame: _Frame, *, where: Any) -> None:
        type_ = _decl_type(decl, item)
        var = Variable(item.name, type_, self._guard(where, lambda: new_value(type_)))
        frame.vars[item.name.upper()] = var
        if item.init is not None:
            self._guard(where, lambda: var.set(self._eval(item.init, frame)))  # type: ignore[arg-type]

    def _call(
        self, routine: ast.Routine, args: tuple[ast.Expr, ...], caller: _Frame | None, node: Any
    ) -> Any:
        if self.depth >= MAX_CALL_DEPTH:
            raise Fault(
                KrlOverflowError, f"calls nested deeper than {MAX_CALL_DEPTH} ({routine.name})"
            )
        frame = _Frame(routine, {})
        types: dict[str, tuple[ast.Decl, ast.DeclItem]] = {}
        for decl in routine.decls:
            for item in decl.items:
                types[item.name.upper()] = (decl, item)
        for param, arg in zip(routine.params, args, strict=True):
            assert caller is not None
            decl, item = types[param.key]
            frame.vars[param.key] = self._bind(param, _decl_type(decl, item), arg, caller)
        for key, (decl, item) in types.items():
            if key not in frame.vars:
                self._declare(decl, item, frame, where=item)
        if caller is None:
            self.main_frame = frame
        self.depth += 1
        try:
            self._block(routine.body, frame)
        except _Return as returned:
            value = returned.value
        else:
            value = None
        finally:
            self.depth -= 1
        if not routine.is_function:
            return None
        if value is None:
            raise Fault(KrlRuntimeError, f"DEFFCT {routine.name} reached ENDFCT without RETURN")
        return assign(
            KrlType(routine.return_type or ""), None, value, f"the value of {routine.name}"
        )

    def _bind(self, param: ast.Param, type_: KrlType, arg: ast.Expr, caller: _Frame) -> Any:
        if param.direction == "IN":
            value = self._eval(arg, caller)
            if type_.is_array and isinstance(value, str) and type_.name == "CHAR":
                # A string constant for a CHAR array parameter: an array just as long.
                size = type_.dims[0] if type_.dims else max(len(value), 1)
                text = KrlArray("CHAR", (size,))
                text.set_text(value)
                return Variable(param.name, KrlType("CHAR", (size,)), text)
            if type_.is_array:
                if not isinstance(value, KrlArray) or value.type_name != type_.name:
                    raise Fault(
                        KrlTypeError, f"parameter {param.name} is {type_}; {kind_of(value)} given"
                    )
                copy = KrlArray(value.type_name, value.dims)
                copy.data[:] = [v.copy() if isinstance(v, KrlStruct) else v for v in value.data]
                return Variable(param.name, KrlType(type_.name, value.dims), copy)
            var = Variable(param.name, type_, new_value(type_))
            var.set(value.copy() if isinstance(value, KrlStruct) else value)
            return var
        place = self._place(arg, caller)
        if type_.is_array != isinstance(place.value, KrlArray) or place.type.name != type_.name:
            shown = place.value.describe() if isinstance(place.value, KrlArray) else str(place.type)
            raise Fault(
                KrlTypeError,
                f"OUT parameter {param.name} is {type_}; {place.name} is {shown} "
                "(an OUT argument must have the parameter's type)",
            )
        return place

    # -- statements ------------------------------------------------------------------

    def _assign(self, stmt: ast.Assign, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        self._place(stmt.target, frame).set(self._eval(stmt.value, frame))

    def _condition(self, expr: ast.Expr, frame: _Frame, what: str) -> bool:
        value = self._eval(expr, frame)
        if not isinstance(value, bool):
            raise Fault(KrlTypeError, f"the {what} condition must be BOOL, not {kind_of(value)}")
        return value

    def _if(self, stmt: ast.If, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        if self._condition(stmt.cond, frame, "IF"):
            self._block(stmt.then, frame)
        elif stmt.orelse is not None:
            self._block(stmt.orelse, frame)

    def _while(self, stmt: ast.While, frame: _Frame) -> None:
        while True:
            self._step(stmt.line, frame)
            if not self._condition(stmt.cond, frame, "WHILE"):
                return
            try:
                self._block(stmt.body, frame)
            except _Exit:
                return

    def _loop(self, stmt: ast.Loop, frame: _Frame) -> None:
        while True:
            self._step(stmt.line, frame)
            try:
                self._block(stmt.body, frame)
            except _Exit:
                return

    def _for(self, stmt: ast.For, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        counter = self._place(stmt.var, frame)
        if counter.type != KrlType("INT"):
            raise Fault(
                KrlTypeError, f"the FOR counter {stmt.var.name} must be an INT, not {counter.type}"
            )
        counter.set(self._eval(stmt.start, frame))
        stop = coerce("INT", self._eval(stmt.stop, frame), "the FOR end value")
        step = stmt.step.value if isinstance(stmt.step, ast.IntLit) else 1
        first = True
        while True:
            if not first:
                self._step(stmt.line, frame)
            first = False
            value = counter.get()
            if (step > 0 and value > stop) or (step < 0 and value < stop):
                return
            try:
                self._block(stmt.body, frame)
            except _Exit:
                return
            counter.set(check_int(counter.get() + step))

    def _repeat(self, stmt: ast.Repeat, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        while True:
            try:
                self._block(stmt.body, frame)
            except _Exit:
                return
            self._step(stmt.until_line, frame)
            if self._condition(stmt.cond, frame, "UNTIL"):
                return

    def _switch(self, stmt: ast.Switch, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        selector = self._eval(stmt.selector, frame)
        if isinstance(selector, bool) or not isinstance(selector, (int, str)):
            raise Fault(KrlTypeError, f"SWITCH needs an INT or a CHAR, not {kind_of(selector)}")
        for values, body, _line in stmt.cases:
            for value_node in values:
                value = self._eval(value_node, frame)
                if type(value) is not type(selector):
                    raise Fault(
                        KrlTypeError,
                        f"CASE {format_value(value)} does not match a {kind_of(selector)} SWITCH",
                    )
                if value == selector:
                    self._block(body, frame)
                    return
        if stmt.default is not None:
            self._block(stmt.default, frame)

    def _goto(self, stmt: ast.Goto, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        raise _Goto(stmt.label.upper())

    def _label(self, stmt: ast.Label, frame: _Frame) -> None:
        return None

    def _wait_sec(self, stmt: ast.WaitSec, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        seconds = self._eval(stmt.seconds, frame)
        if not _number(seconds) or seconds < 0 or not math.isfinite(seconds):
            raise Fault(
                KrlTypeError,
                f"WAIT SEC needs a number of seconds >= 0, not {format_value(seconds)}",
            )
        self._wait(float(seconds))

    def _wait_for(self, stmt: ast.WaitFor, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        if self._condition(stmt.cond, frame, "WAIT FOR"):
            return
        deadline = time.monotonic() + self.wait_timeout
        while True:
            if self.stop is not None and self.stop.is_set():
                raise _Stop("stopped by Ctrl-C")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise Fault(
                    KrlWaitTimeout,
                    f"WAIT FOR still FALSE after {self.wait_timeout:g} s (the wait timeout): "
                    "nothing in this run changed it (set inputs with --set '$IN[n]=TRUE')",
                )
            time.sleep(min(0.01, remaining))  # real time: another thread may set a signal
            if self._condition(stmt.cond, frame, "WAIT FOR"):
                return

    def _halt(self, stmt: ast.Halt, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        raise _Halt(stmt.line)

    def _return(self, stmt: ast.Return, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        raise _Return(self._eval(stmt.value, frame) if stmt.value is not None else None)

    def _exit(self, stmt: ast.Exit, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        raise _Exit()

    def _continue(self, stmt: ast.Continue, frame: _Frame) -> None:
        self._step(stmt.line, frame)

    # -- calls -----------------------------------------------------------------------

    def _call_stmt(self, stmt: ast.CallStmt, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        key = stmt.name.upper()
        routine = self.program.routines.get(key)
        if routine is not None:
            self._call(routine, stmt.args, frame, stmt)
            return
        spec = MECH_MIND.get(key)
        if spec is not None:
            self._mech_mind(spec, stmt, frame)
            return
        self._message(MESSAGES[key], stmt, frame)

    def _in_value(self, routine: str, param: RoutineParam, arg: ast.Expr, frame: _Frame) -> Any:
        value = self._eval(arg, frame)
        what = f"{routine}: {param.name}"
        if param.kind == "STRING":
            if isinstance(value, KrlArray) and value.type_name == "CHAR" and len(value.dims) == 1:
                return value.text()
            if isinstance(value, str):
                return value
            raise Fault(KrlTypeError, f"{what} is a string (CHAR array); {kind_of(value)} given")
        return coerce(param.kind, value, what)

    def _out_place(self, routine: str, param: RoutineParam, arg: ast.Expr, frame: _Frame) -> Place:
        place = self._place(arg, frame)
        if param.kind == "INT_ARRAY":
            array = place.value
            if (
                not (
                    isinstance(array, KrlArray) and array.type_name == "INT" and array.dims[0] >= 3
                )
                or len(array.dims) != 1
            ):
                raise Fault(
                    KrlTypeError, f"{routine}: {param.name}[] must be an INT array of 3 or more"
                )
        elif place.type != KrlType("INT"):
            raise Fault(
                KrlTypeError,
                f"{routine}: OUT {param.name} must be an INT variable; "
                f"{place.name} is {place.type}",
            )
        return place

    def _session(self, routine: str) -> KrlSession:
        if self.session is None:
            raise Fault(
                KrlRuntimeError,
                f"{routine} before MM_Init_Socket: the routines need its configuration",
            )
        return self.session

    def _mech_mind(self, spec: RoutineSpec, stmt: ast.CallStmt, frame: _Frame) -> None:
        ins: list[Any] = []
        outs: list[tuple[RoutineParam, Place]] = []
        for param, arg in zip(spec.params, stmt.args, strict=False):
            if param.out:
                outs.append((param, self._out_place(spec.name, param, arg, frame)))
            else:
                ins.append(self._in_value(spec.name, param, arg, frame))
        self._ask("routine", stmt.line)
        if spec.name == "MM_Init_Socket":
            self._init_socket(stmt, ins)
            return
        session = self._session(spec.name)
        started = time.monotonic()
        try:
            if spec.name == "MM_Calib":
                result: Any = session.MM_Calib(
                    *ins, progress=lambda step: self._calibration_step(stmt.line, step)
                )
            else:
                result = getattr(session, spec.name)(*ins)
        except InvalidArgument as exc:
            raise Fault(
                KrlArgumentError, f"{spec.name}: {exc} (checked before sending: nothing was sent)"
            ) from None
        except (ConfigError, TypeError) as exc:
            raise Fault(KrlRuntimeError, f"{spec.name}: {exc}") from None
        seconds = time.monotonic() - started
        values = result if isinstance(result, tuple) else (result,)
        names = [p.name for p in spec.params if p.out]
        outputs = dict(zip(names, values, strict=True))
        status = int(values[-1])
        for param, place in outs:
            value = outputs[param.name]
            if param.kind == "INT_ARRAY":
                array = place.value
                assert isinstance(array, KrlArray)  # checked by _out_place
                for i, count in enumerate(value):
                    array.data[i] = int(count)
            else:
                place.set(int(value))
        exchange = session.client.last_exchange
        request = reply = None
        if exchange is not None and exchange.routine == spec.name:
            request, reply = exchange.request, exchange.reply
        error = session.last_error
        call = RoutineCall(
            spec.name, stmt.line, tuple(ins),
            tuple((n, tuple(v) if n == "Failed_Count" else v) for n, v in outputs.items()),
            status, request, reply, None if error is None else f"{type(error).__name__}: {error}",
            seconds,
        )  # fmt: skip
        self.calls.append(call)
        log.info("line %d: %s -> %s (%s)", stmt.line, spec.name, status, describe(status))
        self._emit(RoutineEvent(call))

    def _init_socket(self, stmt: ast.CallStmt, ins: list[Any]) -> None:
        xml_name, alive, recv, time_out = ins
        started = time.monotonic()
        try:
            session, origin = self.open_session(xml_name, alive, recv, time_out)
        except InvalidArgument as exc:
            raise Fault(KrlArgumentError, f"MM_Init_Socket: {exc}") from None
        except ConfigError as exc:
            raise Fault(KrlRuntimeError, f"MM_Init_Socket: {exc}") from None
        self.sessions.append(session)
        self.session = session
        session.sleep = self._calibration_wait
        config = session.client.config
        self._emit(
            SessionEvent(
                stmt.line, str(config.source), config.ip, config.port, origin, session.time_out
            )
        )
        call = RoutineCall(
            "MM_Init_Socket", stmt.line, tuple(ins), (), None, None, None, None,
            time.monotonic() - started,
        )  # fmt: skip
        self.calls.append(call)
        self._emit(RoutineEvent(call))

    def _calibration_step(self, line: int, step: CalibrationStep) -> None:
        motion = MotionRecord(line, step.kind.name, step.target, step.reached, (), "MM_Calib")
        self.motions.append(motion)
        self._emit(CalibrationEvent(line, step))

    def _message(self, spec: RoutineSpec, stmt: ast.CallStmt, frame: _Frame) -> None:
        values = [
            self._in_value(spec.name, p, a, frame)
            for p, a in zip(spec.params, stmt.args, strict=False)
        ]
        message = Message(
            stmt.line, spec.name, values[0], values[1] if len(values) > 1 else "",
            values[2] if len(values) > 2 else None,
        )  # fmt: skip
        self.messages.append(message)
        self._emit(MessageEvent(message))

    # -- motions ---------------------------------------------------------------------

    def _target(self, kind: str, value: Any) -> tuple[bool, dict[str, float]]:
        """(is_cartesian, the components given) of a motion's target."""
        if isinstance(value, KrlStruct):
            items = {m: v for m, v in value.values.items() if v is not None}
            return value.type_name in CARTESIAN_TYPES, items
        if isinstance(value, AggregateValue):
            names = {m for m, _ in value.items}
            if value.type_name is not None:
                cartesian = value.type_name in CARTESIAN_TYPES
                allowed = dict(STRUCT_MEMBERS[value.type_name])
            else:
                cartesian = not names <= dict(STRUCT_MEMBERS["E6AXIS"]).keys()
                allowed = dict(STRUCT_MEMBERS["E6POS" if cartesian else "E6AXIS"])
            for member in names:
                if member not in allowed:
                    raise Fault(KrlTypeError, f"{kind} target: no component {member} in a "
                                f"{'Cartesian' if cartesian else 'joint'} position")  # fmt: skip
            return cartesian, {
                m: coerce(allowed[m], v, f"{kind} target .{m}") for m, v in value.items
            }
        raise Fault(
            KrlTypeError,
            f"{kind} needs a position (POS, E6POS, FRAME, AXIS, E6AXIS), not {kind_of(value)}",
        )

    def _motion(self, stmt: ast.Motion, frame: _Frame) -> None:
        self._step(stmt.line, frame)
        cartesian, items = self._target(stmt.kind, self._eval(stmt.target, frame))
        linear = stmt.kind.startswith("LIN")
        relative = stmt.kind.endswith("_REL")
        if linear and not cartesian:
            raise Fault(
                KrlTypeError,
                f"{stmt.kind} needs a Cartesian target (POS, E6POS, FRAME), not joints",
            )
        self._ask("motion", stmt.line)
        robot = self.robot
        target: Pose | Joints
        try:
            if cartesian:
                values = robot.current_pose().as_dict()
                names: tuple[str, ...] = Pose.FIELDS
            else:
                values = robot.current_joints().as_dict()
                names = Joints.FIELDS
            for name in names:
                if name in items:
                    values[name] = values[name] + items[name] if relative else float(items[name])
            if cartesian:
                target = Pose(**values)
                point = CalibrationPoint(target, robot.current_joints())
            else:
                target = Joints(**values)
                point = CalibrationPoint(robot.current_pose(), target)
        except InvalidArgument as exc:
            raise Fault(KrlTypeError, f"{stmt.kind}: {exc}") from None
        kind = MoveKind.LIN if linear else MoveKind.PTP
        try:
            reached = bool(robot.move(target, kind, point))
        except MoveError as exc:
            log.warning("line %d: %s failed: %s", stmt.line, stmt.kind, exc)
            reached = False
        motion = MotionRecord(stmt.line, stmt.kind, target, reached, stmt.options)
        self.motions.append(motion)
        self._emit(MotionEvent(motion))
        if not reached:
            raise Fault(
                KrlRuntimeError, f"{stmt.kind} to {target}: the robot did not reach the target"
            )

    # -- places and expressions --------------------------------------------------------

    def _variable(self, node: ast.Name, frame: _Frame) -> Any:
        key = node.key
        var = frame.vars.get(key)
        if var is None:
            var = self.module.get(key)
        if var is None:
            where = f"{frame.routine.name} or " if frame.routine is not None else ""
            raise Fault(KrlNameError, f"{node.name} is not declared (in {where}the .dat file)")
        return var

    def _signal(self, node: ast.Index, frame: _Frame) -> _Signal:
        base = node.base
        assert isinstance(base, ast.Name)
        number = self._eval(node.indices[0], frame)
        if isinstance(number, bool) or not isinstance(number, int):
            raise Fault(KrlTypeError, f"{base.name}[] takes an INT index, not {kind_of(number)}")
        if not 1 <= number <= SIGNAL_SIZE:
            raise Fault(KrlIndexError, f"{base.name}[{number}] does not exist: 1..{SIGNAL_SIZE}")
        key = base.key
        name = f"{key}[{number}]"
        if key == "$IN":  # the program reads inputs; only a --set writes them
            return _Signal(self.signals.inputs, number, name, writable=self._setting)
        if key == "$OUT":
            return _Signal(self.signals.outputs, number, name, writable=True)
        session = self.session
        if session is not None and number in (session.alive_flag, session.recv_flag):
            return _Signal(session.flags, number, name, writable=True)
        return _Signal(self.signals.flags, number, name, writable=True)

    def _place(self, node: ast.Expr, frame: _Frame) -> Place:
        if isinstance(node, ast.Name):
            var: Place = self._variable(node, frame)
            return var
        if isinstance(node, ast.Index):
            if isinstance(node.base, ast.Name) and node.base.key in ("$IN", "$OUT", "$FLAG"):
                return self._signal(node, frame)
            base = self._place(node.base, frame)
            array = base.value
            if not isinstance(array, KrlArray):
                raise Fault(KrlTypeError, f"{base.name} is not an array")
            indices: list[int] = []
            for index_node in node.indices:
                index = self._eval(index_node, frame)
                if isinstance(index, bool) or not isinstance(index, int):
                    raise Fault(
                        KrlTypeError, f"{base.name}[] takes INT indices, not {kind_of(index)}"
                    )
                indices.append(index)
            name = f"{base.name}[{','.join(str(i) for i in indices)}]"
            try:
                offset = array.offset(tuple(indices))
            except Fault as fault:
                raise Fault(fault.cls, f"{name}: {fault.message}") from None
            return _Element(array, offset, name)
        if isinstance(node, ast.Member):
            base = self._place(node.base, frame)
            struct = base.value
            if not isinstance(struct, KrlStruct):
                raise Fault(KrlTypeError, f"{base.name} has no components ({kind_of(struct)})")
            if node.name not in struct.values:
                raise Fault(KrlTypeError, f"{struct.type_name} has no component {node.name}")
            return _Component(struct, node.name, f"{base.name}.{node.name}")
        if isinstance(node, ast.WholeArray):
            return self._place(node.base, frame)
        raise Fault(
            KrlTypeError, "only a variable, an array element or a component can take a value"
        )

    def _eval(self, node: ast.Expr, frame: _Frame) -> Any:
        return self._evaluators[type(node)](node, frame)

    def _literal(self, node: Any, frame: _Frame) -> Any:
        return node.value

    def _enum(self, node: ast.EnumLit, frame: _Frame) -> KrlEnum:
        return KrlEnum(node.name)

    def _eval_name(self, node: ast.Name, frame: _Frame) -> Any:
        key = node.key
        if key == "$POS_ACT":
            pose = self.robot.current_pose()
            return KrlStruct("E6POS", pose.as_dict())
        if key == "$AXIS_ACT":
            joints = self.robot.current_joints()
            return KrlStruct("E6AXIS", joints.as_dict())
        return self._variable(node, frame).get()

    def _eval_place(self, node: ast.Expr, frame: _Frame) -> Any:
        return self._place(node, frame).get()

    def _eval_whole(self, node: ast.WholeArray, frame: _Frame) -> Any:
        value = self._place(node, frame).value
        if not isinstance(value, KrlArray):
            raise Fault(KrlTypeError, f"{format_value(value)} is not an array (name[] needs one)")
        return value

    def _eval_call(self, node: ast.Call, frame: _Frame) -> Any:
        key = node.name.upper()
        routine = self.program.routines.get(key)
        if routine is not None:
            return self._call(routine, node.args, frame, node)
        builtin = FUNCTIONS[key]
        return builtin.impl(*(self._eval(arg, frame) for arg in node.args))

    def _eval_aggregate(self, node: ast.Aggregate, frame: _Frame) -> AggregateValue:
        return AggregateValue(
            node.type_name, tuple((m, self._eval(v, frame)) for m, v in node.items)
        )

    def _eval_unary(self, node: ast.Unary, frame: _Frame) -> Any:
        return _unary(node.op, self._eval(node.operand, frame))

    def _eval_binary(self, node: ast.Binary, frame: _Frame) -> Any:
        # KRL evaluates both operands of AND/OR (no short circuit).
        return _binary(node.op, self._eval(node.left, frame), self._eval(node.right, frame))
