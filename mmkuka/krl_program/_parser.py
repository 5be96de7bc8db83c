"""Parse a KRL ``.src`` file (and the ``.dat`` beside it) into the syntax tree.

The grammar is ``krl.lark`` beside this module, run by lark's LALR(1) parser with an
embedded transformer: each rule's callback builds the :mod:`~mmkuka.krl_program._ast`
node at once, so no lark tree is kept and nothing recurses, however deep the program
nests. Limits are checked while the nodes are built (file size before anything,
block nesting and expression depth as they grow), so a hostile program is refused
quickly with a clear message.

Errors name the file, line and column: a syntax error shows the offending text and
what was expected there; a construct KRL has but mmkuka run does not execute is
refused as ``not supported by mmkuka run: ...``.
"""

from __future__ import annotations

import functools
import importlib.resources
import logging
import os
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import attrs
import lark
from lark import Token

from mmkuka.krl_program import _ast as ast
from mmkuka.krl_program._errors import KrlLimitError, KrlSyntaxError, KrlUnsupportedError

__all__ = [
    "MAX_EXPRESSION_DEPTH",
    "MAX_NESTING",
    "MAX_SOURCE_BYTES",
    "UNSUPPORTED",
    "find_dat",
    "parse_dat",
    "parse_setting",
    "parse_src",
    "read_source",
]

log = logging.getLogger("mmkuka.krl_program")

MAX_SOURCE_BYTES = 1_000_000
"""Largest ``.src`` or ``.dat`` file read (1 MB; real KRL modules are far smaller)."""

MAX_NESTING = 50
"""Most control structures (IF, loops, SWITCH) nested inside one another."""

MAX_EXPRESSION_DEPTH = 50
"""Most operators and parentheses nested in one expression."""

INT_MAX = 2**31 - 1

UNSUPPORTED: dict[str, str] = {
    "CIRC": "CIRC (circular motion); use PTP or LIN",
    "CIRC_REL": "CIRC_REL (circular motion); use PTP or LIN",
    "SPLINE": "spline motions (SPLINE blocks); use PTP or LIN",
    "ENDSPLINE": "spline motions (SPLINE blocks); use PTP or LIN",
    "SPL": "spline motions (SPL); use PTP or LIN",
    "SLIN": "spline motions (SLIN); use LIN",
    "SCIRC": "spline motions (SCIRC); use PTP or LIN",
    "SPTP": "spline motions (SPTP); use PTP",
    "SLIN_REL": "spline motions (SLIN_REL); use LIN_REL",
    "SCIRC_REL": "spline motions (SCIRC_REL); use PTP or LIN",
    "SPTP_REL": "spline motions (SPTP_REL); use PTP_REL",
    "PTP_SPLINE": "spline motions (PTP_SPLINE blocks); use PTP",
    "ENDPTP_SPLINE": "spline motions (PTP_SPLINE blocks); use PTP",
    "INTERRUPT": "INTERRUPT (interrupts are not simulated)",
    "TRIGGER": "TRIGGER (path-related switching actions)",
    "BRAKE": "BRAKE (interrupt handling)",
    "RESUME": "RESUME (interrupt handling)",
    "PULSE": "PULSE (timed outputs); set $OUT[n] and use WAIT SEC",
    "ANIN": "ANIN (analog inputs)",
    "ANOUT": "ANOUT (analog outputs)",
    "SIGNAL": "SIGNAL declarations; use $IN[n] and $OUT[n] directly",
    "STRUC": "STRUC (user structure types)",
    "ENUM": "ENUM (user enumeration types)",
    "ELSEIF": "ELSEIF: KRL has no ELSEIF; nest IF ... ELSE IF ... ENDIF ENDIF, or use SWITCH",
    "CWRITE": "CWRITE (channel I/O)",
    "CREAD": "CREAD (channel I/O)",
    "SWRITE": "SWRITE (string formatting)",
    "SREAD": "SREAD (string formatting)",
    "IMPORT": "IMPORT (data of another module)",
}
"""Keywords recognised only to be refused, with the refusal's explanation."""


