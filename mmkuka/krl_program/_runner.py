"""``run()``: parse a KRL program, run it, and return what happened.

The Mech-Mind routines go through mmkuka's KRL layer (``mmkuka.MM_Init_Socket`` and
the session it returns), so the program puts on the wire exactly what a Python
script calling the same routines would; the motions go to the robot interface
(``mmkuka.SimulatedRobot`` unless given another :class:`mmkuka.RobotMotion`).
"""

from __future__ import annotations

import enum
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import attrs

from mmkuka import KrlSession, MM_Init_Socket, RobotMotion, SimulatedRobot, WireProfile
from mmkuka.krl_program._errors import KrlRuntimeError
from mmkuka.krl_program._events import Event, Message, MotionRecord, PendingAction, RoutineCall
from mmkuka.krl_program._interpreter import Interpreter, Signals
from mmkuka.krl_program._parser import parse_setting
from mmkuka.krl_program._program import Program, parse
from mmkuka.krl_program._types import to_python

__all__ = [
    "DEFAULT_MAX_STEPS",
    "DEFAULT_WAIT_TIMEOUT",
    "EXIT_REFUSED",
    "Outcome",
    "RunResult",
    "Variables",
    "run",
]

log = logging.getLogger("mmkuka.krl_program")

DEFAULT_MAX_STEPS = 100_000
"""Statements a run executes at most unless told otherwise (a loop header counts per pass)."""

DEFAULT_WAIT_TIMEOUT = 5.0
"""Seconds a ``WAIT FOR`` waits for its condition before the run stops with an error."""

EXIT_REFUSED = 2
"""Exit status when the program is refused before it runs (syntax, unsupported, setup)."""


class Outcome(enum.Enum):
    """How a run ended, and the exit status ``mmkuka run`` gives for it."""

    END = "end"
    """The program reached the END of its main DEF (or RETURN in it): exit 0."""
    HALT = "halt"
    """A HALT statement: exit 1."""
    ERROR = "error"
    """A runtime error stopped the program at a line: exit 3."""
    MAX_STEPS = "max_steps"
    """The step limit was reached: exit 4."""
    STOPPED = "stopped"
    """Stopped from outside (Ctrl-C, the step prompt) between statements: exit 130."""

    @property
    def exit_code(self) -> int:
        """The exit status ``mmkuka run`` gives: 0, 1, 3, 4 or 130."""
        return {"end": 0, "halt": 1, "error": 3, "max_steps": 4, "stopped": 130}[self.value]


class Variables(Mapping[str, Any]):
    """A run's final variables by name, looked up case-insensitively as in KRL.

    Values are plain Python data: ``int``, ``float``, ``bool``, ``str`` (a CHAR, or a
    CHAR array's text), tuples for other arrays, dicts for POS/E6POS/FRAME/AXIS/E6AXIS;
    ``None`` for what never got a value.
    """

    def __init__(self, items: Iterable[tuple[str, Any]]) -> None:
        self._items: dict[str, tuple[str, Any]] = {}
        for name, value in items:
            self._items.setdefault(name.upper(), (name, value))

    def __getitem__(self, key: str) -> Any:
        return self._items[key.upper()][1]

    def __iter__(self) -> Iterator[str]:
        return (name for name, _ in self._items.values())

    def __len__(self) -> int:
        return len(self._items)

    def __repr__(self) -> str:
        return "Variables({" + ", ".join(f"{n!r}: {v!r}" for n, v in self._items.values()) + "})"


@attrs.frozen
class RunResult:
    """What a run did.

    Attributes:
        path: the program's ``.src``.
        outcome: how it ended (:class:`Outcome`); ``exit_code`` is the CLI's status.
        line: the line where it ended (END, HALT, the failing line, the next statement).
        reason: one line saying why it ended.
        error: the :class:`~mmkuka.krl_program.KrlRuntimeError` for
            :attr:`Outcome.ERROR`, else None.
        variables: the main DEF's variables and the ``.dat``'s (:class:`Variables`).
        inputs, outputs, flags: the ``$IN``, ``$OUT`` and ``$FLAG`` numbers TRUE at the end.
        calls: every Mech-Mind routine called, in order (:class:`RoutineCall`).
        motions: every motion, the program's and MM_Calib's (:class:`MotionRecord`).
        messages: every message routine (:class:`Message`).
        steps: statements executed.
        seconds: wall time of the run.
        warnings: the parser's warnings.
    """

    path: str
    outcome: Outcome
    line: int
    reason: str
    error: KrlRuntimeError | None
    variables: Variables
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    flags: tuple[int, ...]
    calls: tuple[RoutineCall, ...]
    motions: tuple[MotionRecord, ...]
    messages: tuple[Message, ...]
    steps: int
    seconds: float
    warnings: tuple[str, ...] = ()

    @property
    def exit_code(self) -> int:
        """0 END, 1 HALT, 3 runtime error, 4 step limit, 130 stopped."""
        return self.outcome.exit_code

    @property
    def ok(self) -> bool:
        """True when the program reached its END."""
        return self.outcome is Outcome.END


