"""The syntax tree of a KRL program, as the parser builds it and the interpreter walks it.

Every node is frozen and carries the 1-based ``line`` and ``col`` of its first token
in its file. Names are kept as written; lookups fold case (``key`` is the
upper-case form), as KRL does.
"""

from __future__ import annotations

import attrs

__all__ = [
    "Aggregate",
    "Assign",
    "Binary",
    "Block",
    "BoolLit",
    "Call",
    "CallStmt",
    "Continue",
    "DatAssign",
    "DatModule",
    "Decl",
    "DeclItem",
    "EnumLit",
    "Exit",
    "Expr",
    "ExtDecl",
    "For",
    "Goto",
    "Halt",
    "If",
    "Index",
    "IntLit",
    "Label",
    "Loop",
    "Member",
    "Motion",
    "Name",
    "Param",
    "RealLit",
    "Repeat",
    "Return",
    "Routine",
    "SourceFile",
    "Stmt",
    "StrLit",
    "Switch",
    "Unary",
    "Unsupported",
    "WaitFor",
    "WaitSec",
    "While",
    "WholeArray",
]


# -- expressions -------------------------------------------------------------------


@attrs.frozen
class IntLit:
    value: int
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class RealLit:
    value: float
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class BoolLit:
    value: bool
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class StrLit:
    """A string literal ``"abc"`` (a CHAR array value; one character is also a CHAR)."""

    value: str
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class EnumLit:
    """``#NAME``; ``name`` without the ``#``."""

    name: str
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class Name:
    name: str
    line: int
    col: int
    depth: int = 1

    @property
    def key(self) -> str:
        return self.name.upper()


@attrs.frozen
class Index:
    """``base[i]`` or ``base[i, j]``."""

    base: Expr
    indices: tuple[Expr, ...]
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class WholeArray:
    """``name[]``: a whole array, as a routine argument or a string assignment's target."""

    base: Expr
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class Member:
    """``base.NAME`` (a component of a POS, E6POS, AXIS, E6AXIS or FRAME)."""

    base: Expr
    name: str
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class Call:
    """A function call in an expression: a DEFFCT of the program or a built-in."""

    name: str
    args: tuple[Expr, ...]
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class Aggregate:
    """``{X 10, Y 20}`` or ``{E6POS: X 10}``; ``type_name`` is None without a prefix."""

    type_name: str | None
    items: tuple[tuple[str, Expr], ...]
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class Unary:
    """``op`` is ``NOT``, ``B_NOT``, ``-`` or ``+``."""

    op: str
    operand: Expr
    line: int
    col: int
    depth: int = 1


@attrs.frozen
class Binary:
    """``op`` upper-case: ``+ - * / DIV MOD == <> < > <= >= AND OR EXOR B_AND B_OR B_EXOR``."""

    op: str
    left: Expr
    right: Expr
    line: int
    col: int
    depth: int = 1


Expr = (
    IntLit
    | RealLit
    | BoolLit
    | StrLit
    | EnumLit
    | Name
    | Index
    | WholeArray
    | Member
    | Call
    | Aggregate
    | Unary
    | Binary
)

# -- statements --------------------------------------------------------------------


@attrs.frozen
class Block:
    """Statements in order; ``labels`` maps a label's key to its position."""

    stmts: tuple[Stmt, ...]
    labels: dict[str, int] = attrs.field(factory=dict, eq=False)
    depth: int = 0


@attrs.frozen
class Assign:
    target: Expr
    value: Expr
    line: int
    col: int


@attrs.frozen
class CallStmt:
    name: str
    args: tuple[Expr, ...]
    line: int
    col: int


@attrs.frozen
class If:
    cond: Expr
    then: Block
    orelse: Block | None
    line: int
    col: int


@attrs.frozen
class While:
    cond: Expr
    body: Block
    line: int
    col: int


@attrs.frozen
class Loop:
    body: Block
    line: int
    col: int


@attrs.frozen
class For:
    var: Name
    start: Expr
    stop: Expr
    step: Expr | None
    body: Block
    line: int
    col: int


