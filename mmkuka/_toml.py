"""Reading the project's TOML files (wire profiles, cell files) as untrusted input."""

from __future__ import annotations

import sys
from typing import Any

from mmkuka._errors import ConfigError
from mmkuka._files import read_capped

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
        ConfigError: unreadable, not a regular file (a FIFO is refused without
            waiting for a writer), larger than ``max_bytes``, not UTF-8, not TOML, or
            nested too deeply for the parser; the message names the file.
    """
    raw = read_capped(source, max_bytes=max_bytes, name=source, what=what)
    try:
        data: dict[str, Any] = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{source}: invalid TOML: {exc}") from exc
    except RecursionError:
        # tomllib recurses once per nesting level: a = [[[...]]] 5000 deep exhausts
        # the stack. No real profile or cell nests more than a few levels.
        raise ConfigError(f"{source}: invalid TOML: arrays or tables nested too deeply") from None
    return data