def run(
    program: str | os.PathLike[str] | Program,
    *,
    host: str | None = None,
    port: int | None = None,
    origin: str | None = None,
    xml: str | os.PathLike[str] | None = None,
    profile: WireProfile | str | os.PathLike[str] | None = None,
    robot: RobotMotion | None = None,
    signals: Signals | None = None,
    settings: Sequence[str] = (),
    trace: str | os.PathLike[str] | None = None,
    max_steps: int | None = DEFAULT_MAX_STEPS,
    wait_timeout: float = DEFAULT_WAIT_TIMEOUT,
    sleep: Callable[[float], None] | None = time.sleep,
    stop: threading.Event | None = None,
    observer: Callable[[Event], None] | None = None,
    before: Callable[[PendingAction], bool] | None = None,
) -> RunResult:
    """Run a KRL program once.

    Args:
        program: the ``.src`` path (its ``.dat`` beside it is read too), or a
            :class:`Program` from :func:`parse`.
        host, port: the server for every routine; default the address in the XML that
            ``MM_Init_Socket`` names (a real IPC: pass them in tests).
        origin: how to describe host/port in the ``SessionEvent`` (default
            ``"--host/--port"``, or ``"from <xml>"`` without them).
        xml: an EthernetKRL file used instead of the one ``MM_Init_Socket`` names.
        profile: a wire profile for the routines (default mmkuka's).
        robot: the robot interface for motions and ``MM_Calib`` (default a new
            :class:`mmkuka.SimulatedRobot`).
        signals: ``$IN``/``$OUT``/``$FLAG`` (default all FALSE); another thread may set
            inputs while the program waits.
        settings: assignments applied after the ``.dat`` is loaded, before the program
            starts: ``"$IN[3]=TRUE"``, ``"Max_Rounds=2"`` (a ``.dat`` variable).
        trace: append the JSON Lines trace of every exchange to this file.
        max_steps: stop after this many statements (None: no limit).
        wait_timeout: seconds a false ``WAIT FOR`` waits before a runtime error.
        sleep: how ``WAIT SEC`` and ``MM_Calib``'s ``Wait_time`` wait; None skips them.
        stop: set it (e.g. from a Ctrl-C handler) to stop before the next statement.
        observer: called with every :data:`~mmkuka.krl_program.Event`.
        before: called before each Mech-Mind routine and motion; False stops the run.

    Returns:
        The :class:`RunResult`; a runtime error is in it, not raised.

    Raises:
        KrlSyntaxError: the program or a setting is refused (nothing was sent).
        KrlRuntimeError: the ``.dat`` initialisation or a setting failed (nothing sent).
        ValueError: ``max_steps`` or ``wait_timeout`` out of range.
    """
    if max_steps is not None and (isinstance(max_steps, bool) or max_steps < 1):
        raise ValueError(f"max_steps={max_steps!r} must be an integer >= 1 or None")
    if not 0 <= wait_timeout <= 3600:
        raise ValueError(f"wait_timeout={wait_timeout!r} must be seconds, 0..3600")
    parsed = program if isinstance(program, Program) else parse(program)
    setting_nodes = [parse_setting(text) for text in settings]
    the_robot: RobotMotion = robot if robot is not None else SimulatedRobot()
    the_signals = signals if signals is not None else Signals()
    program_dir = Path(parsed.path).resolve().parent

    def open_session(
        XML_Name: str, Alive_Flag: int, Recv_Flag: int, Time_Out: float
    ) -> tuple[KrlSession, str]:
        name = os.fspath(xml) if xml is not None else XML_Name
        session = MM_Init_Socket(
            name, Alive_Flag, Recv_Flag, Time_Out, host=host, port=port,
            config_dir=program_dir, profile=profile, robot=the_robot,
            trace=os.fspath(trace) if trace is not None else None, install=False,
        )  # fmt: skip
        if host is None and port is None:
            return session, f"from {Path(str(session.client.config.source)).name}"
        return session, origin or "--host/--port"

    interpreter = Interpreter(
        parsed, open_session=open_session, robot=the_robot, signals=the_signals,
        observer=observer, before=before, stop=stop, max_steps=max_steps,
        wait_timeout=wait_timeout, sleep=sleep,
    )  # fmt: skip
    interpreter.load_data()
    for node in setting_nodes:
        interpreter.apply_setting(node)
    started = time.monotonic()
    outcome, line, error, reason = interpreter.run()
    seconds = time.monotonic() - started
    names: list[tuple[str, Any]] = []
    if interpreter.main_frame is not None:
        names += [(v.name, to_python(v.value)) for v in interpreter.main_frame.vars.values()]
    names += [(v.name, to_python(v.value)) for v in interpreter.module.values()]
    result = RunResult(
        parsed.path, Outcome(outcome), line, reason, error, Variables(names),
        Signals.on(the_signals.inputs), Signals.on(the_signals.outputs),
        Signals.on(the_signals.flags), tuple(interpreter.calls), tuple(interpreter.motions),
        tuple(interpreter.messages), interpreter.steps, seconds, parsed.warnings,
    )  # fmt: skip
    log.info("%s: %s after %d step(s): %s", parsed.path, outcome, interpreter.steps, reason)
    return result
