"""The KRL grammar: every statement form parses into the right tree; case, comments,
folds, header lines, line endings, aggregates and .dat files."""

from __future__ import annotations

from pathlib import Path

from krl_testing import body, run_text, write

from mmkuka.krl_program import _ast as ast
from mmkuka.krl_program import parse, run

EVERY_STATEMENT = """\
&ACCESS RVP
&REL 1
&PARAM EDITMASK = *
DEF Forms( )
  ;FOLD declarations
  DECL INT i, n, a[3], grid[2,3]
  INT j
  DECL REAL r
  BOOL b = FALSE
  DECL CHAR c, text[20]
  DECL E6POS p
  DECL AXIS home = {A1 0, A2 -90, A3 90, A4 0, A5 0, A6 0}
  DECL GLOBAL CONST INT LIMIT = 3
  EXT BAS (BAS_COMMAND :IN,REAL :IN )
  ;ENDFOLD
  i = 1
  a[1] = 2
  grid[2,3] = 5
  p.X = 10.0 * i
  text[] = "abc"
  Sub(i, n)
  IF i == 1 THEN
    n = 1
  ELSE
    n = 2
  ENDIF
  IF b THEN
  ENDIF
  WHILE i < LIMIT
    i = i + 1
  ENDWHILE
  LOOP
    EXIT
  ENDLOOP
  FOR j = 10 TO 1 STEP -3
  ENDFOR
  REPEAT
    i = i - 1
  UNTIL i <= 0
  SWITCH n
  CASE 1, 2
    n = 3
  CASE 4
  DEFAULT
    n = 0
  ENDSWITCH
  GOTO Done
  n = 99
  Done:
  WAIT SEC 0
  WAIT FOR TRUE
  PTP home
  LIN {X 1, Y 2, Z 3} C_DIS
  PTP_REL {A1 5}
  LIN_REL {Z 10} #BASE
  CONTINUE
  r = Twice(2.5)
  MsgNotify("hello")
  RETURN
  HALT
END

DEF Sub(x:IN, y:OUT)
  DECL INT x, y
  y = x + 1
END

DEFFCT REAL Twice(v:IN)
  DECL REAL v
  RETURN 2 * v
ENDFCT
"""


def test_every_statement_form_parses_into_its_node(tmp_path: Path) -> None:
    program = parse(write(tmp_path, EVERY_STATEMENT))
    assert [r.name for r in program.source.routines] == ["Forms", "Sub", "Twice"]
    assert program.source.headers == ("&ACCESS RVP", "&REL 1", "&PARAM EDITMASK = *")
    main = program.main
    kinds = [type(s).__name__ for s in main.body.stmts]
    assert kinds == [
        "Assign", "Assign", "Assign", "Assign", "Assign", "CallStmt", "If", "If", "While",
        "Loop", "For", "Repeat", "Switch", "Goto", "Assign", "Label", "WaitSec", "WaitFor",
        "Motion", "Motion", "Motion", "Motion", "Continue", "Assign", "CallStmt", "Return",
        "Halt",
    ]  # fmt: skip
    assert [d.type_name for d in main.decls] == [
        "INT", "INT", "REAL", "BOOL", "CHAR", "E6POS", "AXIS", "INT"
    ]  # fmt: skip
    assert main.decls[-1].is_global and main.decls[-1].is_const
    assert main.decls[0].items[3].dims == (2, 3)
    assert main.externals[0].text == "EXT BAS (BAS_COMMAND :IN,REAL :IN )"
    motions = [s for s in main.body.stmts if isinstance(s, ast.Motion)]
    assert [(m.kind, m.options) for m in motions] == [
        ("PTP", ()), ("LIN", ("C_DIS",)), ("PTP_REL", ()), ("LIN_REL", ("#BASE",)),
    ]  # fmt: skip
    for_stmt = next(s for s in main.body.stmts if isinstance(s, ast.For))
    assert isinstance(for_stmt.step, ast.IntLit) and for_stmt.step.value == -3
    switch = next(s for s in main.body.stmts if isinstance(s, ast.Switch))
    assert [len(values) for values, _, _ in switch.cases] == [2, 1]
    assert switch.default is not None
    sub, twice = program.routines["SUB"], program.routines["TWICE"]
    assert [(p.name, p.direction) for p in sub.params] == [("x", "IN"), ("y", "OUT")]
    assert twice.return_type == "REAL" and twice.is_function
    assert main.body.labels == {"DONE": 15}
    assert program.line_text(22) == "IF i == 1 THEN"


