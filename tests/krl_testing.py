"""Helpers for the KRL runner's tests (tests/krl_program/): write a program, run it.

Nothing here connects anywhere: programs that call Mech-Mind routines are run by the
tests against an in-process emulator on 127.0.0.1 (``host=``/``port=`` or
``--emulator``), never against the XML's address.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import pytest

from mmkuka.krl_program import KrlSyntaxError, RunResult, parse, run

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
KRL_EXAMPLES = EXAMPLES / "krl"
TEACHING_CELL = ROOT / "mmkuka" / "emulator" / "cells" / "teaching.toml"


def write(tmp_path: Path, src: str, dat: str | None = None, name: str = "prog") -> Path:
    """Write ``name.src`` (and ``name.dat``) with the text dedented; return the .src path."""
    path = tmp_path / f"{name}.src"
    path.write_text(textwrap.dedent(src).lstrip("\n"), encoding="utf-8")
    if dat is not None:
        (tmp_path / f"{name}.dat").write_text(textwrap.dedent(dat).lstrip("\n"), encoding="utf-8")
    return path


def body(statements: str, decls: str = "") -> str:
    """A one-routine program ``DEF prog()`` with these declarations and statements."""
    inner = textwrap.indent(textwrap.dedent(decls).strip("\n"), "  ")
    code = textwrap.indent(textwrap.dedent(statements).strip("\n"), "  ")
    return f"DEF prog()\n{inner}\n{code}\nEND\n"


def run_text(tmp_path: Path, src: str, dat: str | None = None, **kwargs: Any) -> RunResult:
    """Write and run a program (no server: for programs without Mech-Mind routines)."""
    kwargs.setdefault("sleep", None)
    return run(write(tmp_path, src, dat), **kwargs)


def refusal(tmp_path: Path, src: str, dat: str | None = None) -> KrlSyntaxError:
    """The error :func:`parse` raises for this program (the test fails if none)."""
    path = write(tmp_path, src, dat)
    with pytest.raises(KrlSyntaxError) as caught:
        parse(path)
    return caught.value


def first_line(error: BaseException, tmp_path: Path) -> str:
    """The first line of an error's message, with the temporary directory cut off."""
    return str(error).split("\n")[0].replace(f"{tmp_path}/", "")
