"""The sans-IO protocol layer: wire profile, field rules, codec and framing.

Nothing here touches a socket: bytes in, values out, bytes out (h11 is the model).
"""

from mmkuka.protocol._fields import Field, FieldValue, format_float
from mmkuka.protocol._framing import DEFAULT_EOS, LineBuffer, parse_eos
from mmkuka.protocol.codec import Reply, Request, RequestError, WireCodec, default_codec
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
    "CommandProfile",
    "CommandSpec",
    "Field",
    "FieldValue",
    "LineBuffer",
    "Reply",
    "Request",
    "RequestError",
    "WireCodec",
    "WireProfile",
    "default_codec",
    "format_float",
    "load_profile",
    "parse_eos",
    "profile_from_mapping",
]