def test_every_statement_form_runs(tmp_path: Path) -> None:
    result = run_text(tmp_path, EVERY_STATEMENT)
    assert result.outcome.value == "end"  # RETURN in the main DEF ends it before HALT
    v = result.variables
    assert (v["i"], v["n"], v["a"], v["text"], v["r"]) == (0, 3, (2, None, None), "abc", 5.0)
    assert v["grid"] == ((None, None, None), (None, None, 5))
    assert v["p"]["X"] == 10.0 and v["LIMIT"] == 3
    assert [m.kind for m in result.motions] == ["PTP", "LIN", "PTP_REL", "LIN_REL"]
    assert [m.text for m in result.messages] == ["hello"]


def test_keywords_and_names_are_case_insensitive(tmp_path: Path) -> None:
    src = """\
    def Mixed( )
      decl int Counter
      Decl Real Total
      COUNTER = 0
      total = 0
      For counter = 1 to 4 Step 1
        If (COUNTER mod 2) == 0 Then
          TOTAL = Total + Counter
        EndIf
      EndFor
      while counter > 0
        counter = counter - 1
      endwhile
    end
    """
    result = run_text(tmp_path, src)
    assert result.ok
    assert result.variables["counter"] == 0 and result.variables["TOTAL"] == 6.0
    assert list(result.variables) == ["Counter", "Total"]  # names as declared


def test_comments_folds_blank_lines_and_crlf(tmp_path: Path) -> None:
    src = (
        "&ACCESS RVP\r\n"
        "; a comment before the DEF\r\n"
        "DEF Folded( ) ; trailing comment\r\n"
        "  DECL INT x\r\n"
        "\r\n"
        "  ;FOLD PTP HOME Vel= 100 % DEFAULT;%{PE}%MKUKATPBASIS,%CMOVE,%VPTP,%P 1:PTP\r\n"
        "  x = 1 ; the fold's content is code\r\n"
        "      ;   an indented comment with ; semicolons ;\r\n"
        "  ;ENDFOLD\r\n"
        "  x = x + 1;no space before the comment\r\n"
        "\r\n"
        "END\r\n"
        "; after the END\r\n"
    )
    path = tmp_path / "folded.src"
    path.write_bytes(src.encode("ascii"))
    result = run(path, sleep=None)
    assert result.ok and result.variables["x"] == 2
    assert parse(path).line_text(7) == "x = 1 ; the fold's content is code"


def test_a_last_line_without_newline_and_a_latin1_comment(tmp_path: Path) -> None:
    path = tmp_path / "prog.src"
    path.write_bytes("DEF prog()\n  ; Zähler für Teile\n  INT x\n  x = 5\nEND".encode("latin-1"))
    assert run(path, sleep=None).variables["x"] == 5


def test_aggregates_partial_aggregates_and_components(tmp_path: Path) -> None:
    src = body(
        """
        p = {X 500, Y 0, Z 100, A 0, B 90, C 0}
        q = {E6POS: X 1, Y 2}
        q = {Z 3}
        f = p
        FOR i = 1 TO 3
          pts[i] = {X 100 * i}
          pts[i].Y = 10.0 * i
        ENDFOR
        ax = {A1 10, A6 -5}
        ax.A2 = ax.A1 + 1
        n = p.S
        """,
        "DECL E6POS p, q, pts[3]\nDECL FRAME f\nDECL E6AXIS ax\nDECL INT i, n",
    )
    result = run_text(tmp_path, src)
    assert result.outcome.value == "error"  # p.S was never given a value
    assert str(result.error).endswith("p.S has no value yet")
    v = result.variables
    assert v["p"]["X"] == 500.0 and v["p"]["B"] == 90.0
    assert (v["q"]["X"], v["q"]["Y"], v["q"]["Z"], v["q"]["A"]) == (1.0, 2.0, 3.0, None)
    assert v["f"] == {"X": 500.0, "Y": 0.0, "Z": 100.0, "A": 0.0, "B": 90.0, "C": 0.0}
    assert [(pt["X"], pt["Y"]) for pt in v["pts"]] == [(100.0, 10.0), (200.0, 20.0), (300.0, 30.0)]
    assert (v["ax"]["A1"], v["ax"]["A2"], v["ax"]["A6"]) == (10.0, 11.0, -5.0)


