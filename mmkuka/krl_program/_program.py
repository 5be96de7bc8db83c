"""A parsed and checked KRL program: :func:`parse` reads the ``.src`` and its ``.dat``.

After the syntax tree is built, one pass over it refuses, before anything runs,
what the controller would refuse when the program is selected, or what mmkuka run
cannot do: calls to routines that are not there, wrong argument counts, an OUT
argument that is not a variable, ``EXIT`` outside a loop, a ``GOTO`` into a block,
unknown system variables, variables of types mmkuka run does not have (FDAT, user
STRUCs) when the program uses them, and so on. A name that is not declared is only
a warning here (KRL programs may use globals from ``$CONFIG.DAT``): the program
stops when a line using it runs.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import attrs

from mmkuka.krl_program import _ast as ast
from mmkuka.krl_program._errors import KrlSyntaxError, KrlUnsupportedError
from mmkuka.krl_program._parser import (
    MAX_SOURCE_BYTES,
    find_dat,
    parse_dat,
    parse_src,
    read_source,
)
from mmkuka.krl_program._routines import FUNCTIONS, MECH_MIND, MESSAGES, SYSTEM_VARIABLES
from mmkuka.krl_program._types import SCALAR_TYPES, STRUCT_MEMBERS

__all__ = ["MOTION_OPTIONS", "Program", "parse"]

log = logging.getLogger("mmkuka.krl_program")

SUPPORTED_TYPES = frozenset((*SCALAR_TYPES, *STRUCT_MEMBERS))
MOTION_OPTIONS = frozenset({"C_PTP", "C_DIS", "C_VEL", "C_ORI", "#BASE"})
"""What may follow a motion's target: approximation (no effect here) and ``#BASE``."""
MAX_DIMENSIONS = 3


@attrs.frozen
class Program:
    """A KRL program ready to run.

    Attributes:
        path: the ``.src`` file.
        source: its syntax tree.
        lines: its lines (for the step view and messages).
        dat: the ``.dat`` module beside it, or None.
        dat_path: that file, or None.
        routines: every routine of the ``.src`` by upper-case name; the first is the
            program (:attr:`main`).
        warnings: ``FILE:LINE:COL: warning: ...`` notes (names not declared, ...).
    """

    path: str
    source: ast.SourceFile
    lines: tuple[str, ...]
    dat: ast.DatModule | None
    dat_path: str | None
    routines: Mapping[str, ast.Routine]
    warnings: tuple[str, ...]

    @property
    def main(self) -> ast.Routine:
        """The program's main routine (the first ``DEF`` of the ``.src``)."""
        return self.source.routines[0]

    def line_text(self, line: int) -> str:
        """Line ``line`` of the ``.src`` without surrounding blanks (empty if none)."""
        return self.lines[line - 1].strip() if 0 < line <= len(self.lines) else ""


def parse(
    path: str | os.PathLike[str],
    *,
    dat: str | os.PathLike[str] | bool | None = True,
    max_bytes: int = MAX_SOURCE_BYTES,
) -> Program:
    """Read, parse and check a KRL program; nothing is run or sent.

    Args:
        path: the ``.src`` file.
        dat: True to read the ``.dat`` beside it (same name, if there is one), a path
            for another one, or False/None for none.
        max_bytes: the largest file read.

    Returns:
        The checked :class:`Program`.

    Raises:
        KrlSyntaxError: malformed; :class:`KrlUnsupportedError` for a construct
            mmkuka run does not execute; :class:`KrlLimitError` over a limit. The
            message starts ``FILE:LINE:COL:``.
    """
    src_path = os.fspath(path)
    text = read_source(src_path, max_bytes=max_bytes)
    source = parse_src(text, src_path)
    lines = tuple(text.split("\n"))
    dat_path: str | None = None
    if dat is True:
        found = find_dat(Path(src_path))
        dat_path = os.fspath(found) if found is not None else None
    elif dat:
        dat_path = os.fspath(dat)
    module = None
    dat_lines: tuple[str, ...] = ()
    if dat_path is not None:
        dat_text = read_source(dat_path, max_bytes=max_bytes)
        module = parse_dat(dat_text, dat_path)
        dat_lines = tuple(dat_text.split("\n"))
    checker = _Checker(src_path, lines, dat_path, dat_lines, source, module)
    checker.check()
    program = Program(
        src_path, source, lines, module, dat_path, checker.routines, tuple(checker.warnings)
    )
    log.info(
        "parsed %s: %d routine(s), %d line(s)%s", src_path, len(source.routines), len(lines),
        f", data {dat_path}" if dat_path else "",
    )  # fmt: skip
    return program


