"""Field rules: one object per kind of wire field (protocol.md §2 and §8).

A :class:`Field` is the single place that knows a field's rule. The client uses
:meth:`Field.validate` on Python values before anything is sent, the emulator uses
:meth:`Field.parse` on received text (a failure there is answered 8002), and both
sides use :meth:`Field.format` to write it.
"""

from __future__ import annotations

import math
import re

import attrs

from mmkuka._checks import check_int, check_real
from mmkuka._errors import FieldError, InvalidArgument

__all__ = [
    "KRL_INT_MAX",
    "KRL_INT_MIN",
    "Field",
    "FieldValue",
    "FloatField",
    "IntField",
    "StrField",
    "format_float",
]

KRL_INT_MIN = -2147483648
KRL_INT_MAX = 2147483647

FieldValue = int | float | str

_INT_TEXT = re.compile(r"[+-]?[0-9]+\Z")
# Any decimal notation a server might write ("1", "-0.5", "1.5e3", ".5"), never nan/inf.
_FLOAT_TEXT = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?\Z")
_ALNUM = re.compile(r"[A-Za-z0-9]*\Z")


_MAX_INT_DIGITS = 30  # significant digits beyond any field's range
_SHOW_MAX = 40


def _show(text: str) -> str:
    """Quote received text for a message, cut short (a reply can be 64 KiB)."""
    if len(text) > _SHOW_MAX:
        return f"{text[:_SHOW_MAX]!r}... ({len(text)} characters)"
    return repr(text)


def format_float(value: float, decimals: int = 6) -> str:
    """Fixed point with ``decimals`` digits; never writes a negative zero."""
    text = f"{value:.{decimals}f}"
    if text.startswith("-") and text.strip("-0.") == "":
        return text[1:]
    return text


@attrs.frozen
class Field:
    """Base of the field rules. ``rule`` is the human-readable rule used in errors."""

    rule: str

    def validate(self, name: str, value: object) -> FieldValue:  # pragma: no cover - abstract
        """Check a caller's value before anything is sent.

        Args:
            name: the parameter's name, used in the error message.
            value: the value as the caller gave it.

        Returns:
            The plain ``int``/``float``/``str`` to write (a subclass of those is
            reduced to the builtin, so the value checked is the value sent).

        Raises:
            InvalidArgument: ``value`` has the wrong type or breaks the rule.
        """
        raise NotImplementedError

    def parse(self, text: str) -> FieldValue:  # pragma: no cover - abstract
        """Read one received field.

        Args:
            text: the field's text, as it came off the wire.

        Returns:
            The value.

        Raises:
            FieldError: ``text`` breaks the rule (the emulator answers such a
                request 8002; the client reports such a reply as a protocol error).
        """
        raise NotImplementedError

    def format(self, value: FieldValue) -> str:  # pragma: no cover - abstract
        """Write a value (already validated or parsed) as the field's wire text.

        Args:
            value: the value to write.

        Returns:
            The text, without separators.
        """
        raise NotImplementedError

    @property
    def default(self) -> FieldValue:  # pragma: no cover - abstract
        """The value of an output a reply does not carry, and of a missing argument.

        0, 0.0 or ``""``; an integer field whose range excludes 0 uses its minimum.
        """
        raise NotImplementedError