def test_the_dat_file_beside_the_src(tmp_path: Path) -> None:
    src = """\
    DEF Cell( )
      Count = Count + 1
      Name[] = "second"
      Bump()
    END
    DEF Bump( )
      Count = Count * 10
    END
    """
    dat = """\
    &ACCESS RVP
    DEFDAT Cell PUBLIC
      ;FOLD EXTERNAL DECLARATIONS
      EXT BAS (BAS_COMMAND :IN,REAL :IN )
      ;ENDFOLD
      DECL INT Count=1
      DECL GLOBAL REAL Speed=0.5
      DECL CHAR Name[10]
      Name[1]="f"
      DECL INT Limits[3]
      Limits[1]=5
      Limits[3]=-7
      DECL E6POS XP1={X 1.5,Y -2.0,Z 3.25,A 0.0,B 0.0,C 0.0,S 2,T 10,E1 0.0}
      DECL FDAT FP1={TOOL_NO 1,BASE_NO 0,IPO_FRAME #BASE,POINT2[] " ",TQ_STATE FALSE}
    ENDDAT
    """
    path = write(tmp_path, src, dat, name="Cell")
    program = parse(path)
    assert program.dat_path == str(tmp_path / "Cell.dat")
    result = run(program, sleep=None)
    assert result.ok
    v = result.variables
    assert (v["count"], v["Speed"], v["Name"], v["Limits"]) == (20, 0.5, "second", (5, None, -7))
    assert v["XP1"]["S"] == 2 and v["XP1"]["Z"] == 3.25
    assert "FP1" not in v  # an FDAT is not run; a program using it is refused


def test_a_dat_found_whatever_the_case_of_its_extension(tmp_path: Path) -> None:
    path = write(tmp_path, "DEF P()\n  x = x + 1\nEND\n", name="P")
    (tmp_path / "P.DAT").write_text("DEFDAT P\n  DECL INT x=41\nENDDAT\n", encoding="utf-8")
    assert run(path, sleep=None).variables["x"] == 42


def test_number_literals(tmp_path: Path) -> None:
    src = body(
        "a = 'H1F'\nb = 'B1010'\nc = -2147483648\nr = 1.5E3\ns = .25\nt = 7.",
        "DECL INT a, b, c\nDECL REAL r, s, t",
    )
    v = run_text(tmp_path, src).variables
    assert (v["a"], v["b"], v["c"], v["r"], v["s"], v["t"]) == (31, 10, -(2**31), 1500.0, 0.25, 7.0)


def test_operator_priorities_are_krl_s(tmp_path: Path) -> None:
    # KRL: NOT; * /; + -; AND; EXOR; OR; comparisons last.
    src = body(
        """
        a = 2 + 3 * 4
        b = (2 + 3) * 4
        c = 10 - 4 - 3
        d = 7 / 2 * 2
        e = (a == 14) AND NOT (b == 14)
        f = TRUE OR FALSE AND FALSE
        g = TRUE EXOR TRUE OR TRUE
        h = 1 + 1 == 2
        """,
        "DECL INT a, b, c, d\nDECL BOOL e, f, g, h",
    )
    v = run_text(tmp_path, src).variables
    assert (v["a"], v["b"], v["c"], v["d"]) == (14, 20, 3, 6)
    assert (v["e"], v["f"], v["g"], v["h"]) == (True, True, True, True)
