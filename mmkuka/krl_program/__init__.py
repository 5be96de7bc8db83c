"""Run an integrator's KRL program (``.src`` + ``.dat``) against the emulator or a real server.

``mmkuka run PROGRAM.src`` on the command line; from Python::

    from mmkuka.emulator import Emulator
    from mmkuka.krl_program import run

    with Emulator(cell="teaching") as emulator:
        result = run("examples/krl/single_part.src", host=emulator.host, port=emulator.port)
    result.outcome            # Outcome.END
    result.variables["Judge"] # 0
    result.calls[1].request   # b'801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\\r\\n'

The grammar (``krl.lark``) is parsed by lark's LALR parser into a syntax tree that a
tree-walking interpreter runs. The Mech-Mind routines are real calls into mmkuka's
KRL layer (``mmkuka.MM_Init_Socket`` and its session) with KRL OUT semantics; the
motions go to a :class:`mmkuka.RobotMotion` (default :class:`mmkuka.SimulatedRobot`).
Anything outside the supported subset is refused by :func:`parse` before anything is
sent. docs/krl-runner.md is the user guide.
"""

from mmkuka.krl_program._errors import (
    KrlArgumentError,
    KrlError,
    KrlIndexError,
    KrlLimitError,
    KrlNameError,
    KrlOverflowError,
    KrlRuntimeError,
    KrlSyntaxError,
    KrlTypeError,
    KrlUninitializedError,
    KrlUnsupportedError,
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
from mmkuka.krl_program._interpreter import MAX_CALL_DEPTH, Signals
from mmkuka.krl_program._parser import MAX_EXPRESSION_DEPTH, MAX_NESTING, MAX_SOURCE_BYTES
from mmkuka.krl_program._program import Program, parse
from mmkuka.krl_program._runner import (
    DEFAULT_MAX_STEPS,
    DEFAULT_WAIT_TIMEOUT,
    EXIT_REFUSED,
    Outcome,
    RunResult,
    Variables,
    run,
)

__all__ = [
    "DEFAULT_MAX_STEPS",
    "DEFAULT_WAIT_TIMEOUT",
    "EXIT_REFUSED",
    "MAX_CALL_DEPTH",
    "MAX_EXPRESSION_DEPTH",
    "MAX_NESTING",
    "MAX_SOURCE_BYTES",
    "CalibrationEvent",
    "Event",
    "KrlArgumentError",
    "KrlError",
    "KrlIndexError",
    "KrlLimitError",
    "KrlNameError",
    "KrlOverflowError",
    "KrlRuntimeError",
    "KrlSyntaxError",
    "KrlTypeError",
    "KrlUninitializedError",
    "KrlUnsupportedError",
    "KrlWaitTimeout",
    "KrlZeroDivisionError",
    "LineEvent",
    "Message",
    "MessageEvent",
    "MotionEvent",
    "MotionRecord",
    "Outcome",
    "PendingAction",
    "Program",
    "RoutineCall",
    "RoutineEvent",
    "RunResult",
    "SessionEvent",
    "Signals",
    "Variables",
    "parse",
    "run",
]