@attrs.define
class _Scope:
    """Names visible in one routine: its own, then the module's (``.dat``)."""

    routine: ast.Routine | None
    names: dict[str, tuple[str, tuple[int, ...] | None, bool]]  # key -> (type, dims, const)
    module: dict[str, tuple[str, tuple[int, ...] | None, bool]]
    warned: set[str] = attrs.field(factory=set)

    def lookup(self, key: str) -> tuple[str, tuple[int, ...] | None, bool] | None:
        return self.names.get(key) or self.module.get(key)


class _Checker:
    def __init__(
        self, path: str, lines: Sequence[str], dat_path: str | None, dat_lines: Sequence[str],
        source: ast.SourceFile, module: ast.DatModule | None,
    ) -> None:  # fmt: skip
        self.path = path
        self.lines = lines
        self.dat_path = dat_path
        self.dat_lines = dat_lines
        self.source = source
        self.module = module
        self.routines: dict[str, ast.Routine] = {}
        self.externals: set[str] = set()
        self.warnings: list[str] = []
        self.file = path  # the file whose nodes are being checked
        self.file_lines = lines

    # -- errors --

    def _where(self, line: int) -> str:
        return self.file_lines[line - 1] if 0 < line <= len(self.file_lines) else ""

    def refuse(self, node: object, what: str) -> KrlUnsupportedError:
        line, col = int(getattr(node, "line", 0)), int(getattr(node, "col", 0))
        return KrlUnsupportedError(
            self.file,
            line,
            col,
            f"not supported by mmkuka run: {what}",
            source_line=self._where(line),
        )

    def error(self, node: object, reason: str) -> KrlSyntaxError:
        line, col = int(getattr(node, "line", 0)), int(getattr(node, "col", 0))
        return KrlSyntaxError(self.file, line, col, reason, source_line=self._where(line))

    def warn(self, node: object, text: str) -> None:
        line, col = int(getattr(node, "line", 0)), int(getattr(node, "col", 0))
        self.warnings.append(f"{self.file}:{line}:{col}: warning: {text}")

    # -- the program --

    def check(self) -> None:
        for routine in self.source.routines:
            if routine.key in self.routines:
                raise self.error(routine, f"{routine.name} is defined twice in this file")
            self.routines[routine.key] = routine
        module_names: dict[str, tuple[str, tuple[int, ...] | None, bool]] = {}
        if self.module is not None:
            self.file, self.file_lines = self.dat_path or "", self.dat_lines
            self._check_dat(self.module, module_names)
            self.file, self.file_lines = self.path, self.lines
        for routine in self.source.routines:
            for ext in routine.externals:
                self._note_external(ext)
        main = self.source.routines[0]
        if main.is_function:
            raise self.refuse(main, "the program's first routine is a DEFFCT; it must be a DEF")
        if main.params:
            raise self.refuse(
                main.params[0],
                f"{main.name} takes parameters; the program's main DEF is started "
                "without arguments",
            )
        for routine in self.source.routines:
            self._check_routine(routine, module_names)

    def _note_external(self, ext: ast.ExtDecl) -> None:
        words = ext.text.replace("(", " ").split()
        if len(words) >= 2:
            # EXT NAME(...) or EXTFCT TYPE NAME(...)
            name = words[2] if words[0] == "EXTFCT" and len(words) >= 3 else words[1]
            self.externals.add(name.upper())

    def _check_dat(
        self, module: ast.DatModule, names: dict[str, tuple[str, tuple[int, ...] | None, bool]]
    ) -> None:
        program = self.source.routines[0].name
        if module.name.upper() != program.upper():
            self.warn(module, f"DEFDAT {module.name} is not named like the program {program}")
        for ext in module.externals:
            self._note_external(ext)
        scope = _Scope(None, names, {})
        for decl in module.decls:
            self._declare(decl, scope, names, params={})
        for item in module.assigns:
            self._target(item.target, scope)
            self._value(item.value, scope)

    def _declare(
        self, decl: ast.Decl, scope: _Scope,
        into: dict[str, tuple[str, tuple[int, ...] | None, bool]], params: Mapping[str, ast.Param],
    ) -> None:  # fmt: skip
        supported = decl.type_name in SUPPORTED_TYPES
        for item in decl.items:
            key = item.name.upper()
            if key in into:
                raise self.error(item, f"{item.name} is declared twice")
            if key.startswith("$"):
                raise self.refuse(item, f"declaring system variables ({item.name})")
            if item.dims is not None:
                if len(item.dims) > MAX_DIMENSIONS:
                    raise self.error(item, f"{item.name}: KRL arrays have at most 3 dimensions")
                if item.dims == () and key not in params:
                    raise self.error(
                        item, f"{item.name}[]: only an array parameter is declared without its size"
                    )
                if any(d < 1 for d in item.dims):
                    raise self.error(item, f"{item.name}: an array size must be at least 1")
            if decl.is_const and item.init is None:
                raise self.error(item, f"CONST {item.name} needs a value (= ...)")
            if item.init is not None and supported:
                self._value(item.init, scope, allow_whole=False)
            into[key] = (
                decl.type_name if supported else "?" + decl.type_name,
                item.dims,
                decl.is_const,
            )

    def _check_routine(
        self, routine: ast.Routine, module: dict[str, tuple[str, tuple[int, ...] | None, bool]]
    ) -> None:
        if routine.misplaced_decl is not None:
            raise self.error(
                routine.misplaced_decl,
                "declaration after the first statement: KRL declares every variable at the "
                "top of its DEF, before the first statement",
            )
        if routine.is_function and routine.return_type not in SUPPORTED_TYPES:
            raise self.refuse(routine, f"DEFFCT returning {routine.return_type}")
        params = {p.key: p for p in routine.params}
        if len(params) != len(routine.params):
            raise self.error(routine, f"{routine.name} names a parameter twice")
        names: dict[str, tuple[str, tuple[int, ...] | None, bool]] = {}
        scope = _Scope(routine, names, module)
        for decl in routine.decls:
            self._declare(decl, scope, names, params)
        for param in routine.params:
            declared = names.get(param.key)
            if declared is None:
                raise self.error(
                    param,
                    f"parameter {param.name} has no declaration; declare its type in "
                    f"{routine.name}, e.g. DECL INT {param.name}{'[]' if param.is_array else ''}",
                )
            if declared[0].startswith("?"):
                raise self.refuse(param, f"a parameter of type {declared[0][1:]} ({param.name})")
            if param.is_array != (declared[1] == ()):
                raise self.error(
                    param,
                    f"parameter {param.name} is {'an array' if param.is_array else 'not an array'} "
                    f"but declared {'without' if param.is_array else 'with'} []",
                )
        self._block(routine.body, scope, loops=0, labels=[])

    # -- statements --

    def _block(
        self, block: ast.Block, scope: _Scope, loops: int, labels: list[dict[str, int]]
    ) -> None:
        labels = [*labels, block.labels]
        for stmt in block.stmts:
            self._stmt(stmt, scope, loops, labels)

    def _stmt(
        self, stmt: ast.Stmt, scope: _Scope, loops: int, labels: list[dict[str, int]]
    ) -> None:
        routine = scope.routine
        assert routine is not None
        if isinstance(stmt, ast.Assign):
            self._target(stmt.target, scope, string_value=isinstance(stmt.value, ast.StrLit))
            self._value(stmt.value, scope)
        elif isinstance(stmt, ast.CallStmt):
            self._call_stmt(stmt, scope)
        elif isinstance(stmt, ast.If):
            self._value(stmt.cond, scope)
            self._block(stmt.then, scope, loops, labels)
            if stmt.orelse is not None:
                self._block(stmt.orelse, scope, loops, labels)
        elif isinstance(stmt, (ast.While, ast.Repeat)):
            self._value(stmt.cond, scope)
            self._block(stmt.body, scope, loops + 1, labels)
        elif isinstance(stmt, ast.Loop):
            self._block(stmt.body, scope, loops + 1, labels)
        elif isinstance(stmt, ast.For):
            self._target(stmt.var, scope)
            self._value(stmt.start, scope)
            self._value(stmt.stop, scope)
            step = stmt.step
            if step is not None and (not isinstance(step, ast.IntLit) or step.value == 0):
                raise self.error(step, "FOR ... STEP needs a constant integer other than 0")
            self._block(stmt.body, scope, loops + 1, labels)
        elif isinstance(stmt, ast.Switch):
            self._value(stmt.selector, scope)
            for values, body, _ in stmt.cases:
                for value in values:
                    if not isinstance(value, (ast.IntLit, ast.StrLit, ast.BoolLit)):
                        raise self.error(
                            value, "CASE values must be constants (numbers or characters)"
                        )
                self._block(body, scope, loops, labels)
            if stmt.default is not None:
                self._block(stmt.default, scope, loops, labels)
        elif isinstance(stmt, ast.Goto):
            if not any(stmt.label.upper() in found for found in labels):
                raise self.error(
                    stmt,
                    f"GOTO {stmt.label}: no label {stmt.label} in this block or an enclosing "
                    f"one of {routine.name} (KRL does not jump into a block)",
                )
        elif isinstance(stmt, ast.Exit):
            if loops == 0:
                raise self.error(stmt, "EXIT outside a loop (LOOP, WHILE, FOR, REPEAT)")
        elif isinstance(stmt, ast.Return):
            if routine.is_function and stmt.value is None:
                raise self.error(stmt, f"RETURN in DEFFCT {routine.name} needs a value")
            if not routine.is_function and stmt.value is not None:
                raise self.error(
                    stmt, f"RETURN with a value in DEF {routine.name}: only a DEFFCT returns one"
                )
            if stmt.value is not None:
                self._value(stmt.value, scope)
        elif isinstance(stmt, (ast.WaitSec, ast.WaitFor)):
            self._value(stmt.seconds if isinstance(stmt, ast.WaitSec) else stmt.cond, scope)
        elif isinstance(stmt, ast.Motion):
            self._value(stmt.target, scope)
            for option in stmt.options:
                if option == "#TOOL":
                    raise self.refuse(stmt, f"{stmt.kind} ... #TOOL (motions relative to the tool)")
                if option not in MOTION_OPTIONS:
                    raise self.refuse(stmt, f"{stmt.kind} option {option}")
                if option == "#BASE" and not stmt.kind.endswith("_REL"):
                    raise self.error(
                        stmt, f"#BASE goes only after PTP_REL or LIN_REL, not {stmt.kind}"
                    )
        # Label, Halt, Continue: nothing to check.

    def _call_stmt(self, stmt: ast.CallStmt, scope: _Scope) -> None:
        key = stmt.name.upper()
        routine = self.routines.get(key)
        if routine is not None:
            if routine.is_function:
                raise self.error(
                    stmt, f"{routine.name} is a DEFFCT: use its value (x = {routine.name}(...))"
                )
            self._routine_args(stmt, routine, stmt.args, scope)
            return
        spec = MECH_MIND.get(key) or MESSAGES.get(key)
        if spec is not None:
            least, most = spec.arity
            if not least <= len(stmt.args) <= most:
                count = f"{least}" if least == most else f"{least} to {most}"
                raise self.error(
                    stmt,
                    f"{spec.name} takes {count} argument(s), {len(stmt.args)} given: "
                    f"{spec.signature()}",
                )
            for arg, p in zip(stmt.args, spec.params, strict=False):
                self._argument(
                    arg, p.out, p.kind == "INT_ARRAY", p.name, scope, string=p.kind == "STRING"
                )
            return
        if key in FUNCTIONS:
            raise self.error(
                stmt, f"{FUNCTIONS[key].name} is a function: use its value (x = {stmt.name}(...))"
            )
        if key == "BAS":
            raise self.refuse(
                stmt,
                "BAS (KUKA's motion-parameter package of the inline forms and the INI fold); "
                "write plain PTP/LIN lines",
            )
        if key in self.externals:
            raise self.refuse(
                stmt, f"{stmt.name}: an external routine (EXT); its code is not in this file"
            )
        raise self.refuse(
            stmt,
            f"{stmt.name}: no such routine in this file (mmkuka run knows the file's own "
            "DEFs, the Mech-Mind routines and MsgNotify/MsgState/MsgQuit)",
        )

    def _routine_args(
        self, node: object, routine: ast.Routine, args: tuple[ast.Expr, ...], scope: _Scope
    ) -> None:
        """A call of one of the file's routines: the count, then each argument."""
        if len(args) != len(routine.params):
            raise self.error(
                node, f"{routine.name} takes {len(routine.params)} argument(s), {len(args)} given"
            )
        for arg, param in zip(args, routine.params, strict=True):
            self._argument(arg, param.direction == "OUT", param.is_array, param.name, scope)

    def _argument(
        self,
        arg: ast.Expr,
        out: bool,
        array: bool,
        name: str,
        scope: _Scope,
        *,
        string: bool = False,
    ) -> None:
        # An IN CHAR array parameter takes a string constant too: Measure_Part(4,"door",...).
        string_in = not out and isinstance(arg, ast.StrLit)
        if array and not isinstance(arg, ast.WholeArray) and not string_in:
            raise self.error(
                arg, f"{name} is an array parameter: pass a whole array, e.g. Failed_Count[]"
            )
        if out:
            if not isinstance(arg, (ast.Name, ast.Index, ast.Member, ast.WholeArray)):
                raise self.error(arg, f"{name} is an OUT parameter: pass a variable, not a value")
            self._target(arg, scope)
        else:
            self._value(arg, scope, allow_whole=string or array)

    # -- expressions --

    def _name(self, node: ast.Name, scope: _Scope, *, write: bool, indexed: bool = False) -> None:
        key = node.key
        if key.startswith("$"):
            system = SYSTEM_VARIABLES.get(key)
            if system is not None and system[1] and not indexed:
                raise self.error(node, f"{node.name} needs an index, e.g. {node.name}[1]")
            if system is None:
                raise self.refuse(
                    node,
                    f"system variable {node.name} (mmkuka run has $FLAG[], $IN[], $OUT[], "
                    "$POS_ACT and $AXIS_ACT)",
                )
            if write and not system[2]:
                raise self.error(node, f"{node.name} is read-only")
            return
        declared = scope.lookup(key)
        if declared is None:
            if key not in scope.warned:
                scope.warned.add(key)
                where = scope.routine.name if scope.routine else "the .dat file"
                self.warn(
                    node,
                    f"{node.name} is not declared in {where} or in the .dat file; the run "
                    "stops if a line using it runs",
                )
            return
        if declared[0].startswith("?"):
            raise self.refuse(node, f"{node.name} is of type {declared[0][1:]}")
        if write and declared[2]:
            raise self.error(node, f"{node.name} is CONST")

    def _target(self, node: ast.Expr, scope: _Scope, *, string_value: bool = False) -> None:
        if isinstance(node, ast.Name):
            self._name(node, scope, write=True)
        elif isinstance(node, ast.Index):
            self._indexed(node, scope, write=True)
        elif isinstance(node, ast.Member):
            self._target(node.base, scope)
            self._member(node, scope)
        elif isinstance(node, ast.WholeArray):
            self._whole(node, scope, write=True)
        else:
            raise self.error(
                node, "only a variable, an array element or a component can be assigned"
            )

    def _indexed(self, node: ast.Index, scope: _Scope, *, write: bool) -> None:
        base = node.base
        if isinstance(base, ast.Name):
            self._name(base, scope, write=write, indexed=True)
            system = SYSTEM_VARIABLES.get(base.key)
            if system is not None:
                if not system[1]:
                    raise self.error(node, f"{base.name} is not an array")
                if len(node.indices) != 1:
                    raise self.error(node, f"{base.name}[] takes one index")
        elif isinstance(base, ast.Member):
            self._target(base, scope) if write else self._value(base, scope)
        else:
            self._value(base, scope)
        for index in node.indices:
            self._value(index, scope)

    def _whole(self, node: ast.WholeArray, scope: _Scope, *, write: bool) -> None:
        if not isinstance(node.base, ast.Name):
            raise self.error(node, "[] follows an array's name")
        self._name(node.base, scope, write=write, indexed=True)
        if node.base.key in SYSTEM_VARIABLES:
            raise self.refuse(node, f"{node.base.name}[] as a whole")

    def _member(self, node: ast.Member, scope: _Scope) -> None:
        base = node.base
        if isinstance(base, ast.Name):
            declared = scope.lookup(base.key)
            type_name = declared[0] if declared else SYSTEM_VARIABLES.get(base.key, ("",))[0]
            members = STRUCT_MEMBERS.get(type_name)
            if declared and declared[1] is not None:
                raise self.error(node, f"{base.name} is an array: index it before .{node.name}")
            if members is not None and node.name not in dict(members):
                raise self.error(node, f"{type_name} has no component {node.name}")
            if declared and members is None:
                raise self.error(node, f"{base.name} is {type_name}, which has no components")

    def _value(self, node: ast.Expr, scope: _Scope, *, allow_whole: bool = False) -> None:
        if isinstance(node, ast.Name):
            self._name(node, scope, write=False)
        elif isinstance(node, ast.Index):
            self._indexed(node, scope, write=False)
        elif isinstance(node, ast.Member):
            self._value(node.base, scope)
            self._member(node, scope)
        elif isinstance(node, ast.WholeArray):
            if not allow_whole:
                raise self.error(
                    node,
                    "a whole array (name[]) goes only into a routine's parameter or takes a string",
                )
            self._whole(node, scope, write=False)
        elif isinstance(node, ast.Call):
            self._call_expr(node, scope)
        elif isinstance(node, ast.Aggregate):
            if node.type_name is not None and node.type_name not in STRUCT_MEMBERS:
                raise self.refuse(node, f"aggregates of type {node.type_name}")
            if node.type_name is not None:
                members = dict(STRUCT_MEMBERS[node.type_name])
                for member, _ in node.items:
                    if member not in members:
                        raise self.error(node, f"{node.type_name} has no component {member}")
            for _, value in node.items:
                self._value(value, scope)
        elif isinstance(node, ast.Unary):
            self._value(node.operand, scope)
        elif isinstance(node, ast.Binary):
            self._value(node.left, scope)
            self._value(node.right, scope)
        elif isinstance(node, ast.EnumLit):
            raise self.refuse(node, f"enumeration values (#{node.name}) in expressions")
        # literals: nothing to check

    def _call_expr(self, node: ast.Call, scope: _Scope) -> None:
        key = node.name.upper()
        routine = self.routines.get(key)
        if routine is not None:
            if not routine.is_function:
                raise self.error(
                    node, f"{routine.name} is a DEF: it has no value; call it as a statement"
                )
            self._routine_args(node, routine, node.args, scope)
            return
        builtin = FUNCTIONS.get(key)
        if builtin is not None:
            if len(node.args) != builtin.arity:
                raise self.error(
                    node,
                    f"{builtin.name} takes {builtin.arity} argument(s), {len(node.args)} given",
                )
            for i, arg in enumerate(node.args):
                if builtin.out_first and i == 0:
                    self._argument(arg, True, True, f"{builtin.name}'s first argument", scope)
                else:
                    self._value(arg, scope, allow_whole=True)
            return
        if key in MECH_MIND or key in MESSAGES:
            raise self.error(
                node,
                f"{node.name} is called as a statement: its results come back in its "
                "OUT parameters",
            )
        if key in self.externals:
            raise self.refuse(
                node, f"{node.name}: an external function (EXTFCT); its code is not in this file"
            )
        raise self.refuse(
            node, f"{node.name}: no such function in this file or among the built-ins"
        )
