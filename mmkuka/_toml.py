"""Reading the project's TOML files (wire profiles, cell files) as untrusted input."""

from __future__ import annotations

import sys
from typing import Any

from mmkuka._errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib  # type: ignore[import-not-found,unused-ignore]

__all__ = ["read_toml"]


def read_toml(source: str, *, what: str, max_bytes: int) -> dict[str, Any]:
    """Read and parse a TOML file of at most ``max_bytes`` bytes.

    Args:
        source: the file path (also used in messages).
        what: what the file is, for messages (``"wire profile"``, ``"cell file"``).
        max_bytes: larger files are refused without being read further.

    Returns:
        The parsed document.

    Raises:
        ConfigError: unreadable, larger than ``max_bytes``, not UTF-8 or not TOML;
            the message names the file.
    """
    try:
        with open(source, "rb") as stream:
            raw = stream.read(max_bytes + 1)
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read {what}: {exc.strerror or exc}") from exc
    if len(raw) > max_bytes:
        raise ConfigError(f"{source}: {what} is larger than {max_bytes} bytes")
    try:
        data: dict[str, Any] = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{source}: invalid TOML: {exc}") from exc
    return data