@attrs.frozen
class IntField(Field):
    """A decimal integer within ``minimum..maximum``. Booleans are not integers here."""

    minimum: int = KRL_INT_MIN
    maximum: int = KRL_INT_MAX

    def validate(self, name: str, value: object) -> int:
        # check_int returns the plain int: a subclass cannot steer the range or the text.
        return check_int(name, value, self.minimum, self.maximum, self.rule)

    def parse(self, text: str) -> int:
        if len(text) <= 9 and text.isdigit() and text.isascii():
            value = int(text)  # the usual case: a few plain digits, no sign
        else:
            if not _INT_TEXT.match(text):
                raise FieldError(f"{_show(text)} is not a decimal integer")
            if len(text.lstrip("+-").lstrip("0")) > _MAX_INT_DIGITS:
                # Far outside any range; int() would refuse (or take long over) huge strings.
                raise FieldError(f"{_show(text)} is outside {self.rule}")
            value = int(text)
        if not self.minimum <= value <= self.maximum:
            raise FieldError(f"{_show(text)} is outside {self.rule}")
        return value

    def format(self, value: FieldValue) -> str:
        return str(int(value))

    @property
    def default(self) -> int:
        return 0 if self.minimum <= 0 <= self.maximum else self.minimum


@attrs.frozen
class StrField(Field):
    """ASCII letters and digits only, ``min_len..max_len`` characters.

    The protocol has no escaping, so a separator, terminator or NUL inside a field
    would change the meaning of the line; the alphabet excludes them all.
    """

    min_len: int = 0
    max_len: int = 30

    def validate(self, name: str, value: object) -> str:
        if not isinstance(value, str):
            raise InvalidArgument(name, value, f"must be a str, {self.rule}")
        # The plain str: a subclass's __str__/__len__ must not change what is checked
        # versus what is written (that would let a separator or CR LF onto the wire).
        text = str.__str__(value)
        if not (_ALNUM.match(text) and text.isascii()) or not (
            self.min_len <= len(text) <= self.max_len
        ):
            raise InvalidArgument(name, value, self.rule)
        return text

    def parse(self, text: str) -> str:
        if not (_ALNUM.match(text) and text.isascii()):
            raise FieldError(f"{_show(text)} holds characters other than ASCII letters and digits")
        if not self.min_len <= len(text) <= self.max_len:
            raise FieldError(f"{_show(text)} is outside {self.rule}")
        return text

    def format(self, value: FieldValue) -> str:
        return str(value)

    @property
    def default(self) -> str:
        return ""


@attrs.frozen
class FloatField(Field):
    """A finite real number; written in fixed point (6 decimals by default)."""

    def validate(self, name: str, value: object) -> float:
        try:
            return check_real(name, value)  # converted once: the number checked is the one sent
        except InvalidArgument:
            raise InvalidArgument(name, value, f"must be a number, {self.rule}") from None

    def parse(self, text: str) -> float:
        if not _FLOAT_TEXT.match(text):
            raise FieldError(f"{_show(text)} is not a decimal number")
        value = float(text)
        if not math.isfinite(value):  # "1e999" matches the pattern but is infinite
            raise FieldError(f"{_show(text)} is not a finite number")
        return value

    def format(self, value: FieldValue) -> str:
        return format_float(float(value))

    @property
    def default(self) -> float:
        return 0.0


# The rules of protocol.md §8, shared by every command that uses them.
ROBOT_ID = IntField("integer 1..99 (the configured part ID)", 1, 99)
JOB = IntField("integer >= 1 (the Mech-Metrics project / Job ID)", 1, KRL_INT_MAX)
PIECE_NAME = StrField("1..20 ASCII letters or digits", 1, 20)
PIECE_SN_OPTIONAL = StrField("0..30 ASCII letters or digits (empty: given later by 804)", 0, 30)
PIECE_SN = StrField("1..30 ASCII letters or digits", 1, 30)
KRL_INT = IntField(f"integer in KRL INT range {KRL_INT_MIN}..{KRL_INT_MAX}")
INDEX_NUM = IntField("integer 1..999 (the feature index)", 1, 999)
CALIB_STATE = IntField("0 (start), 1 (reached) or 2 (failed to reach)", 0, 2)
CALIB_DONE = IntField("0 (next point) or 1 (finished)", 0, 1)
REAL = FloatField("a finite number")
COUNT = IntField("integer 0..2147483647", 0, KRL_INT_MAX)
FLAG01 = IntField("0 or 1", 0, 1)
