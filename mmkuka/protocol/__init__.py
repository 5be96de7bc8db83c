"""The sans-IO protocol layer: wire profile, codec and the connection object.

Nothing here touches a socket, a clock or a thread: bytes in, events out; events in,
bytes out (h11 is the model). :class:`Connection` is the one place that frames and
parses a connection's bytes; every front-end (the sync and async clients, the
emulator, the tracer, the proxy's decoder) drives one.
"""

from mmkuka._errors import RequestError as RequestError  # also here; documented in mmkuka
from mmkuka.protocol._fields import Field, FieldValue, format_float
from mmkuka.protocol._framing import DEFAULT_EOS, LineBuffer, parse_eos
from mmkuka.protocol.codec import Reply, Request, WireCodec, default_codec
from mmkuka.protocol.connection import (
    NEED_DATA,
    Connection,
    ConnectionClosed,
    Event,
    Refusal,
    Role,
)
from mmkuka.protocol.profile import (
    COMMANDS,
    DEFAULT_PROFILE,
    CommandProfile,
    CommandSpec,
    WireProfile,
    load_profile,
    profile_from_mapping,
)

__all__ = [
    "COMMANDS",
    "DEFAULT_EOS",
    "DEFAULT_PROFILE",
    "NEED_DATA",
    "CommandProfile",
    "CommandSpec",
    "Connection",
    "ConnectionClosed",
    "Event",
    "Field",
    "FieldValue",
    "LineBuffer",
    "Refusal",
    "Reply",
    "Request",
    "Role",
    "WireCodec",
    "WireProfile",
    "default_codec",
    "format_float",
    "load_profile",
    "parse_eos",
    "profile_from_mapping",
]
