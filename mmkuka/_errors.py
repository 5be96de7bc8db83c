r"""The exception hierarchy.

Every exception mmkuka raises derives from :class:`MmkukaError`. Those that resemble a
builtin also inherit it (:class:`ConfigError`, :class:`InvalidArgument` and
:class:`LocalProtocolError` are ``ValueError`` subclasses, :class:`CommunicationError` a
``ConnectionError``, :class:`ReplyTimeout` a ``TimeoutError``,
:class:`NotInitializedError` a ``RuntimeError``), so ``except ValueError`` and the like
work for callers who never import mmkuka's names. :class:`MsrError` (the server said no)
resembles no builtin.
"""

from __future__ import annotations

__all__ = [
    "CommunicationError",
    "ConfigError",
    "InvalidArgument",
    "LocalProtocolError",
    "MmkukaError",
    "MsrError",
    "NotInitializedError",
    "ProtocolError",
    "ReplyTimeout",
]


class MmkukaError(Exception):
    """Base class of every error raised by mmkuka."""


class ConfigError(MmkukaError, ValueError):
    """An EthernetKRL XML file, a wire profile or a cell file is unusable.

    The message names the file, the element (or key) and the problem.
    """


class InvalidArgument(MmkukaError, ValueError):
    """An argument breaks its rule; raised before any byte is sent.

    Attributes name what was refused so callers can report it without parsing text.
    """

    def __init__(self, parameter: str, value: object, rule: str) -> None:
        self.parameter = parameter
        self.value = value
        self.rule = rule
        super().__init__(f"{parameter}={value!r} is invalid: {rule}")


class LocalProtocolError(MmkukaError, ValueError):
    """We were asked to put something illegal on the wire (our side's fault)."""


class CommunicationError(MmkukaError, ConnectionError):
    """Connecting, sending or receiving failed (the KRL routines turn this into -99)."""


class ProtocolError(CommunicationError):
    """The peer sent something the protocol does not allow (remote fault).

    Examples: a reply whose first field is not the request's command code, a
    non-integer status, missing output fields, more than BUFFSIZE bytes without an
    end-of-record, or the connection closed in the middle of a record.
    """


class ReplyTimeout(CommunicationError, TimeoutError):
    """No complete reply (or no connection) before the deadline."""


class MsrError(MmkukaError):
    """The server answered with an error status code.

    ``status`` is the code as received; ``description`` is its one-line meaning.
    """

    def __init__(self, command: str, status: int) -> None:
        from mmkuka._status import describe

        self.command = command
        self.status = status
        self.description = describe(status)
        super().__init__(f"{command} failed with status {status}: {self.description}")


class NotInitializedError(MmkukaError, RuntimeError):
    """A KRL routine was called before ``MM_Init_Socket``."""
