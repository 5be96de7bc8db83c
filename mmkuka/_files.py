"""Reading a small file named by the user as untrusted input (XML config, TOML files)."""

from __future__ import annotations

import os
import stat

from mmkuka._errors import ConfigError

__all__ = ["read_capped"]


def read_capped(path: str | os.PathLike[str], *, max_bytes: int, name: str, what: str) -> bytes:
    """Read a regular file of at most ``max_bytes`` bytes, never blocking on a FIFO.

    Args:
        path: the file.
        max_bytes: larger files are refused without being read further.
        name: how messages start (``"XML_Kuka_MSR.xml"``, ``"cell.toml"``).
        what: what the file is, for messages (``"wire profile"``, ``"cell file"``).

    Returns:
        The file's bytes.

    Raises:
        ConfigError: ``{name}: ...`` when the file cannot be opened or read, is not a
            regular file (a FIFO, a device, a directory), or is larger than ``max_bytes``.
    """
    # O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer forever.
    flags = os.O_RDONLY | getattr(os, "O_BINARY", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read {what}: {exc.strerror or exc}") from exc
    try:
        # fstat before wrapping the descriptor: open() itself refuses a directory, with
        # a less helpful message.
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError(f"{name}: {what} is not a regular file")
        if info.st_size > max_bytes:
            raise ConfigError(f"{name}: {what} is larger than {max_bytes} bytes")
        with open(fd, "rb", closefd=False) as stream:
            # One byte more than allowed tells "too big" from "exactly the limit" even
            # if the file grew after fstat, without reading the rest.
            data = stream.read(max_bytes + 1)
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read {what}: {exc.strerror or exc}") from exc
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise ConfigError(f"{name}: {what} is larger than {max_bytes} bytes")
    return data
