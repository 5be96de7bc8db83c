"""Fault injection: make the emulator misbehave on purpose, for the robot's -99 paths.

A :class:`Fault` says *what* goes wrong (``kind``), *when* (``command``, ``part``,
``after``, ``count``) and with which parameters. Faults come from a cell file's
``[[faults]]`` array or from :meth:`mmkuka.emulator.Emulator.inject`; the first
active fault that matches a request applies to it.

Kinds (the parameters each one uses in brackets):

* ``no_reply`` — read the request, answer nothing; the connection stays open until
  the client closes it or the idle timeout ends it.
* ``delay`` [``seconds``] — send the normal reply after ``seconds``.
* ``close`` — close the connection without replying.
* ``partial`` [``size``] — send the first ``size`` bytes of the reply (default: all
  but the last field and the terminator), then close: the record is cut off.
* ``split`` [``chunk``, ``pause``] — send the normal reply in ``chunk``-byte pieces
  with ``pause`` seconds between them (a correct client must reassemble it).
* ``garbage`` [``data``] — send ``data`` exactly as given instead of the reply.
* ``wrong_echo`` [``echo``] — the normal reply with its first field replaced by
  ``echo`` (default: the command code + 1).
* ``oversize`` [``size``] — a reply of ``size`` bytes (default 70000, over the
  robot's BUFFSIZE limit of 65534) whose record end comes only at the very end.
* ``status`` [``status``] — answer ``<code>,<status>`` (default 8007, Mech-MSR
  project run error) instead of the normal reply.

``process`` decides whether the request still reaches the state machine. By default
it does for the kinds that deliver (a mangled form of) the real reply — ``delay``,
``split``, ``partial``, ``wrong_echo`` — and does not for the others, whose request
the server never understood or never answered. ``process=True`` on ``no_reply`` or
``close`` models the nasty case "the server did it, but the reply was lost".
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import attrs

from mmkuka._checks import check_int, check_seconds
from mmkuka._errors import ConfigError
from mmkuka.protocol._fields import KRL_INT_MAX, KRL_INT_MIN
from mmkuka.protocol.profile import COMMANDS

__all__ = ["FAULT_KINDS", "FAULT_OPTIONS", "Fault", "FaultPlan", "fault_from_mapping"]

FAULT_KINDS: tuple[str, ...] = (
    "no_reply",
    "delay",
    "close",
    "partial",
    "split",
    "garbage",
    "wrong_echo",
    "oversize",
    "status",
)
"""Every fault kind, see the module documentation."""

FAULT_OPTIONS: dict[str, tuple[str, ...]] = {
    "no_reply": (),
    "delay": ("seconds",),
    "close": (),
    "partial": ("size",),
    "split": ("chunk", "pause"),
    "garbage": ("data",),
    "wrong_echo": ("echo",),
    "oversize": ("size",),
    "status": ("status",),
}
"""The parameters each kind uses (besides ``command``, ``part``, ``count``, ``after``
and ``process``, which every kind has)."""

# Kinds whose output is built from the real reply, so the request is processed.
_PROCESSING_KINDS = frozenset({"delay", "split", "partial", "wrong_echo"})

_MAX_SECONDS = 3600.0
_MAX_OVERSIZE = 16 * 1024 * 1024  # far over any BUFFSIZE, still bounded in memory
_DEFAULT_GARBAGE = b"\xff\xfeGARBAGE,@@\r\n"


def _check_command(instance: Fault, attribute: attrs.Attribute[Any], value: object) -> None:
    if value is not None and value not in COMMANDS:
        raise ValueError(
            f"Fault command={value!r} is not a KRL routine; known: {', '.join(COMMANDS)}"
        )


def _check_kind(instance: Fault, attribute: attrs.Attribute[Any], value: object) -> None:
    if value not in FAULT_KINDS:
        raise ValueError(f"Fault kind {value!r} is unknown; known: {', '.join(FAULT_KINDS)}")


def _optional_int(lo: int, hi: int) -> Any:
    def check(instance: Fault, attribute: attrs.Attribute[Any], value: object) -> None:
        if value is None:
            return
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise ValueError(f"Fault {attribute.name}={value!r} must be an integer {lo}..{hi}")

    return check


def _int(lo: int, hi: int) -> Any:
    def check(instance: Fault, attribute: attrs.Attribute[Any], value: object) -> None:
        check_int(f"Fault {attribute.name}", value, lo, hi, f"must be an integer {lo}..{hi}")

    return check


def _seconds(instance: Fault, attribute: attrs.Attribute[Any], value: object) -> None:
    check_seconds(f"Fault {attribute.name}", value, allow_zero=True)


def _echo(instance: Fault, attribute: attrs.Attribute[Any], value: object) -> None:
    if value is None:
        return
    if not isinstance(value, str) or not value.isascii() or any(c in value for c in ",\r\n\0"):
        raise ValueError(f"Fault echo={value!r} must be ASCII text without ',', CR, LF or NUL")


@attrs.frozen
class Fault:
    """One fault rule. See the module documentation for the kinds.

    Attributes:
        kind: one of :data:`FAULT_KINDS`.
        command: the KRL routine it applies to (``"MSR_Measure_Feature"``), or
            ``None`` for every request (including undecodable ones).
        part: only requests for this part ID (the first request field), or ``None``.
        count: how many times it fires; ``None`` = every matching request.
        after: let this many matching requests through normally first.
        seconds: ``delay``: wait before the reply.
        chunk: ``split``: bytes per piece.
        pause: ``split``: seconds between pieces.
        data: ``garbage``: the bytes sent (exactly, no terminator added).
        echo: ``wrong_echo``: the first field sent; ``None`` = command code + 1.
        size: ``oversize``: reply size in bytes; ``partial``: bytes sent before the
            close (``None``: default of the kind).
        status: ``status``: the status code answered.
        process: whether the request still reaches the state machine; ``None`` =
            the kind's default (see module documentation).
    """

    kind: str = attrs.field(validator=_check_kind)
    command: str | None = attrs.field(default=None, validator=_check_command)
    part: int | None = attrs.field(default=None, validator=_optional_int(1, 99))
    count: int | None = attrs.field(default=None, validator=_optional_int(1, KRL_INT_MAX))
    after: int = attrs.field(default=0, validator=_int(0, KRL_INT_MAX))
    seconds: float = attrs.field(default=1.0, validator=_seconds)
    chunk: int = attrs.field(default=1, validator=_int(1, 65536))
    pause: float = attrs.field(default=0.02, validator=_seconds)
    data: bytes = attrs.field(default=_DEFAULT_GARBAGE)
    echo: str | None = attrs.field(default=None, validator=_echo)
    size: int | None = attrs.field(default=None, validator=_optional_int(0, _MAX_OVERSIZE))
    status: int = attrs.field(default=8007, validator=_int(KRL_INT_MIN, KRL_INT_MAX))
    process: bool | None = None

    @data.validator
    def _check_data(self, attribute: attrs.Attribute[bytes], value: object) -> None:
        if not isinstance(value, bytes) or len(value) > 65536:
            raise ValueError(f"Fault data={value!r} must be bytes, at most 65536")

    @property
    def processes(self) -> bool:
        """True if the request reaches the state machine despite the fault."""
        if self.process is not None:
            return self.process
        return self.kind in _PROCESSING_KINDS

    def describe(self) -> str:
        """A one-line description for logs."""
        what = self.command or "any command"
        if self.part is not None:
            what += f" of part {self.part}"
        times = "always" if self.count is None else f"{self.count}x"
        return f"{self.kind} on {what} ({times}, after {self.after})"


_FAULT_KEYS = frozenset(
    {
        "fault",
        "command",
        "part",
        "count",
        "after",
        "seconds",
        "chunk",
        "pause",
        "data",
        "echo",
        "size",
        "status",
        "process",
    }
)


def fault_from_mapping(table: Mapping[str, Any], where: str) -> Fault:
    """Build a :class:`Fault` from one ``[[faults]]`` table of a cell file.

    The kind is the ``fault`` key; ``data`` is a string sent as Latin-1 bytes (TOML
    escapes such as ``"\\u00ff"`` or ``"\\r\\n"`` give any byte).

    Raises:
        ConfigError: naming ``where``, the key and the problem.
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: must be a table")
    unknown = set(table) - _FAULT_KEYS
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_FAULT_KEYS)}"
        )
    if "fault" not in table:
        raise ConfigError(f"{where}: missing key 'fault' (one of {', '.join(FAULT_KINDS)})")
    kwargs = {k: v for k, v in table.items() if k != "fault"}
    if "data" in kwargs:
        data = kwargs["data"]
        try:
            kwargs["data"] = data.encode("latin-1")
        except (AttributeError, UnicodeEncodeError):
            raise ConfigError(
                f"{where} data: {data!r} must be a string of characters U+0000..U+00FF"
            ) from None
    if "process" in kwargs and not isinstance(kwargs["process"], bool):
        raise ConfigError(f"{where} process: {kwargs['process']!r} must be true or false")
    for key in ("seconds", "pause"):
        if isinstance(kwargs.get(key), int) and not isinstance(kwargs[key], bool):
            kwargs[key] = float(kwargs[key])
    try:
        return Fault(table["fault"], **kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


@attrs.define
class _Active:
    fault: Fault
    seen: int = 0
    fired: int = 0


class FaultPlan:
    """The active faults of one emulator; thread-safe.

    Faults are tried in the order they were added; the first one that matches a
    request and still has shots left fires. A fault whose ``count`` is used up is
    dropped.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active: list[_Active] = []
        self.armed = False
        """Whether any fault is armed, kept with the list because every request reads it.

        It is read without the lock, so a fault armed from another thread at this
        moment applies from the next request."""

    def add(self, fault: Fault) -> Fault:
        """Arm ``fault``; returns it (for :meth:`remove`)."""
        with self._lock:
            self._active.append(_Active(fault))
            self.armed = True
        return fault

    def remove(self, fault: Fault) -> bool:
        """Disarm the first armed copy of ``fault``; True if one was armed."""
        with self._lock:
            for i, active in enumerate(self._active):
                if active.fault == fault:
                    del self._active[i]
                    self.armed = bool(self._active)
                    return True
        return False

    def clear(self) -> None:
        """Disarm every fault."""
        with self._lock:
            self._active.clear()
            self.armed = False

    @property
    def faults(self) -> list[Fault]:
        """The armed faults, in matching order."""
        with self._lock:
            return [a.fault for a in self._active]

    def counts(self) -> list[tuple[Fault, int, int]]:
        """The armed faults, in matching order, each with ``(seen, fired)``.

        ``seen`` counts the matching requests so far (those let through by ``after``
        included), ``fired`` the ones the fault applied to; a fault with a
        ``count`` has ``count - fired`` shots left.
        """
        with self._lock:
            return [(a.fault, a.seen, a.fired) for a in self._active]

    def match(self, routine: str | None, part: int | None) -> Fault | None:
        """Return the fault that fires for this request (and count it), or None."""
        if not self._active:  # the usual case: nothing armed, no lock to take
            return None
        with self._lock:
            for i, active in enumerate(self._active):
                fault = active.fault
                if fault.command is not None and fault.command != routine:
                    continue
                if fault.part is not None and fault.part != part:
                    continue
                active.seen += 1
                if active.seen <= fault.after:
                    continue
                active.fired += 1
                if fault.count is not None and active.fired >= fault.count:
                    del self._active[i]
                    self.armed = bool(self._active)
                return fault
        return None
