"""Programs refused before anything runs: each with its exact message; hostile input
(huge files, deep nesting, binary junk) refused with a clear error, never a hang."""

from __future__ import annotations

from pathlib import Path

import pytest
from krl_testing import body, first_line, refusal, run_text, write

from mmkuka.krl_program import (
    MAX_NESTING,
    KrlLimitError,
    KrlOverflowError,
    KrlSyntaxError,
    KrlUnsupportedError,
    parse,
)

UNSUPPORTED = "not supported by mmkuka run: "

# (name, program, error class, the message's first line)
CASES: list[tuple[str, str, type, str]] = [
    ("circ", body("CIRC {X 1}, {X 2}"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}CIRC (circular motion); use PTP or LIN"),
    ("circ_rel lower case", body("circ_rel {X 1}, {X 2}"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}CIRC_REL (circular motion); use PTP or LIN"),
    ("spline", body("SPLINE\nENDSPLINE"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}spline motions (SPLINE blocks); use PTP or LIN"),
    ("slin", body("SLIN {X 1}"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}spline motions (SLIN); use LIN"),
    ("interrupt",
     "DEF prog()\n  GLOBAL INTERRUPT DECL 3 WHEN $STOPMESS==TRUE DO IR_STOPM ( )\nEND\n",
     KrlUnsupportedError, f"prog.src:2:10: {UNSUPPORTED}INTERRUPT (interrupts are not simulated)"),
    ("trigger", body("TRIGGER WHEN DISTANCE=0 DELAY=0 DO $OUT[1]=TRUE"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}TRIGGER (path-related switching actions)"),
    ("pulse", body("PULSE($OUT[1], TRUE, 0.5)"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}PULSE (timed outputs); set $OUT[n] and use WAIT SEC"),
    ("signal", "DEF prog()\n  SIGNAL Gripper $OUT[3]\nEND\n", KrlUnsupportedError,
     f"prog.src:2:3: {UNSUPPORTED}SIGNAL declarations; use $IN[n] and $OUT[n] directly"),
    ("struc", "DEF prog()\n  STRUC Point INT x, y\nEND\n", KrlUnsupportedError,
     f"prog.src:2:3: {UNSUPPORTED}STRUC (user structure types)"),
    ("elseif", body("IF TRUE THEN\nELSEIF FALSE THEN\nENDIF"), KrlUnsupportedError,
     f"prog.src:4:3: {UNSUPPORTED}ELSEIF: KRL has no ELSEIF; nest IF ... ELSE IF ... ENDIF "
     "ENDIF, or use SWITCH"),
    ("swrite", body('SWRITE(s[], state, offset, "%d", 5)'), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}SWRITE (string formatting)"),
    ("bas", body("BAS(#INITMOV, 0)"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}BAS (KUKA's motion-parameter package of the inline forms "
     "and the INI fold); write plain PTP/LIN lines"),
    ("external", "DEF prog()\n  EXT Gripper (INT :IN)\n  Gripper(1)\nEND\n", KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}Gripper: an external routine (EXT); its code is not in "
     "this file"),
    ("unknown routine", body("Gripper_Open()"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}Gripper_Open: no such routine in this file (mmkuka run knows "
     "the file's own DEFs, the Mech-Mind routines and MsgNotify/MsgState/MsgQuit)"),
    ("system variable", body("$VEL.CP = 0.2"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}system variable $VEL (mmkuka run has $FLAG[], $IN[], $OUT[], "
     "$POS_ACT and $AXIS_ACT)"),
    ("tool frame", body("LIN_REL {Z 10} #TOOL"), KrlUnsupportedError,
     f"prog.src:3:3: {UNSUPPORTED}LIN_REL ... #TOOL (motions relative to the tool)"),
    ("fdat used", "DEF prog()\n  DECL FDAT fd\n  x = fd\nEND\n", KrlUnsupportedError,
     f"prog.src:3:7: {UNSUPPORTED}fd is of type FDAT"),
    ("enum in expression", body("x = #BASE", "DECL INT x"), KrlUnsupportedError,
     f"prog.src:3:7: {UNSUPPORTED}enumeration values (#BASE) in expressions"),
    ("main with parameters", "DEF prog(a:IN)\n  DECL INT a\nEND\n", KrlUnsupportedError,
     f"prog.src:1:10: {UNSUPPORTED}prog takes parameters; the program's main DEF is started "
     "without arguments"),
    ("deffct first", "DEFFCT INT prog()\n  RETURN 1\nENDFCT\n", KrlUnsupportedError,
     f"prog.src:1:1: {UNSUPPORTED}the program's first routine is a DEFFCT; it must be a DEF"),
    ("missing ENDIF", body("IF TRUE THEN\n  x = 1", "DECL INT x"), KrlSyntaxError,
     "prog.src:5:1: syntax error: unexpected 'END'; expected ELSE, ENDIF or a statement"),
    ("= in a condition", body("IF x = 1 THEN\nENDIF", "DECL INT x"), KrlSyntaxError,
     "prog.src:3:8: syntax error: unexpected '='; expected THEN, '(', '.', '[' or an operator "
     "('==' compares, '=' assigns)"),
    ("ENDWHILE closing a FOR", body("FOR i = 1 TO 3\nENDWHILE", "DECL INT i"), KrlSyntaxError,
     "prog.src:4:3: syntax error: unexpected 'ENDWHILE'; expected ENDFOR or a statement"),
    ("WAIT without SEC", body("WAIT 1"), KrlSyntaxError,
     "prog.src:3:8: syntax error: unexpected '1'; expected FOR or SEC"),
    ("stray character", body("x = 1 @ 2", "DECL INT x"), KrlSyntaxError,
     "prog.src:3:9: syntax error: unexpected '@'; expected end of line or an operator"),
    ("end of file inside the DEF", "DEF prog()\n  x = 1\n", KrlSyntaxError,
     "prog.src:2:8: syntax error: unexpected end of file; expected END, a declaration or a "
     "statement"),
    ("text after END", "DEF prog()\nEND\nfoo\n", KrlSyntaxError,
     "prog.src:3:1: syntax error: unexpected 'foo'; expected DEF, DEFFCT, GLOBAL or end of file"),
    ("& line inside the DEF", "DEF prog()\n&REL 2\nEND\n", KrlSyntaxError,
     "prog.src:2:1: syntax error: unexpected '&REL 2'; expected END, a declaration or a statement"),
    ("EXIT outside a loop", body("EXIT"), KrlSyntaxError,
     "prog.src:3:3: EXIT outside a loop (LOOP, WHILE, FOR, REPEAT)"),
    ("GOTO into a block", body("GOTO Inside\nIF TRUE THEN\n  Inside:\nENDIF"), KrlSyntaxError,
     "prog.src:3:3: GOTO Inside: no label Inside in this block or an enclosing one of prog "
     "(KRL does not jump into a block)"),
    ("too few arguments", body("MSR_SW_PROJ(1,1)"), KrlSyntaxError,
     "prog.src:3:3: MSR_SW_PROJ takes 3 argument(s), 2 given: "
     "MSR_SW_PROJ(Robot_Id:IN,Job:IN,MSR_Status:OUT)"),
    ("a value for an OUT parameter", body("MSR_SW_PROJ(1,1,8105)"), KrlSyntaxError,
     "prog.src:3:19: MSR_Status is an OUT parameter: pass a variable, not a value"),
    ("Failed_Count without []", body("MSR_End_Measure(1,j,fc,s)", "DECL INT j, fc, s"),
     KrlSyntaxError,
     "prog.src:3:23: Failed_Count is an array parameter: pass a whole array, e.g. Failed_Count[]"),
    ("routine in an expression", body("x = MSR_SW_PROJ(1,1)", "DECL INT x"), KrlSyntaxError,
     "prog.src:3:7: MSR_SW_PROJ is called as a statement: its results come back in its OUT "
     "parameters"),
    ("declaration after a statement", body("x = 1\nDECL INT y", "DECL INT x"), KrlSyntaxError,
     "prog.src:4:3: declaration after the first statement: KRL declares every variable at the "
     "top of its DEF, before the first statement"),
    ("parameter without a type", "DEF prog()\nEND\nDEF Sub(a:IN)\nEND\n", KrlSyntaxError,
     "prog.src:3:9: parameter a has no declaration; declare its type in Sub, e.g. DECL INT a"),
    ("DEFFCT as a statement", "DEF prog()\n  F()\nEND\nDEFFCT INT F()\n  RETURN 1\nENDFCT\n",
     KrlSyntaxError, "prog.src:2:3: F is a DEFFCT: use its value (x = F(...))"),
    ("DEF in an expression", "DEF prog()\n  DECL INT x\n  x = S()\nEND\nDEF S()\nEND\n",
     KrlSyntaxError, "prog.src:3:7: S is a DEF: it has no value; call it as a statement"),
    ("RETURN value in a DEF", body("RETURN 5"), KrlSyntaxError,
     "prog.src:3:3: RETURN with a value in DEF prog: only a DEFFCT returns one"),
    ("STEP not a constant", body("FOR i = 1 TO 3 STEP n\nENDFOR", "DECL INT i, n"), KrlSyntaxError,
     "prog.src:3:23: FOR ... STEP needs a constant integer other than 0"),
    ("CASE not a constant", body("SWITCH i\nCASE n\nENDSWITCH", "DECL INT i, n"), KrlSyntaxError,
     "prog.src:4:8: CASE values must be constants (numbers or characters)"),
    ("integer too large", body("x = 99999999999", "DECL INT x"), KrlSyntaxError,
     "prog.src:3:7: integer 99999999999 is outside KRL's INT range"),
    ("declared twice", body("", "DECL INT x\nDECL REAL x"), KrlSyntaxError,
     "prog.src:3:13: x is declared twice"),
    ("DEF twice", "DEF prog()\nEND\nDEF PROG()\nEND\n", KrlSyntaxError,
     "prog.src:3:1: PROG is defined twice in this file"),
    ("writing a CONST", body("LIMIT = 2", "DECL CONST INT LIMIT = 3"), KrlSyntaxError,
     "prog.src:3:3: LIMIT is CONST"),
    ("no such component", body("p.Q = 1", "DECL E6POS p"), KrlSyntaxError,
     "prog.src:3:3: E6POS has no component Q"),
    ("component of an INT", body("p.X = 1", "DECL INT p"), KrlSyntaxError,
     "prog.src:3:3: p is INT, which has no components"),
    ("four dimensions", body("", "DECL INT a[2,2,2,2]"), KrlSyntaxError,
     "prog.src:2:12: a: KRL arrays have at most 3 dimensions"),
    ("whole array in arithmetic", body("x = a[] + 1", "DECL INT x, a[3]"), KrlSyntaxError,
     "prog.src:3:7: a whole array (name[]) goes only into a routine's parameter or takes a string"),
    ("$FLAG without index", body("b = $FLAG", "DECL BOOL b"), KrlSyntaxError,
     "prog.src:3:7: $FLAG needs an index, e.g. $FLAG[1]"),
    ("$IN written", body("$IN[1] = TRUE"), KrlSyntaxError, "prog.src:3:3: $IN is read-only"),
    ("label twice", body("A:\nA:"), KrlSyntaxError, "prog.src:4:3: label A is defined twice"),
]  # fmt: skip


@pytest.mark.parametrize(("program", "error", "message"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])  # fmt: skip
def test_refused_before_running_with_its_message(
    tmp_path: Path, program: str, error: type, message: str
) -> None:
    caught = refusal(tmp_path, program)
    assert type(caught) is error
    assert first_line(caught, tmp_path) == message
    assert caught.line == int(message.split(":")[1])


def test_at_least_forty_refusals_are_covered() -> None:
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)


def test_a_syntax_error_shows_the_line_a_caret_and_the_expected(tmp_path: Path) -> None:
    caught = refusal(tmp_path, body("IF x = 1 THEN\nENDIF", "DECL INT x"))
    lines = str(caught).split("\n")
    assert lines[1:] == ["      IF x = 1 THEN", "           ^"]
    assert caught.expected == ("THEN", "'('", "'.'", "'['", "an operator")
    assert (caught.path, caught.line, caught.column) == (str(tmp_path / "prog.src"), 3, 8)
    assert isinstance(caught, SyntaxError)


def test_refusal_in_the_dat_file_names_the_dat(tmp_path: Path) -> None:
    caught = refusal(tmp_path, "DEF prog()\nEND\n", "DEFDAT prog\n  DECL INT x = \nENDDAT\n")
    assert first_line(caught, tmp_path) == (
        "prog.dat:2:16: syntax error: unexpected end of line; expected an expression"
    )


def test_unsupported_is_also_not_implemented_error(tmp_path: Path) -> None:
    caught = refusal(tmp_path, body("CIRC {X 1}, {X 2}"))
    assert isinstance(caught, NotImplementedError) and isinstance(caught, SyntaxError)


# -- hostile input --------------------------------------------------------------------


def test_a_10_mb_program_is_refused_at_once(tmp_path: Path) -> None:
    path = tmp_path / "huge.src"
    line = "  x = x + 1 ; padding padding padding padding padding padding\n"
    path.write_text("DEF huge()\n" + line * (10_000_000 // len(line)) + "END\n", encoding="ascii")
    with pytest.raises(KrlLimitError) as caught:
        parse(path)
    size = path.stat().st_size
    assert str(caught.value) == (
        f"{path}: the file is {size} bytes; mmkuka run reads KRL files up to 1000000 bytes"
    )


def test_a_large_program_within_the_limit_parses(tmp_path: Path) -> None:
    statements = "x = x + 1\nIF x > 5 THEN\n  x = 0\nENDIF\n" * 2000  # about 75 KB
    program = parse(write(tmp_path, body(statements, "DECL INT x")))
    assert len(program.main.body.stmts) == 4000


@pytest.mark.parametrize("depth", [MAX_NESTING + 1, 5000])
def test_deeply_nested_blocks_are_refused(tmp_path: Path, depth: int) -> None:
    src = "DEF prog()\n" + "IF TRUE THEN\n" * depth + "ENDIF\n" * depth + "END\n"
    caught = refusal(tmp_path, src)
    assert isinstance(caught, KrlLimitError)
    assert first_line(caught, tmp_path) == (
        f"prog.src:{depth - MAX_NESTING + 1}:1: control structures nested deeper than 50 levels"
    )


def test_nesting_at_the_limit_runs(tmp_path: Path) -> None:
    src = "DEF prog()\nINT x\nx = 0\n" + "IF TRUE THEN\n" * MAX_NESTING + "x = 1\n"
    src += "ENDIF\n" * MAX_NESTING + "END\n"
    assert run_text(tmp_path, src).variables["x"] == 1


@pytest.mark.parametrize("depth", [51, 20_000])
def test_deeply_nested_expressions_are_refused(tmp_path: Path, depth: int) -> None:
    caught = refusal(tmp_path, body("x = " + "(" * depth + "1" + ")" * depth, "DECL INT x"))
    assert isinstance(caught, KrlLimitError)
    assert first_line(caught, tmp_path).endswith(": expression nested deeper than 50 levels")


def test_deep_recursion_is_a_runtime_error_not_a_crash(tmp_path: Path) -> None:
    src = "DEF prog()\n  Down(1)\nEND\nDEF Down(n:IN)\n  DECL INT n\n  Down(n + 1)\nEND\n"
    result = run_text(tmp_path, src)
    assert isinstance(result.error, KrlOverflowError)


def test_a_huge_array_is_a_runtime_error(tmp_path: Path) -> None:
    result = run_text(tmp_path, body("", "DECL INT a[100000,100000]"))
    assert first_line(result.error, tmp_path) == (  # type: ignore[arg-type]
        "prog.src:2:12: array INT[100000,100000] has more than 100000 elements"
    )


def test_binary_junk_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "junk.src"
    path.write_bytes(b"DEF junk()\n\x00\x01\x02\nEND\n")
    with pytest.raises(KrlSyntaxError) as caught:
        parse(path)
    assert str(caught.value) == f"{path}:2: the file holds a NUL byte: not a KRL text file"
    with pytest.raises(KrlSyntaxError) as caught:
        parse(tmp_path / "missing.src")
    assert str(caught.value).startswith(f"{tmp_path / 'missing.src'}: cannot read the program: ")
    path.write_bytes(bytes(range(1, 256)) * 10)
    with pytest.raises(KrlSyntaxError):
        parse(path)
