r"""Every exception mmkuka raises, in one tree.

All derive from :class:`MmkukaError`; each one that resembles a builtin also inherits
it, so ``except ValueError`` / ``except ConnectionError`` / ``except TimeoutError``
work for callers who never import mmkuka's names::

    MmkukaError
    ├── ConfigError (ValueError)            a file (XML, profile, cell) is unusable
    ├── InvalidArgument (ValueError)        an argument breaks its rule; nothing sent
    ├── ProtocolError                       something broke the wire protocol
    │   ├── LocalProtocolError (ValueError) ... we were asked to (our side's fault)
    │   └── RemoteProtocolError             ... the peer did (also a CommunicationError)
    │       ├── RequestError                    a request a server answers 8002
    │       └── CalibrationLimitExceeded        a 701 loop that never ends
    ├── CommunicationError (ConnectionError)  connect, send or receive failed
    │   ├── ConnectError                      no connection: nothing was sent
    │   │   └── ConnectTimeout (also a ReplyTimeout)
    │   ├── ReplyTimeout (TimeoutError)       no reply before the deadline
    │   └── RemoteProtocolError
    ├── MsrError                            the server answered an error status
    │   └── CalibrationFailed
    ├── MoveError (RuntimeError)            the robot could not reach a target
    ├── MissingDependency (ImportError)     an optional extra is not installed
    ├── NotInitializedError (RuntimeError)  a KRL routine before MM_Init_Socket
    ├── FieldError (ValueError)             received field text breaks its rule
    └── TraceFormatError (ValueError)       a trace file line is not a record

The KRL routines turn every :class:`CommunicationError` (remote protocol errors
included) into status -99; local errors and invalid arguments are raised.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mmkuka._calibration import CalibrationResult

__all__ = [
    "CalibrationFailed",
    "CalibrationLimitExceeded",
    "CommunicationError",
    "ConfigError",
    "ConnectError",
    "ConnectTimeout",
    "FieldError",
    "InvalidArgument",
    "LocalProtocolError",
    "MissingDependency",
    "MmkukaError",
    "MoveError",
    "MsrError",
    "NotInitializedError",
    "ProtocolError",
    "RemoteProtocolError",
    "ReplyTimeout",
    "RequestError",
    "TraceFormatError",
    "show_value",
]

_SHOW_CHARS = 60


def show_value(value: object) -> str:
    """``repr(value)`` for a message, cut short and safe for any value.

    A 5,000-digit integer cannot be turned into text under Python's default
    int-to-str limit, and a 64 KiB string would drown the message: both are
    summarised instead of quoted.
    """
    if isinstance(value, int) and not isinstance(value, bool):
        bits = int.bit_length(value)
        if bits > 128:  # ~39 digits: far beyond any field, and cheap to describe
            sign = "-" if value < 0 else ""
            return f"<{sign}int of about {int(bits * 0.30103) + 1} digits>"
    try:
        text = repr(value)
    except Exception as exc:  # a hostile __repr__ must not hide the real error
        return f"<{type(value).__name__} (repr failed: {type(exc).__name__})>"
    if len(text) > _SHOW_CHARS:
        return f"{text[:_SHOW_CHARS]}... ({len(text)} characters)"
    return text


class MmkukaError(Exception):
    """Base class of every error raised by mmkuka."""


class ConfigError(MmkukaError, ValueError):
    """An EthernetKRL XML file, a wire profile or a cell file is unusable.

    The message names the file, the element (or key) and the problem.
    """


class InvalidArgument(MmkukaError, ValueError):
    """An argument breaks its rule; raised before any byte is sent.

    Attributes:
        parameter: the parameter's name (``"MSR_Start_Measure.Piece_SN"``, ``"Time_Out"``).
        value: what was given.
        rule: the rule it breaks, in words.
    """

    def __init__(self, parameter: str, value: object, rule: str) -> None:
        self.parameter = parameter
        self.value = value
        self.rule = rule
        super().__init__(f"{parameter}={show_value(value)} is invalid: {rule}")


class FieldError(MmkukaError, ValueError):
    """Received field text breaks its rule (raised by ``Field.parse``).

    A server answers such a request 8002; a client reports such a reply as a
    :class:`RemoteProtocolError`.
    """


class ProtocolError(MmkukaError):
    """Something broke the wire protocol: see :class:`LocalProtocolError` (our side)
    and :class:`RemoteProtocolError` (the peer)."""


class LocalProtocolError(ProtocolError, ValueError):
    """We were asked to put something illegal on the wire (our side's fault).

    Examples: an unknown routine, a second request while one is outstanding, a
    request on a closed connection.
    """


class CommunicationError(MmkukaError, ConnectionError):
    """Connecting, sending or receiving failed (the KRL routines turn this into -99).

    Attributes:
        raw: bytes received that are part of the failure (an unfinished record held
            at a timeout, the record that broke the protocol), or empty.
    """

    raw: bytes = b""


class RemoteProtocolError(ProtocolError, CommunicationError):
    """The peer sent something the protocol does not allow (remote fault).

    Examples: a reply whose first field is not the request's command code, a
    non-integer status, missing output fields, bytes before any request was sent,
    more than BUFFSIZE bytes without an end of record, or the connection closed in
    the middle of a record.

    Attributes:
        raw: the offending bytes as received (may be empty).
        partial: the bytes never got an end of record (cut off by a close, or more
            than BUFFSIZE of them).
    """

    def __init__(self, message: str, *, raw: bytes = b"", partial: bool = False) -> None:
        super().__init__(message)
        self.raw = raw
        self.partial = partial


class RequestError(RemoteProtocolError):
    """A received request breaks the protocol; a server answers ``<echo>,<status>``.

    Attributes:
        echo: the command code to echo (the request's first field when it is a
            decimal integer of at most 9 digits, else ``"0"``).
        status: the status hint to answer with (8002: invalid parameter).
        reason: why, for logs.
        routine: the routine if the command code was recognised, else None.
    """

    def __init__(
        self, echo: str, reason: str, routine: str | None = None, *, raw: bytes = b""
    ) -> None:
        super().__init__(f"request {echo}: {reason}", raw=raw)
        self.echo = echo
        self.status = 8002
        self.reason = reason
        self.routine = routine


class ReplyTimeout(CommunicationError, TimeoutError):
    """No complete reply before the deadline (the message names routine and deadline)."""


class ConnectError(CommunicationError):
    """No connection could be made (refused, unreachable, timed out): nothing was sent.

    Every other :class:`CommunicationError` may have happened after the request went
    out, so the server may have executed it.
    """


class ConnectTimeout(ReplyTimeout, ConnectError):
    """No connection before the deadline.

    Also a :class:`ReplyTimeout`: before 0.2 a connect timeout was reported as one,
    and ``except ReplyTimeout`` keeps catching both.
    """


def _call_text(routine: str, args: Mapping[str, object] | None) -> str:
    if not args:
        return routine
    shown = ", ".join(f"{name}={show_value(value)}" for name, value in args.items())
    return f"{routine}({shown})"


class MsrError(MmkukaError):
    """The server answered with an error status code.

    Attributes:
        command: the KRL routine.
        status: the code as received.
        description: its one-line meaning.
        args: the key arguments of the call (part ID, SN, feature ...), or empty.
    """

    def __init__(self, command: str, status: int, args: Mapping[str, object] | None = None) -> None:
        from mmkuka._status import describe

        self.command = command
        self.status = status
        self.description = describe(status)
        self.args_sent: Mapping[str, object] = dict(args or {})
        super().__init__(
            f"{_call_text(command, args)} failed with status {status}: {self.description}"
        )


class MoveError(MmkukaError, RuntimeError):
    """A robot could not reach a target; raise it (or return False) from ``move``."""


class MissingDependency(MmkukaError, ImportError):
    """A feature needs an optional package that is not installed.

    The message names the package and the command that installs it, e.g.
    ``pip install "mmkuka[web]"`` for the emulator's web view.
    """


class CalibrationLimitExceeded(RemoteProtocolError):
    """The server handed out more than ``max_points`` points without finishing.

    A :class:`RemoteProtocolError`, so ``MM_Calib`` returns -99 and
    :meth:`mmkuka.Client.calibrate` raises it.

    Attributes:
        max_points: the limit that was reached.
        result: the steps done before stopping (status 7101, not finished).
    """

    def __init__(self, max_points: int, result: CalibrationResult) -> None:
        super().__init__(
            f"MM_Calib: the server handed out more than max_points={max_points} points "
            "without finishing; stopped before moving to the next one"
        )
        self.max_points = max_points
        self.result = result


class CalibrationFailed(MsrError):
    """The server ended the calibration with an error status (7001..7004, ...).

    Raised by :meth:`mmkuka.Client.calibrate`; ``MM_Calib`` returns the status.

    Attributes:
        result: the steps done before the error, with ``status`` the server's code.
    """

    def __init__(self, result: CalibrationResult) -> None:
        self.result = result
        super().__init__("MM_Calib", result.status)


class NotInitializedError(MmkukaError, RuntimeError):
    """A KRL routine was called before ``MM_Init_Socket``."""


class TraceFormatError(MmkukaError, ValueError):
    """A trace file line is not a trace record (names the file and line)."""