@attrs.frozen
class Repeat:
    body: Block
    cond: Expr
    until_line: int
    line: int
    col: int


@attrs.frozen
class Switch:
    selector: Expr
    cases: tuple[tuple[tuple[Expr, ...], Block, int], ...]  # (values, body, CASE line)
    default: Block | None
    default_line: int
    line: int
    col: int


@attrs.frozen
class Goto:
    label: str
    line: int
    col: int


@attrs.frozen
class Label:
    name: str
    line: int
    col: int


@attrs.frozen
class WaitSec:
    seconds: Expr
    line: int
    col: int


@attrs.frozen
class WaitFor:
    cond: Expr
    line: int
    col: int


@attrs.frozen
class Halt:
    line: int
    col: int


@attrs.frozen
class Return:
    value: Expr | None
    line: int
    col: int


@attrs.frozen
class Exit:
    line: int
    col: int


@attrs.frozen
class Continue:
    """KRL's advance-run stop: nothing to do for a program run one statement at a time."""

    line: int
    col: int


@attrs.frozen
class Motion:
    """``PTP``, ``LIN``, ``PTP_REL`` or ``LIN_REL`` (``kind``), a target and its options."""

    kind: str
    target: Expr
    options: tuple[str, ...]
    line: int
    col: int


@attrs.frozen
class Unsupported:
    """A construct that is recognised in order to be refused (``keyword`` upper-case)."""

    keyword: str
    line: int
    col: int


Stmt = (
    Assign
    | CallStmt
    | If
    | While
    | Loop
    | For
    | Repeat
    | Switch
    | Goto
    | Label
    | WaitSec
    | WaitFor
    | Halt
    | Return
    | Exit
    | Continue
    | Motion
    | Unsupported
)

# -- declarations and files --------------------------------------------------------


@attrs.frozen
class DeclItem:
    name: str
    dims: tuple[int, ...] | None  # None: no brackets; () : open brackets ``x[]``
    init: Expr | None
    line: int
    col: int


@attrs.frozen
class Decl:
    """``DECL [GLOBAL] [CONST] TYPE item, ...``; ``type_name`` upper-case."""

    type_name: str
    items: tuple[DeclItem, ...]
    is_global: bool
    is_const: bool
    line: int
    col: int


@attrs.frozen
class ExtDecl:
    """``EXT name(...)`` / ``EXTFCT type name(...)``: the text after the keyword."""

    text: str
    line: int
    col: int


@attrs.frozen
class DatAssign:
    """An element initialisation in a ``.dat`` file, e.g. ``Failed_Count[1]=0``."""

    target: Expr
    value: Expr
    line: int
    col: int


@attrs.frozen
class Param:
    name: str
    is_array: bool
    direction: str  # "IN" or "OUT" (KRL's default is OUT)
    line: int
    col: int

    @property
    def key(self) -> str:
        return self.name.upper()


@attrs.frozen
class Routine:
    """A ``DEF`` (``return_type`` None) or a ``DEFFCT``."""

    name: str
    return_type: str | None
    params: tuple[Param, ...]
    decls: tuple[Decl, ...]
    externals: tuple[ExtDecl, ...]
    body: Block
    is_global: bool
    end_line: int
    line: int
    col: int
    # Where the first statement is, to refuse a declaration after it.
    misplaced_decl: Decl | None = None

    @property
    def key(self) -> str:
        return self.name.upper()

    @property
    def is_function(self) -> bool:
        return self.return_type is not None


@attrs.frozen
class DatModule:
    """A ``DEFDAT name ... ENDDAT`` file: module data shared by every routine."""

    name: str
    decls: tuple[Decl, ...]
    assigns: tuple[DatAssign, ...]
    externals: tuple[ExtDecl, ...]
    line: int
    col: int


@attrs.frozen
class SourceFile:
    """A ``.src`` file: its routines, the first one being the program."""

    routines: tuple[Routine, ...]
    headers: tuple[str, ...]
