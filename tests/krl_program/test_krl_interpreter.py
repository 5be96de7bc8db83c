"""The interpreter: expressions, control flow, parameters, signals, waits, motions,
runtime errors, and the Mech-Mind routines' OUT semantics against the emulator."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from krl_testing import TEACHING_CELL, body, first_line, run_text

from mmkuka import Joints, Pose, SimulatedRobot, Workspace
from mmkuka.emulator import Emulator
from mmkuka.krl_program import (
    KrlArgumentError,
    KrlIndexError,
    KrlNameError,
    KrlOverflowError,
    KrlTypeError,
    KrlUninitializedError,
    KrlWaitTimeout,
    KrlZeroDivisionError,
    LineEvent,
    Outcome,
    PendingAction,
    Signals,
)


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator(cell=TEACHING_CELL) as server:
        yield server


def values(tmp_path: Path, statements: str, decls: str, **kwargs: object) -> dict[str, object]:
    result = run_text(tmp_path, body(statements, decls), **kwargs)
    assert result.ok, result.reason
    return dict(result.variables)


def error_of(tmp_path: Path, statements: str, decls: str = "") -> tuple[type, str]:
    result = run_text(tmp_path, body(statements, decls))
    assert result.outcome is Outcome.ERROR and result.error is not None
    assert result.exit_code == 3
    return type(result.error), first_line(result.error, tmp_path)


# -- expressions ---------------------------------------------------------------------


def test_integer_and_real_arithmetic(tmp_path: Path) -> None:
    v = values(
        tmp_path,
        """
        a = 7 / 2
        b = -7 / 2
        c = 7 DIV -2
        d = -7 MOD 3
        e = 7 MOD -3
        r = 7 / 2.0
        f = 2.5
        g = -2.5
        h = 2.4999
        i = 'H0F' B_AND 'B0101'
        j = 12 B_OR 3
        k = 6 B_EXOR 3
        m = B_NOT 0
        n = ABS(-4) + 2 * 3
        """,
        "DECL INT a, b, c, d, e, f, g, h, i, j, k, m, n\nDECL REAL r",
    )
    assert (v["a"], v["b"], v["c"], v["d"], v["e"]) == (3, -3, -3, -1, 1)
    assert (v["r"], v["f"], v["g"], v["h"]) == (3.5, 3, -3, 2)  # REAL -> INT rounds half away
    assert (v["i"], v["j"], v["k"], v["m"], v["n"]) == (5, 15, 5, -1, 10)


def test_comparisons_logic_and_builtins(tmp_path: Path) -> None:
    v = values(
        tmp_path,
        """
        c = "B"
        a = (c > "A") AND (c <> "C")
        b = NOT (1.5 >= 2) EXOR FALSE
        x = SQRT(16) + SIN(30) + COS(60) + TAN(45)
        y = ATAN2(1, 1) + ACOS(0)
        """,
        "DECL BOOL a, b\nDECL CHAR c\nDECL REAL x, y",
    )
    assert (v["a"], v["b"], v["c"]) == (True, True, "B")
    assert v["x"] == pytest.approx(6.0) and v["y"] == pytest.approx(135.0)


def test_strings_in_char_arrays(tmp_path: Path) -> None:
    v = values(
        tmp_path,
        """
        sn[] = "SN"
        n = StrAdd(sn[], "0042")
        long[] = "abcdef"
        long[] = "xy"
        same = StrComp(sn[], "sn0042", FALSE)
        exact = StrComp(sn[], "sn0042", TRUE)
        len = StrLen(long[])
        ok = StrClear(long[])
        first = sn[1]
        """,
        "DECL CHAR sn[10], long[6], first\nDECL INT n, len\nDECL BOOL same, exact, ok",
    )
    assert (v["sn"], v["n"], v["same"], v["exact"]) == ("SN0042", 6, True, False)
    assert (v["len"], v["long"], v["ok"], v["first"]) == (2, "", True, "S")


@pytest.mark.parametrize(
    ("statements", "decls", "error", "message"),
    [
        ("x = y + 1", "DECL INT x", KrlNameError,
         "prog.src:3:3: y is not declared (in prog or the .dat file)"),
        ("x = TRUE", "DECL INT x", KrlTypeError,
         "prog.src:3:3: x is INT; BOOL does not go into it"),
        ("x = 1\nb = x == 1 AND x == 2", "DECL INT x\nDECL BOOL b", KrlTypeError,
         "prog.src:5:3: AND needs BOOL operands, not INT and INT (comparisons bind last in "
         "KRL: write (a==1) AND (b==2))"),
        ("a[4] = 1", "DECL INT a[3]", KrlIndexError,
         "prog.src:3:3: a[4]: index 4 is outside 1..3"),
        ("x = 0\nx = 10 / x", "DECL INT x", KrlZeroDivisionError,
         "prog.src:4:3: division by zero (10 / 0)"),
        ("r = 1.0 / 0", "DECL REAL r", KrlZeroDivisionError,
         "prog.src:3:3: division by zero (1 / 0)"),
        ("x = x + 1", "DECL INT x", KrlUninitializedError, "prog.src:3:3: x has no value yet"),
        ("x = 2147483647\nx = x + 1", "DECL INT x", KrlOverflowError,
         "prog.src:4:3: INT overflow: 2147483648 is outside -2147483648..2147483647"),
        ('s[] = "twelve chars"', "DECL CHAR s[5]", KrlIndexError,
         "prog.src:3:3: the string 'twelve chars' has 12 characters; the array holds 5"),
        ("IF 1 THEN\nENDIF", "", KrlTypeError,
         "prog.src:3:3: the IF condition must be BOOL, not INT"),
        ("i = 1\nPTP i", "DECL INT i", KrlTypeError,
         "prog.src:4:3: PTP needs a position (POS, E6POS, FRAME, AXIS, E6AXIS), not INT"),
        ("r = SQRT(-1)", "DECL REAL r", KrlTypeError,
         "prog.src:3:3: SQRT of a negative number (-1)"),
    ],
)  # fmt: skip
def test_runtime_errors_stop_at_the_line_and_name_it(
    tmp_path: Path, statements: str, decls: str, error: type, message: str
) -> None:
    assert error_of(tmp_path, statements, decls) == (error, message)


def test_a_runtime_error_stops_the_program_there(tmp_path: Path) -> None:
    result = run_text(tmp_path, body("x = 1\nx = x / 0\nx = 3", "DECL INT x"))
    assert result.outcome is Outcome.ERROR and result.line == 4
    assert result.variables["x"] == 1 and result.steps == 2


# -- control flow ----------------------------------------------------------------------


def test_loops_exit_for_step_repeat(tmp_path: Path) -> None:
    v = values(
        tmp_path,
        """
        n = 0
        LOOP
          n = n + 1
          IF n >= 5 THEN
            EXIT
          ENDIF
        ENDLOOP
        total = 0
        FOR i = 10 TO 1 STEP -3
          total = total + i
        ENDFOR
        w = 0
        WHILE TRUE
          w = w + 2
          IF w > 6 THEN
            EXIT
          ENDIF
        ENDWHILE
        r = 0
        REPEAT
          r = r + 1
        UNTIL r == 3
        FOR j = 1 TO 0
          r = 100
        ENDFOR
        """,
        "DECL INT n, total, i, w, r, j",
    )
    assert (v["n"], v["total"], v["i"], v["w"], v["r"], v["j"]) == (5, 22, -2, 8, 3, 1)


def test_switch_case_default_and_goto(tmp_path: Path) -> None:
    v = values(
        tmp_path,
        """
        trace = 0
        k = 0
        Again:
        k = k + 1
        SWITCH k
        CASE 1
          trace = trace * 10 + 1
        CASE 2, 3
          trace = trace * 10 + 2
        DEFAULT
          trace = trace * 10 + 9
        ENDSWITCH
        IF k < 4 THEN
          GOTO Again
        ENDIF
        c = "b"
        SWITCH c
        CASE "a"
          letter = 1
        CASE "b"
          letter = 2
        ENDSWITCH
        FOR i = 1 TO 10
          IF i == 3 THEN
            GOTO Finished
          ENDIF
        ENDFOR
        Finished:
        """,
        "DECL INT trace, k, letter, i\nDECL CHAR c",
    )
    assert (v["trace"], v["letter"], v["i"]) == (1229, 2, 3)


def test_subroutines_in_and_out_parameters(tmp_path: Path) -> None:
    src = """\
    DEF Main( )
      DECL INT a, b, arr[3]
      DECL E6POS p
      a = 1
      b = 0
      Work(a, b, arr[], arr[2], p.X)
      fact = Factorial(5)
    END
    DEF Work(x:IN, y:OUT, list[]:OUT, elem:OUT, comp:OUT)
      DECL INT x, y, list[], elem
      DECL REAL comp
      x = 100
      y = x + 1
      list[1] = 7
      elem = 8
      comp = 2.5
    END
    DEFFCT INT Factorial(n:IN)
      DECL INT n
      IF n <= 1 THEN
        RETURN 1
      ENDIF
      RETURN n * Factorial(n - 1)
    ENDFCT
    """
    result = run_text(tmp_path, src, "DEFDAT Main\n  DECL INT fact\nENDDAT\n")
    assert result.ok, result.reason
    v = result.variables
    assert (v["a"], v["b"], v["arr"], v["p"]["X"], v["fact"]) == (1, 101, (7, 8, None), 2.5, 120)


def test_scopes_and_call_errors(tmp_path: Path) -> None:
    src = """\
    DEF Main( )
      DECL INT secret
      secret = 1
      Peek()
    END
    DEF Peek( )
      DECL INT x
      x = secret
    END
    """
    result = run_text(tmp_path, src)
    assert first_line(result.error, tmp_path) == (  # type: ignore[arg-type]
        "prog.src:8:3: secret is not declared (in Peek or the .dat file)"
    )
    deep = "DEF Main( )\n  Down()\nEND\nDEF Down( )\n  Down()\nEND\n"
    result = run_text(tmp_path, deep)
    assert isinstance(result.error, KrlOverflowError)
    assert first_line(result.error, tmp_path) == "prog.src:5:3: calls nested deeper than 50 (Down)"
    no_return = "DEF Main( )\n  DECL INT x\n  x = F()\nEND\nDEFFCT INT F( )\n  CONTINUE\nENDFCT\n"
    result = run_text(tmp_path, no_return)
    assert first_line(result.error, tmp_path) == (  # type: ignore[arg-type]
        "prog.src:3:3: DEFFCT F reached ENDFCT without RETURN"
    )
    mismatch = (
        "DEF Main( )\n  DECL REAL r\n  Set(r)\nEND\nDEF Set(v:OUT)\n  DECL INT v\n  v = 1\nEND\n"
    )
    result = run_text(tmp_path, mismatch)
    assert first_line(result.error, tmp_path) == (  # type: ignore[arg-type]
        "prog.src:3:3: OUT parameter v is INT; r is REAL (an OUT argument must have the "
        "parameter's type)"
    )


# -- halt, limits, stop, step ------------------------------------------------------------


def test_halt_max_steps_stop_and_step_prompt(tmp_path: Path) -> None:
    result = run_text(tmp_path, body("x = 1\nHALT\nx = 2", "DECL INT x"))
    assert (result.outcome, result.exit_code, result.line, result.variables["x"]) == (
        Outcome.HALT, 1, 4, 1,
    )  # fmt: skip
    result = run_text(tmp_path, body("LOOP\nENDLOOP"), max_steps=50)
    assert (result.outcome, result.exit_code, result.steps) == (Outcome.MAX_STEPS, 4, 50)
    assert result.reason == "--max-steps 50 reached"
    stop = threading.Event()
    lines: list[int] = []

    def observe(event: object) -> None:
        if isinstance(event, LineEvent):
            lines.append(event.line)
            if len(lines) == 3:
                stop.set()  # as Ctrl-C does: the run ends before the next statement

    result = run_text(
        tmp_path, body("LOOP\n  n = 1\nENDLOOP", "DECL INT n"), stop=stop, observer=observe
    )
    assert (result.outcome, result.exit_code, lines) == (Outcome.STOPPED, 130, [3, 4, 3])
    asked: list[PendingAction] = []

    def before(action: PendingAction) -> bool:
        asked.append(action)
        return len(asked) < 2

    result = run_text(tmp_path, body("PTP {A1 1}\nPTP {A1 2}\nPTP {A1 3}"), before=before)
    assert [(a.kind, a.line, a.text) for a in asked] == [
        ("motion", 3, "PTP {A1 1}"), ("motion", 4, "PTP {A1 2}"),
    ]  # fmt: skip
    assert result.outcome is Outcome.STOPPED and len(result.motions) == 1


def test_wait_sec_uses_the_given_sleep(tmp_path: Path) -> None:
    slept: list[float] = []
    result = run_text(tmp_path, body("WAIT SEC 0.12\nWAIT SEC 0"), sleep=slept.append)
    assert result.ok and sum(slept) == pytest.approx(0.12) and max(slept) <= 0.05


# -- signals ----------------------------------------------------------------------------


def test_inputs_outputs_flags_and_settings(tmp_path: Path) -> None:
    src = body(
        """
        WAIT FOR $IN[3] AND NOT $IN[4]
        $OUT[7] = $IN[3]
        $FLAG[5] = TRUE
        got = $FLAG[5] AND Ready
        """,
        "DECL BOOL got",
    )
    dat = "DEFDAT prog\n  DECL BOOL Ready=FALSE\nENDDAT\n"
    result = run_text(tmp_path, src, dat, settings=["$IN[3]=TRUE", "Ready = TRUE"])
    assert result.ok
    assert (result.inputs, result.outputs, result.flags) == ((3,), (7,), (5,))
    assert result.variables["got"] is True


def test_wait_for_a_condition_that_never_comes_true_is_bounded(tmp_path: Path) -> None:
    result = run_text(tmp_path, body("WAIT FOR $IN[1]"), wait_timeout=0.05)
    assert isinstance(result.error, KrlWaitTimeout) and isinstance(result.error, TimeoutError)
    assert first_line(result.error, tmp_path) == (
        "prog.src:3:3: WAIT FOR still FALSE after 0.05 s (the wait timeout): nothing in this "
        "run changed it (set inputs with --set '$IN[n]=TRUE')"
    )


def test_wait_for_an_input_another_thread_sets(tmp_path: Path) -> None:
    signals = Signals()
    timer = threading.Timer(0.05, lambda: signals.inputs.__setitem__(2, True))
    timer.start()
    try:
        result = run_text(
            tmp_path, body("WAIT FOR $IN[2]\n$OUT[1] = TRUE"), signals=signals, wait_timeout=10
        )
    finally:
        timer.cancel()
    assert result.ok and result.outputs == (1,)


def test_in_is_read_only_for_the_program(tmp_path: Path) -> None:
    from krl_testing import refusal

    assert first_line(refusal(tmp_path, body("$IN[1] = TRUE")), tmp_path) == (
        "prog.src:3:3: $IN is read-only"
    )


# -- motions ----------------------------------------------------------------------------


def test_motions_are_recorded_and_move_the_robot(tmp_path: Path) -> None:
    robot = SimulatedRobot()
    result = run_text(
        tmp_path,
        body(
            """
            PTP {X 500, Y 0, Z 800}
            LIN {E6POS: Y 100} C_DIS
            LIN_REL {Z -50, A 10} #BASE
            PTP_REL {X 1}
            PTP {A1 10, A6 -5}
            PTP_REL {A2 5}
            here = $POS_ACT
            axes = $AXIS_ACT
            """,
            "DECL E6POS here\nDECL E6AXIS axes",
        ),
        robot=robot,
    )
    assert result.ok, result.reason
    targets = [(m.kind, m.target) for m in result.motions]
    assert targets == [
        ("PTP", Pose(500, 0, 800, 180, 0, 180)),
        ("LIN", Pose(500, 100, 800, 180, 0, 180)),
        ("LIN_REL", Pose(500, 100, 750, 190, 0, 180)),
        ("PTP_REL", Pose(501, 100, 750, 190, 0, 180)),
        ("PTP", Joints(10, -90, 90, 0, 90, -5)),
        ("PTP_REL", Joints(10, -85, 90, 0, 90, -5)),
    ]
    assert [m.options for m in result.motions][1:3] == [("C_DIS",), ("#BASE",)]
    assert [m.target for m in robot.trajectory] == [t for _, t in targets]
    assert result.variables["here"]["X"] == 501.0 and result.variables["axes"]["A2"] == -85.0


def test_motion_errors(tmp_path: Path) -> None:
    result = run_text(tmp_path, body("LIN {A1 10}"))
    assert first_line(result.error, tmp_path) == (  # type: ignore[arg-type]
        "prog.src:3:3: LIN needs a Cartesian target (POS, E6POS, FRAME), not joints"
    )
    fenced = SimulatedRobot(workspace=Workspace(x=(0, 1000)))
    result = run_text(tmp_path, body("PTP {X 500}\nPTP {X 2000}\nPTP {X 600}"), robot=fenced)
    assert result.outcome is Outcome.ERROR and result.line == 4
    assert first_line(result.error, tmp_path) == (  # type: ignore[arg-type]
        "prog.src:4:3: PTP to {X 2000.000, Y 0.000, Z 1000.000, A 180.000, B 0.000, "
        "C 180.000}: the robot did not reach the target"
    )
    assert [m.reached for m in result.motions] == [True, False]


# -- the Mech-Mind routines ----------------------------------------------------------------


def test_out_parameters_are_written_back(tmp_path: Path, emulator: Emulator) -> None:
    src = body(
        """
        MM_Init_Socket("XML_Kuka_MSR",20,30,5)
        MSR_SW_PROJ(1,1,MSR_Status)
        MSR_Start_Measure(1,"zcl","ABC",2,10,20,30,40,50,60,70,80,MSR_Continuous_Mode,Results[1])
        FOR i = 1 TO 3
          MSR_Measure_Feature(1,i,Results[i + 1])
        ENDFOR
        MSR_End_Measure(1,MSR_Judge,Failed_Count[],MSR_Status)
        Sn[] = "ABC"
        MSR_View_Piece_Data(1,Sn[],View)
        MSR_View_Piece_Data(1,"NOSUCH",View2)
        """,
        "DECL INT MSR_Status, MSR_Continuous_Mode, MSR_Judge, i, View, View2\n"
        "DECL INT Results[4], Failed_Count[5]\nDECL CHAR Sn[30]",
    )
    result = run_text(tmp_path, src, host=emulator.host, port=emulator.port)
    assert result.ok, result.reason
    v = result.variables
    assert (v["MSR_Status"], v["MSR_Continuous_Mode"], v["MSR_Judge"]) == (8102, 0, 0)
    assert v["Results"] == (8100, 8101, 8101, 8101)
    assert v["Failed_Count"] == (2, 1, 0, None, None)  # filled 1-based, the rest untouched
    assert (v["View"], v["View2"]) == (8104, 8004)
    assert [c.request for c in result.calls[1:]] == [
        e.request + b"\r\n" for e in emulator.exchanges
    ]
    end = result.calls[6]
    assert (end.routine, end.line, end.status, end.reply) == (
        "MSR_End_Measure", 11, 8102, b"803,8102,0,2,1,0",
    )  # fmt: skip
    assert dict(end.outputs) == {"Judge": 0, "Failed_Count": (2, 1, 0), "MSR_Status": 8102}


def test_minus_99_and_error_codes_drive_the_program_like_the_controller(
    tmp_path: Path, emulator: Emulator
) -> None:
    src = body(
        """
        MM_Init_Socket("XML_Kuka_MSR",20,30,5)
        MSR_SW_PROJ(1,1,MSR_Status)
        Tries = 0
        REPEAT
          Tries = Tries + 1
          MSR_Start_Measure(1,"zcl","R1",1,0,0,0,0,0,0,0,0,Mode,MSR_Status)
        UNTIL (MSR_Status<>-99) OR (Tries>=3)
        MSR_Measure_Feature(1,99,MSR_Status)
        IF MSR_Status==8006 THEN
          Missing = TRUE
        ENDIF
        """,
        "DECL INT MSR_Status, Mode, Tries\nDECL BOOL Missing",
    )
    emulator.inject("MSR_Start_Measure", "close", count=2)
    result = run_text(tmp_path, src, host=emulator.host, port=emulator.port)
    assert result.ok, result.reason
    v = result.variables
    assert (v["Tries"], v["Mode"], v["Missing"]) == (3, 0, True)
    starts = [c for c in result.calls if c.routine == "MSR_Start_Measure"]
    assert [c.status for c in starts] == [-99, -99, 8100]
    assert starts[0].error is not None and starts[0].error.startswith("CommunicationError")
    assert [e.request for e in emulator.exchanges].count(b"801,1,zcl,R1,1,0,0,0,0,0,0,0,0") == 3


def test_flags_of_mm_init_socket_are_the_session_s(tmp_path: Path, emulator: Emulator) -> None:
    src = body(
        """
        MM_Init_Socket("XML_Kuka_MSR",20,30,5)
        $FLAG[20] = TRUE
        Before = $FLAG[20]
        MSR_SW_PROJ(1,1,MSR_Status)
        After = $FLAG[20] OR $FLAG[30]
        $FLAG[21] = TRUE
        """,
        "DECL INT MSR_Status\nDECL BOOL Before, After",
    )
    result = run_text(tmp_path, src, host=emulator.host, port=emulator.port)
    # The connection of MSR_SW_PROJ opened and closed: EthernetKRL's alive flag is off
    # again, and the reply was read, so the receive flag is off too.
    assert (result.variables["Before"], result.variables["After"]) == (True, False)
    assert result.flags == (21,)


def test_routine_errors_stop_the_run_before_anything_is_sent(
    tmp_path: Path, emulator: Emulator
) -> None:
    result = run_text(tmp_path, body("MSR_SW_PROJ(1,1,s)", "DECL INT s"))
    assert first_line(result.error, tmp_path) == (  # type: ignore[arg-type]
        "prog.src:3:3: MSR_SW_PROJ before MM_Init_Socket: the routines need its configuration"
    )
    src = body('MM_Init_Socket("XML_Kuka_MSR",20,30,5)\nMSR_Measure_Feature(1,0,s)', "DECL INT s")
    result = run_text(tmp_path, src, host=emulator.host, port=emulator.port)
    assert isinstance(result.error, KrlArgumentError) and isinstance(result.error, ValueError)
    assert first_line(result.error, tmp_path) == (
        "prog.src:4:3: MSR_Measure_Feature: MSR_Measure_Feature.Index_Num=0 is invalid: "
        "integer 1..999 (the feature index) (checked before sending: nothing was sent)"
    )
    assert emulator.exchanges == []
    result = run_text(
        tmp_path,
        body('MM_Init_Socket("XML_Kuka_MSR",21,30,5)'),
        host=emulator.host,
        port=emulator.port,
    )
    assert first_line(result.error, tmp_path).startswith(  # type: ignore[arg-type]
        "prog.src:3:3: MM_Init_Socket: "
    ) and "Alive_Flag=21 was given" in str(result.error)


def test_mm_calib_drives_the_robot_interface(tmp_path: Path) -> None:
    robot = SimulatedRobot()
    src = body(
        'MM_Init_Socket("XML_Kuka_MSR",20,30,5)\nMM_Calib(2,1,2,0,TOP_Status)\nMM_Calib(1,2,0,0)',
        "DECL INT TOP_Status",
    )
    slept: list[float] = []
    with Emulator() as server:  # the built-in cell has the calibration points
        result = run_text(
            tmp_path, src, host=server.host, port=server.port, robot=robot, sleep=slept.append
        )
    assert result.ok, result.reason
    assert result.variables["TOP_Status"] == 7101
    calib = [m for m in result.motions if m.source == "MM_Calib"]
    assert len(calib) == 26 and {m.kind for m in calib} == {"PTP", "LIN"}
    assert robot.trajectory[-1].target == calib[-1].target
    assert slept == [2.0] * 12  # Wait_time 2 s after each of the 12 points, 0 in the second