def read_source(path: str | os.PathLike[str], *, max_bytes: int = MAX_SOURCE_BYTES) -> str:
    """Read a KRL file as text: size-capped, any line ending, Latin-1 safe.

    KRL files come from Windows controllers (CR LF, often Windows-1252); bytes that
    are not UTF-8 are read as Latin-1 rather than refused, since only comments
    usually hold them.

    Raises:
        KrlLimitError: the file is larger than ``max_bytes`` (nothing else is read).
        KrlSyntaxError: the file cannot be read, or holds a NUL byte.
    """
    name = os.fspath(path)
    try:
        with open(name, "rb") as stream:
            data = stream.read(max_bytes + 1)
    except OSError as exc:
        raise KrlSyntaxError(name, 0, 0, f"cannot read the program: {exc.strerror or exc}") from exc
    if len(data) > max_bytes:
        size = os.path.getsize(name)
        raise KrlLimitError(
            name, 0, 0,
            f"the file is {size} bytes; mmkuka run reads KRL files up to {max_bytes} bytes",
        )  # fmt: skip
    if b"\0" in data:
        line = data[: data.index(b"\0")].count(b"\n") + 1
        raise KrlSyntaxError(name, line, 0, "the file holds a NUL byte: not a KRL text file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    return text.replace("\r\n", "\n").replace("\r", "\n")


# -- error messages ------------------------------------------------------------------

_PUNCTUATION = {
    "LPAR": "'('", "RPAR": "')'", "LSQB": "'['", "RSQB": "']'", "LBRACE": "'{'",
    "RBRACE": "'}'", "COMMA": "','", "COLON": "':'", "DOT": "'.'", "ASSIGN": "'='",
    "EQ": "'=='", "NE": "'<>'", "LE": "'<='", "GE": "'>='", "LT": "'<'", "GT": "'>'",
    "PLUS": "'+'", "MINUS": "'-'", "STAR": "'*'", "SLASH": "'/'",
}  # fmt: skip
_WORDS = {
    "NAME": "a name", "INT_LIT": "an integer", "REAL_LIT": "a number", "STRING": "a string",
    "HEX_LIT": "a number", "BIN_LIT": "a number", "ENUM_LIT": "an enum value (#NAME)",
    "NL": "end of line", "$END": "end of file", "HEADER": "a & header line",
    "REST": "the rest of the line",
}  # fmt: skip
_EXPRESSION_START = {
    "NAME", "INT_LIT", "REAL_LIT", "HEX_LIT", "BIN_LIT", "STRING", "ENUM_LIT", "TRUE",
    "FALSE", "NOT", "B_NOT", "MINUS", "PLUS", "LPAR", "LBRACE",
}  # fmt: skip
_STATEMENT_START = {
    "IF", "WHILE", "LOOP", "FOR", "REPEAT", "SWITCH", "GOTO", "WAIT", "HALT", "RETURN",
    "EXIT", "CONTINUE", "PTP", "LIN", "PTP_REL", "LIN_REL", "NAME", "GLOBAL",
    *UNSUPPORTED,
}  # fmt: skip
_DECLARATION_START = {
    "DECL", "CONST", "EXT", "EXTFCT", "INT", "REAL", "BOOL", "CHAR", "POS", "E6POS",
    "AXIS", "E6AXIS", "FRAME",
}  # fmt: skip
_OPERATORS = {
    "EQ", "NE", "LE", "GE", "LT", "GT", "PLUS", "MINUS", "STAR", "SLASH", "AND", "OR",
    "EXOR", "B_AND", "B_OR", "B_EXOR", "DIV", "MOD",
}  # fmt: skip


def _display(terminal: str) -> str:
    name = terminal.lstrip("_")
    return _PUNCTUATION.get(name) or _WORDS.get(name) or name


def describe_expected(terminals: Iterable[str]) -> tuple[str, ...]:
    """Turn lark's set of acceptable terminals into a short list for a person."""
    names = {t.lstrip("_") for t in terminals}
    phrases: list[str] = []
    if "IF" in names and "WHILE" in names:
        names -= _STATEMENT_START
        phrases.append("a statement")
        if "DECL" in names:
            names -= _DECLARATION_START
            phrases.insert(0, "a declaration")
    elif {"NAME", "INT_LIT", "LPAR"} <= names:
        names -= _EXPRESSION_START
        phrases.append("an expression")
    if len(names & _OPERATORS) > 3:
        names -= _OPERATORS
        phrases.append("an operator")
    listed = sorted(
        {_display(n) for n in names},
        key=lambda s: (s.startswith(("a ", "an ", "'", "end", "the")), s),
    )
    return (*listed, *phrases)


def _join(items: Sequence[str]) -> str:
    if len(items) <= 1:
        return "".join(items)
    return ", ".join(items[:-1]) + " or " + items[-1]


def _unexpected(token: Token) -> str:
    if token.type == "$END":
        return "end of file"
    if token.type == "_NL":
        return "end of line"
    if token.type == "REST":  # the catch-all terminal: name only what starts there
        text = str(token.value)
        word = text.split()[0] if text[0].isalnum() else text[0]
        return repr(word)
    return repr(str(token.value).split("\n")[0])


def _accepted(exc: lark.exceptions.UnexpectedToken) -> set[str]:
    """The terminals that really fit where ``exc`` happened.

    LALR merges lookaheads, so ``exc.expected`` lists terminals valid in other
    contexts too; the interactive parser tries each one on a copy of the parser.
    """
    interactive = getattr(exc, "interactive_parser", None)
    if interactive is not None:
        try:
            accepted: set[str] = interactive.accepts()
            return accepted
        except Exception:  # a builder callback refused while trying: use the plain set
            log.debug("accepts() failed; using the parser's expected set", exc_info=True)
    return set(exc.expected)


def _syntax_error(
    exc: lark.exceptions.UnexpectedInput, path: str, lines: Sequence[str]
) -> KrlSyntaxError:
    line = int(getattr(exc, "line", 0) or 0)
    column = int(getattr(exc, "column", 0) or 0)
    expected: tuple[str, ...] = ()
    hint = ""
    if isinstance(exc, lark.exceptions.UnexpectedToken):
        expected = describe_expected(_accepted(exc))
        what = _unexpected(exc.token)
        if exc.token.type == "_ASSIGN" and ("an operator" in expected or "'=='" in expected):
            hint = " ('==' compares, '=' assigns)"
        if exc.token.type == "$END":
            line, column = len(lines), len(lines[-1]) + 1 if lines else 1
        elif exc.token.type == "_NL":
            # The NL token starts at the end of the offending line (or at its comment).
            column = int(exc.token.column or column)
    elif isinstance(exc, lark.exceptions.UnexpectedCharacters):
        expected = describe_expected(exc.allowed or ())
        what = f"character {lines[line - 1][column - 1]!r}" if 0 < line <= len(lines) else "text"
    else:  # UnexpectedEOF
        expected = describe_expected(getattr(exc, "expected", ()) or ())
        what = "end of file"
        line = len(lines)
        column = len(lines[-1]) + 1 if lines else 1
    reason = f"syntax error: unexpected {what}"
    if expected:
        reason += f"; expected {_join(expected)}{hint}"
    source_line = lines[line - 1] if 0 < line <= len(lines) else ""
    return KrlSyntaxError(path, line, column, reason, source_line=source_line, expected=expected)


# -- the tree builder ---------------------------------------------------------------


def _pos(token: Token) -> tuple[int, int]:
    return int(token.line or 0), int(token.column or 0)


def _node_pos(node: Any) -> tuple[int, int]:
    if isinstance(node, Token):
        return _pos(node)
    return int(node.line), int(node.col)


def _stmt_depth(stmt: Any) -> int:
    if isinstance(stmt, ast.If):
        return 1 + max(stmt.then.depth, stmt.orelse.depth if stmt.orelse else 0)
    if isinstance(stmt, (ast.While, ast.Loop, ast.For, ast.Repeat)):
        return 1 + stmt.body.depth
    if isinstance(stmt, ast.Switch):
        inner = [b.depth for _, b, _ in stmt.cases]
        if stmt.default is not None:
            inner.append(stmt.default.depth)
        return 1 + max(inner, default=0)
    return 0


class _Builder(lark.Transformer[Token, Any]):
    """The rule callbacks: each returns the AST node of its rule.

    The parser calls them as it reduces (the transformer is embedded in the LALR
    parser), children first, so building never recurses. ``path`` and ``lines`` are
    those of the file being parsed (set under :data:`_LOCK`).
    """

    path = ""
    lines: Sequence[str] = ()

    # -- errors --

    def _source(self, line: int) -> str:
        return self.lines[line - 1] if 0 < line <= len(self.lines) else ""

    def refuse(self, line: int, col: int, what: str) -> KrlUnsupportedError:
        return KrlUnsupportedError(
            self.path, line, col, f"not supported by mmkuka run: {what}",
            source_line=self._source(line),
        )  # fmt: skip

    def error(self, line: int, col: int, reason: str) -> KrlSyntaxError:
        return KrlSyntaxError(self.path, line, col, reason, source_line=self._source(line))

    def _depth(self, line: int, col: int, *children: Any) -> int:
        depth = 1 + max((int(c.depth) for c in children), default=0)
        if depth > MAX_EXPRESSION_DEPTH:
            raise KrlLimitError(
                self.path, line, col,
                f"expression nested deeper than {MAX_EXPRESSION_DEPTH} levels",
                source_line=self._source(line),
            )  # fmt: skip
        return depth

    def _nest(self, keyword: Token, *blocks: ast.Block | None) -> tuple[int, int]:
        line, col = _pos(keyword)
        depth = 1 + max((b.depth for b in blocks if b is not None), default=0)
        if depth > MAX_NESTING:
            raise KrlLimitError(
                self.path, line, col,
                f"control structures nested deeper than {MAX_NESTING} levels",
                source_line=self._source(line),
            )  # fmt: skip
        return line, col

    # -- files --

    def src_file(self, c: list[Any]) -> ast.SourceFile:
        headers = tuple(str(t) for t in c if isinstance(t, Token))
        return ast.SourceFile(tuple(r for r in c if isinstance(r, ast.Routine)), headers)

    def dat_file(self, c: list[Any]) -> ast.DatModule:
        at = next(i for i, t in enumerate(c) if isinstance(t, Token) and t.type == "DEFDAT")
        items = c[at + 3 :]
        return ast.DatModule(
            str(c[at + 1]),
            tuple(x for x in items if isinstance(x, ast.Decl)),
            tuple(x for x in items if isinstance(x, ast.DatAssign)),
            tuple(x for x in items if isinstance(x, ast.ExtDecl)),
            *_pos(c[at]),
        )

    def setting(self, c: list[Any]) -> ast.Assign:
        return ast.Assign(c[0], c[1], *_node_pos(c[0]))

    def dat_line(self, c: list[Any]) -> Any:
        return c[0]

    def dat_assign(self, c: list[Any]) -> ast.DatAssign:
        return ast.DatAssign(c[0], c[1], *_node_pos(c[0]))

    # -- routines --

    def _routine(
        self, is_global: Token | None, keyword: Token, return_type: str | None,
        name: Token, params: tuple[ast.Param, ...] | None, body: tuple[Any, ...], end: Token,
    ) -> ast.Routine:  # fmt: skip
        decls: list[ast.Decl] = []
        externals: list[ast.ExtDecl] = []
        stmts: list[Any] = []
        misplaced: ast.Decl | None = None
        for item in body:
            if isinstance(item, ast.Decl):
                if stmts and misplaced is None:
                    misplaced = item
                decls.append(item)
            elif isinstance(item, ast.ExtDecl):
                externals.append(item)
            else:
                stmts.append(item)
        return ast.Routine(
            str(name), return_type, params or (), tuple(decls), tuple(externals),
            self._block(stmts), is_global is not None, int(end.line or 0), *_pos(keyword),
            misplaced,
        )  # fmt: skip

    def def_routine(self, c: list[Any]) -> ast.Routine:
        is_global, keyword, name, params, body, end = c
        return self._routine(is_global, keyword, None, name, params, body, end)

    def deffct_routine(self, c: list[Any]) -> ast.Routine:
        is_global, keyword, type_name, name, params, body, end = c
        return self._routine(is_global, keyword, type_name[0], name, params, body, end)

    def params(self, c: list[Any]) -> tuple[ast.Param, ...]:
        return tuple(c)

    def param(self, c: list[Any]) -> ast.Param:
        name, array, direction = c
        return ast.Param(str(name), array is not None, direction or "OUT", *_pos(name))

    def array_mark(self, c: list[Any]) -> bool:
        return True

    def param_dir(self, c: list[Any]) -> str:
        return str(c[0]).upper()

    def body(self, c: list[Any]) -> tuple[Any, ...]:
        return tuple(c)

    # -- declarations --

    def decl_line(self, c: list[Any]) -> Any:
        return c[0]

    def decl(self, c: list[Any]) -> ast.Decl:
        keyword, is_global, is_const, type_name, *items = c
        return ast.Decl(
            type_name[0], tuple(items), is_global is not None, is_const is not None,
            *_pos(keyword),
        )  # fmt: skip

    def decl_short(self, c: list[Any]) -> ast.Decl:
        is_global, is_const, type_name, *items = c
        first = is_global or is_const or type_name[1]
        return ast.Decl(
            type_name[0], tuple(items), is_global is not None, is_const is not None,
            *_pos(first),
        )  # fmt: skip

    def decl_item(self, c: list[Any]) -> ast.DeclItem:
        name, dims, init = c
        return ast.DeclItem(str(name), dims, init, *_pos(name))

    def open_dims(self, c: list[Any]) -> tuple[int, ...]:
        return ()

    def dims(self, c: list[Any]) -> tuple[int, ...]:
        return tuple(int(t) for t in c)

    def type_name(self, c: list[Any]) -> tuple[str, Token]:
        item = c[0]
        if isinstance(item, tuple):
            return item
        return str(item).upper(), item

    def type_kw(self, c: list[Any]) -> tuple[str, Token]:
        return str(c[0]).upper(), c[0]

    def ext_line(self, c: list[Any]) -> ast.ExtDecl:
        keyword, rest = c
        return ast.ExtDecl(f"{str(keyword).upper()} {str(rest).strip()}", *_pos(keyword))

    # -- statements --

    def stmt_line(self, c: list[Any]) -> Any:
        return c[0]

    def _block(self, stmts: list[Any]) -> ast.Block:
        labels: dict[str, int] = {}
        depth = 0
        for i, stmt in enumerate(stmts):
            if isinstance(stmt, ast.Label):
                key = stmt.name.upper()
                if key in labels:
                    raise self.error(stmt.line, stmt.col, f"label {stmt.name} is defined twice")
                labels[key] = i
            depth = max(depth, _stmt_depth(stmt))
        return ast.Block(tuple(stmts), labels, depth)

    def block(self, c: list[Any]) -> ast.Block:
        return self._block(c)

    def assign(self, c: list[Any]) -> ast.Assign:
        return ast.Assign(c[0], c[1], *_node_pos(c[0]))

    def call_stmt(self, c: list[Any]) -> ast.CallStmt:
        name, args = c
        return ast.CallStmt(str(name), args or (), *_pos(name))

    def if_stmt(self, c: list[Any]) -> ast.If:
        keyword, cond, then, orelse = c
        return ast.If(cond, then, orelse, *self._nest(keyword, then, orelse))

    def while_stmt(self, c: list[Any]) -> ast.While:
        keyword, cond, body = c
        return ast.While(cond, body, *self._nest(keyword, body))

    def loop_stmt(self, c: list[Any]) -> ast.Loop:
        keyword, body = c
        return ast.Loop(body, *self._nest(keyword, body))

    def for_stmt(self, c: list[Any]) -> ast.For:
        keyword, name, start, stop, step, body = c
        var = ast.Name(str(name), *_pos(name))
        return ast.For(var, start, stop, step, body, *self._nest(keyword, body))

    def repeat_stmt(self, c: list[Any]) -> ast.Repeat:
        keyword, body, until, cond = c
        return ast.Repeat(body, cond, int(until.line or 0), *self._nest(keyword, body))

    def switch_stmt(self, c: list[Any]) -> ast.Switch:
        keyword, selector, *cases, default = c
        default_block = default[1] if default is not None else None
        default_line = default[2] if default is not None else 0
        line, col = self._nest(keyword, *(b for _, b, _ in cases), default_block)
        return ast.Switch(selector, tuple(cases), default_block, default_line, line, col)

    def case_clause(self, c: list[Any]) -> tuple[tuple[Any, ...], ast.Block, int]:
        keyword, *values, body = c
        return tuple(values), body, int(keyword.line or 0)

    def default_clause(self, c: list[Any]) -> tuple[None, ast.Block, int]:
        keyword, body = c
        return None, body, int(keyword.line or 0)

    def goto_stmt(self, c: list[Any]) -> ast.Goto:
        return ast.Goto(str(c[1]), *_pos(c[0]))

    def label_stmt(self, c: list[Any]) -> ast.Label:
        return ast.Label(str(c[0]), *_pos(c[0]))

    def wait_sec(self, c: list[Any]) -> ast.WaitSec:
        return ast.WaitSec(c[1], *_pos(c[0]))

    def wait_for(self, c: list[Any]) -> ast.WaitFor:
        return ast.WaitFor(c[2], *_pos(c[0]))

    def halt_stmt(self, c: list[Any]) -> ast.Halt:
        return ast.Halt(*_pos(c[0]))

    def return_stmt(self, c: list[Any]) -> ast.Return:
        return ast.Return(c[1], *_pos(c[0]))

    def exit_stmt(self, c: list[Any]) -> ast.Exit:
        return ast.Exit(*_pos(c[0]))

    def continue_stmt(self, c: list[Any]) -> ast.Continue:
        return ast.Continue(*_pos(c[0]))

    def motion_stmt(self, c: list[Any]) -> ast.Motion:
        keyword, target, *options = c
        return ast.Motion(str(keyword).upper(), target, tuple(options), *_pos(keyword))

    def motion_kw(self, c: list[Any]) -> Token:
        token: Token = c[0]
        return token

    def motion_opt(self, c: list[Any]) -> str:
        return str(c[0]).upper()

    def unsupported_stmt(self, c: list[Any]) -> ast.Unsupported:
        keyword: Token = c[1]
        raise self.refuse(*_pos(keyword), UNSUPPORTED[str(keyword).upper()])

    def unsupported_kw(self, c: list[Any]) -> Token:
        token: Token = c[0]
        return token

    # -- expressions --

    def binary(self, c: list[Any]) -> ast.Binary:
        left, op, right = c
        line, col = _node_pos(left)
        depth = self._depth(line, col, left, right)
        return ast.Binary(str(op).upper(), left, right, line, col, depth)

    def cmp_op(self, c: list[Any]) -> Token:
        token: Token = c[0]
        return token

    def unary(self, c: list[Any]) -> Any:
        op, operand = c
        symbol = str(op).upper()
        line, col = _pos(op)
        if symbol == "-" and isinstance(operand, ast.IntLit):
            # Folded here so that -2147483648, the smallest INT, is a valid literal.
            return ast.IntLit(-operand.value, line, col)
        if symbol == "-" and isinstance(operand, ast.RealLit):
            return ast.RealLit(-operand.value, line, col)
        return ast.Unary(symbol, operand, line, col, self._depth(line, col, operand))

    def _int(self, token: Token, value: int) -> ast.IntLit:
        line, col = _pos(token)
        if value > INT_MAX + 1:
            raise self.error(line, col, f"integer {token} is outside KRL's INT range")
        return ast.IntLit(value, line, col)

    def int_lit(self, c: list[Any]) -> ast.IntLit:
        return self._int(c[0], int(c[0]))

    def hex_lit(self, c: list[Any]) -> ast.IntLit:
        return self._int(c[0], int(str(c[0])[2:-1], 16))

    def bin_lit(self, c: list[Any]) -> ast.IntLit:
        return self._int(c[0], int(str(c[0])[2:-1], 2))

    def real_lit(self, c: list[Any]) -> ast.RealLit:
        return ast.RealLit(float(c[0]), *_pos(c[0]))

    def string_lit(self, c: list[Any]) -> ast.StrLit:
        return ast.StrLit(str(c[0])[1:-1], *_pos(c[0]))

    def bool_lit(self, c: list[Any]) -> ast.BoolLit:
        return ast.BoolLit(str(c[0]).upper() == "TRUE", *_pos(c[0]))

    def enum_lit(self, c: list[Any]) -> ast.EnumLit:
        return ast.EnumLit(str(c[0])[1:].upper(), *_pos(c[0]))

    def paren(self, c: list[Any]) -> Any:
        inner = c[0]
        return attrs.evolve(inner, depth=self._depth(inner.line, inner.col, inner))

    def name_ref(self, c: list[Any]) -> ast.Name:
        return ast.Name(str(c[0]), *_pos(c[0]))

    def whole_ref(self, c: list[Any]) -> ast.WholeArray:
        base = c[0]
        line, col = _node_pos(base)
        return ast.WholeArray(base, line, col, self._depth(line, col, base))

    def index_ref(self, c: list[Any]) -> ast.Index:
        base, *indices = c
        line, col = _node_pos(base)
        return ast.Index(base, tuple(indices), line, col, self._depth(line, col, base, *indices))

    def member_ref(self, c: list[Any]) -> ast.Member:
        base, name = c
        line, col = _node_pos(base)
        return ast.Member(base, str(name).upper(), line, col, self._depth(line, col, base))

    def call_expr(self, c: list[Any]) -> ast.Call:
        name, args = c
        line, col = _pos(name)
        args = args or ()
        return ast.Call(str(name), args, line, col, self._depth(line, col, *args))

    def args(self, c: list[Any]) -> tuple[Any, ...]:
        return tuple(c)

    def aggregate(self, c: list[Any]) -> ast.Aggregate:
        brace, type_name, *items = c
        line, col = _pos(brace)
        values = [v for _, v in items]
        return ast.Aggregate(
            type_name[0] if type_name is not None else None, tuple(items), line, col,
            self._depth(line, col, *values),
        )  # fmt: skip

    def agg_item(self, c: list[Any]) -> tuple[str, Any]:
        name, _array, value = c
        return str(name).upper(), value


_LOCK = threading.Lock()


@functools.cache
def _parser() -> tuple[lark.Lark, _Builder]:
    """The LALR parser with its builder embedded (made once: about 0.2 s)."""
    grammar = importlib.resources.files("mmkuka.krl_program").joinpath("krl.lark")
    builder = _Builder()
    keywords: dict[str, str] = {}

    def reserve(token: Token) -> Token:
        # The contextual lexer only knows the keywords the current state accepts, so
        # "ENDWHILE" inside a FOR would come out as a NAME; make it the keyword again
        # so that the error says "unexpected 'ENDWHILE'".
        keyword = keywords.get(token.value.upper())
        if keyword is None:
            return token
        return Token(
            keyword, token.value, token.start_pos, token.line, token.column,
            token.end_line, token.end_column, token.end_pos,
        )  # fmt: skip

    parser = lark.Lark(
        grammar.read_text(encoding="utf-8"),
        parser="lalr",
        lexer="contextual",
        start=["src_file", "dat_file", "setting"],
        maybe_placeholders=True,
        transformer=builder,
        lexer_callbacks={"NAME": reserve},
    )
    for terminal in parser.terminals:
        pattern = terminal.pattern
        if isinstance(pattern, lark.lexer.PatternStr) and pattern.value.isidentifier():
            keywords[pattern.value.upper()] = terminal.name
    return parser, builder


def _parse(text: str, start: str, path: str) -> Any:
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    parser, builder = _parser()
    with _LOCK:  # the builder holds the current file's name and lines
        builder.path, builder.lines = path, lines
        try:
            return parser.parse(text if text.endswith("\n") else text + "\n", start=start)
        except lark.exceptions.UnexpectedInput as exc:
            raise _syntax_error(exc, path, lines) from None
        finally:
            builder.path, builder.lines = "", ()


def parse_src(text: str, path: str) -> ast.SourceFile:
    """Parse the text of a ``.src`` file.

    Raises:
        KrlSyntaxError: malformed (or :class:`KrlUnsupportedError`, :class:`KrlLimitError`).
    """
    result: ast.SourceFile = _parse(text, "src_file", path)
    return result


def parse_dat(text: str, path: str) -> ast.DatModule:
    """Parse the text of a ``.dat`` file (``DEFDAT ... ENDDAT``).

    Raises:
        KrlSyntaxError: malformed (or :class:`KrlUnsupportedError`, :class:`KrlLimitError`).
    """
    result: ast.DatModule = _parse(text, "dat_file", path)
    return result


def parse_setting(text: str, origin: str = "--set") -> ast.Assign:
    """Parse one ``--set`` assignment such as ``$IN[3]=TRUE``.

    Raises:
        KrlSyntaxError: not a single KRL assignment.
    """
    if "\n" in text:
        raise KrlSyntaxError(
            origin, 0, 0, f"{text!r}: one assignment on one line, e.g. '$IN[3]=TRUE'"
        )
    result: ast.Assign = _parse(text, "setting", origin)
    return result


def find_dat(src: Path) -> Path | None:
    """The ``.dat`` file beside ``src`` with the same name (extension in any case), or None."""
    exact = src.with_suffix(".dat")
    if exact.is_file():
        return exact
    try:
        for candidate in src.parent.iterdir():
            if (
                candidate.stem == src.stem
                and candidate.suffix.lower() == ".dat"
                and candidate.is_file()
            ):
                return candidate
    except OSError:
        return None
    return None
