"""The errors of ``mmkuka run``: refused before running, or stopped while running.

Every class derives from :class:`mmkuka.MmkukaError` and from the matching builtin:

* :class:`KrlSyntaxError` (a ``SyntaxError``): the program (or its ``.dat``) is
  malformed; raised by :func:`~mmkuka.krl_program.parse` before anything is sent.
  :class:`KrlUnsupportedError` (also a ``NotImplementedError``) is a well-formed
  construct that ``mmkuka run`` does not execute (``CIRC``, ``INTERRUPT``, ...).
  :class:`KrlLimitError` (also a ``ValueError``) is a program over a size or nesting
  limit. Their message starts ``FILE:LINE:COL: ``.
* :class:`KrlRuntimeError` (a ``RuntimeError``) stops a running program at a line,
  like the controller does; the subclasses add the builtin of the fault
  (``NameError``, ``TypeError``, ``IndexError``, ``ZeroDivisionError``,
  ``OverflowError``, ``ValueError``, ``TimeoutError``). The run ends there, nothing
  more is sent, and the error is kept in the run's result.
"""

from __future__ import annotations

from mmkuka import MmkukaError

__all__ = [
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
]


class KrlError(MmkukaError):
    """Base of the errors of the KRL runner.

    Attributes:
        path: the file (the ``.src`` or its ``.dat``), as given.
        line: 1-based line number in that file, or 0 when the error has no line.
        column: 1-based column, or 0.
        reason: the message without the ``FILE:LINE:COL:`` prefix.
    """

    def __init__(self, path: str, line: int, column: int, reason: str) -> None:
        self.path = path
        self.line = line
        self.column = column
        self.reason = reason
        where = path if not line else f"{path}:{line}" if not column else f"{path}:{line}:{column}"
        super().__init__(f"{where}: {reason}")

    def __str__(self) -> str:
        # SyntaxError's own __str__ would append "(file, line N)"; keep ours.
        return str(self.args[0])


class KrlSyntaxError(KrlError, SyntaxError):
    """The program is not KRL that mmkuka run can parse; nothing was sent.

    Attributes:
        source_line: the offending line of the program (without its newline).
        expected: what the parser would have accepted there (display names).
    """

    def __init__(
        self,
        path: str,
        line: int,
        column: int,
        reason: str,
        *,
        source_line: str = "",
        expected: tuple[str, ...] = (),
    ) -> None:
        self.source_line = source_line
        self.expected = expected
        super().__init__(path, line, column, reason)

    def __str__(self) -> str:
        text = str(self.args[0])
        if self.source_line:
            caret = " " * (max(self.column, 1) - 1) + "^"
            text += f"\n    {self.source_line}\n    {caret}"
        return text


class KrlUnsupportedError(KrlSyntaxError, NotImplementedError):
    """Valid KRL that mmkuka run does not execute (refused at parse time)."""


class KrlLimitError(KrlSyntaxError, ValueError):
    """The program is over a limit (size, nesting, expression depth); nothing was sent."""


class KrlRuntimeError(KrlError, RuntimeError):
    """The running program stopped at a line, as the controller would stop it."""


class KrlNameError(KrlRuntimeError, NameError):
    """A name that is not declared (or not visible in this routine)."""


class KrlTypeError(KrlRuntimeError, TypeError):
    """A value of the wrong type for an operator, an assignment or a parameter."""


class KrlIndexError(KrlRuntimeError, IndexError):
    """An array index (or ``$FLAG``/``$IN``/``$OUT`` number) outside its range."""


class KrlZeroDivisionError(KrlRuntimeError, ZeroDivisionError):
    """Division (``/``, ``DIV``, ``MOD``) by zero."""


class KrlOverflowError(KrlRuntimeError, OverflowError):
    """An INT result outside -2147483648..2147483647, or a call or nesting too deep."""


class KrlUninitializedError(KrlRuntimeError, ValueError):
    """A variable (or member, or element) read before any value was given to it."""


class KrlArgumentError(KrlRuntimeError, ValueError):
    """A Mech-Mind routine refused an argument before sending (mmkuka's argument rules)."""


class KrlWaitTimeout(KrlRuntimeError, TimeoutError):
    """``WAIT FOR`` did not become true within the run's wait timeout."""
