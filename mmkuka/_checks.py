"""Argument checks used package-wide: one rule, one message, one exception type.

Every check takes the parameter's name (as the caller knows it: ``"Time_Out"``,
``"--timeout"``, ``"MSR_Start_Measure.RobotID"``) and the value, and returns the
value as the plain builtin it was checked as (a subclass of ``int``/``float`` is
reduced to it, so the value checked is the value used) or raises
:class:`~mmkuka.InvalidArgument` naming parameter, value and rule. Booleans are
never numbers here. Files (config, profile, cell) catch ``InvalidArgument`` and
re-raise a :class:`~mmkuka.ConfigError` naming the file and key.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypeVar

from mmkuka._errors import ConfigError, InvalidArgument, show_value

__all__ = [
    "MAX_SECONDS",
    "check_choice",
    "check_int",
    "check_real",
    "check_seconds",
    "in_file",
]

MAX_SECONDS = 3600.0
"""The longest deadline or wait a call may be given (an hour: anything longer is a mistake)."""


def check_int(name: str, value: object, minimum: int, maximum: int, rule: str = "") -> int:
    """An ``int`` (not a ``bool``) with ``minimum <= value <= maximum``."""
    if type(value) is int and minimum <= value <= maximum:  # the hot path: a plain int
        return value
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidArgument(name, value, f"must be an int, {rule or _range(minimum, maximum)}")
    number = int.__int__(value)
    if not minimum <= number <= maximum:
        raise InvalidArgument(name, value, rule or f"must be {_range(minimum, maximum)}")
    return number


def check_choice(name: str, value: object, choices: tuple[int, ...] = (1, 2)) -> int:
    """An ``int`` that is one of ``choices``."""
    if isinstance(value, bool) or not isinstance(value, int) or value not in choices:
        listed = ", ".join(map(str, choices[:-1])) + f" or {choices[-1]}"
        raise InvalidArgument(name, value, f"must be {listed}")
    return int.__int__(value)


def check_real(
    name: str, value: object, minimum: float = -math.inf, maximum: float = math.inf
) -> float:
    """A finite ``int`` or ``float`` with ``minimum <= value <= maximum``, as a float.

    An integer too large for a float (``10**400``) is refused like infinity, never
    raised as ``OverflowError``.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidArgument(name, value, f"must be a finite number{_bounds(minimum, maximum)}")
    try:
        number = float(int.__int__(value)) if isinstance(value, int) else float.__float__(value)
    except OverflowError:
        number = math.inf
    if not (math.isfinite(number) and minimum <= number <= maximum):
        raise InvalidArgument(name, value, f"must be a finite number{_bounds(minimum, maximum)}")
    return number


def check_seconds(name: str, value: object, *, allow_zero: bool = False) -> float:
    """A deadline or wait in seconds: ``0 < value <= MAX_SECONDS`` (``0`` too if allowed)."""
    low = "0 <=" if allow_zero else "0 <"
    rule = f"must be a number of seconds, {low} value <= {MAX_SECONDS:g}"
    try:
        number = check_real(name, value, 0.0, MAX_SECONDS)
    except InvalidArgument:
        raise InvalidArgument(name, value, rule) from None
    if number == 0 and not allow_zero:
        raise InvalidArgument(name, value, rule)
    return number


_T = TypeVar("_T")


def in_file(where: str, check: Callable[..., _T], value: object, *rule: object) -> _T:
    """Run ``check(where, value, *rule)`` on a value read from a file (cell, profile,
    history); a broken rule becomes a :class:`~mmkuka.ConfigError` naming ``where``
    (the file and key) instead of an argument."""
    try:
        return check(where, value, *rule)
    except InvalidArgument as exc:
        raise ConfigError(f"{where}: {show_value(value)} {exc.rule}") from None


def _range(minimum: int, maximum: int) -> str:
    return f"{minimum}..{maximum}"


def _bounds(minimum: float, maximum: float) -> str:
    if minimum == -math.inf and maximum == math.inf:
        return ""
    if maximum == math.inf:
        return f" >= {minimum:g}"
    if minimum == -math.inf:
        return f" <= {maximum:g}"
    return f" with {minimum:g} <= value <= {maximum:g}"
