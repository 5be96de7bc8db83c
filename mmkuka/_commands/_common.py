"""What every ``mmkuka`` sub-command shares: where it connects, and how it reports.

**Where a command connects** (one rule for every command that talks to a server,
:func:`add_server_options` and :func:`resolve_server`):

* ``--host``/``--port`` given: they win.
* otherwise, with ``--xml FILE``: the XML's ``<IP>``/``<PORT>`` (a real cell's file
  names the Mech-Metrics IPC).
* otherwise: ``127.0.0.1`` and port :data:`DEFAULT_PORT` (the bundled
  ``XML_Kuka_MSR.xml``'s port), where ``mmkuka emulator`` listens by default. Without
  ``--xml`` a command never leaves this machine unless ``--host`` says so.

Everything else the XML holds (flags, timeouts, end-of-record strings, BUFFSIZE) comes
from ``--xml`` if given, else from the bundled file. A target that is not loopback is
announced on stderr before the first byte (:func:`announce`).

**Reporting**: a command prints each failure once, as ``mmkuka COMMAND: message`` on
stderr (:func:`fail`), and a module may set ``REPORTS_LOGGERS`` to the loggers whose
warnings it prints itself (the CLI then hides them unless ``-v``).
"""

from __future__ import annotations

import argparse
import re
import sys

import attrs

from mmkuka._config import DEFAULT_CONFIG_NAME, EkiConfig, bundled_config_path, load_config
from mmkuka._errors import ConfigError
from mmkuka._net import is_loopback

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "ServerTarget",
    "add_server_options",
    "announce",
    "fail",
    "plain",
    "resolve_server",
]

DEFAULT_HOST = "127.0.0.1"
"""Where a command connects (and ``mmkuka emulator`` listens) without ``--xml``/``--host``."""

DEFAULT_PORT = 4000
"""The ``<PORT>`` of the bundled ``XML_Kuka_MSR.xml`` (a test keeps the two equal)."""

EXIT_USAGE = 2
_MAX_PORT = 65534  # as the XML's <PORT> allows

_XML_HELP = (
    "EthernetKRL XML (a name such as XML_Kuka_MSR, or a path): the server's "
    "<IP>/<PORT>, timeouts and end-of-record strings (default: the bundled "
    f"{DEFAULT_CONFIG_NAME}.xml, pointed at {DEFAULT_HOST})"
)


def add_server_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--xml``, ``--host`` and ``--port``, with the shared rule in their help."""
    parser.add_argument("--xml", metavar="FILE", help=_XML_HELP)
    parser.add_argument(
        "--host",
        help=f"server address (default: the --xml file's <IP>, else {DEFAULT_HOST})",
    )
    parser.add_argument(
        "--port",
        type=int,
        help=f"server port (default: the --xml file's <PORT>, else {DEFAULT_PORT})",
    )


@attrs.frozen
class ServerTarget:
    """Where a command connects, and why there.

    Attributes:
        config: the XML's settings (from ``--xml``, else the bundled file), pointed at
            ``host``/``port``.
        xml_given: whether ``--xml`` named the file.
        host_from: where the host came from (``"--host"``, the XML's path, or
            ``"default"``).
        port_from: where the port came from, likewise.
    """

    config: EkiConfig
    xml_given: bool
    host_from: str
    port_from: str

    @property
    def host(self) -> str:
        """The server address."""
        return self.config.ip

    @property
    def port(self) -> int:
        """The server port."""
        return self.config.port

    @property
    def origin(self) -> str:
        """Why this address, e.g. ``from XML_Kuka_MSR.xml`` or ``host from --host, ...``."""
        if self.host_from == self.port_from:
            return f"from {self.host_from}"
        return f"host from {self.host_from}, port from {self.port_from}"


def resolve_server(args: argparse.Namespace) -> ServerTarget:
    """Apply the shared rule (see the module docstring) to ``--xml/--host/--port``.

    Raises:
        ConfigError: the XML cannot be found or used, or ``--host``/``--port`` are not
            a usable address (the message names the option and the rule).
    """
    if args.port is not None and not 1 <= args.port <= _MAX_PORT:
        raise ConfigError(f"--port {args.port}: must be a port number 1..{_MAX_PORT}")
    xml_given = args.xml is not None
    config = load_config(args.xml) if xml_given else load_config(bundled_config_path())
    from_xml = config.source if xml_given else "default"
    host = args.host if args.host is not None else (None if xml_given else DEFAULT_HOST)
    port = args.port if args.port is not None else (None if xml_given else DEFAULT_PORT)
    try:
        config = config.with_server(host, port)
    except ConfigError as exc:  # the port is checked above: it is the host
        reason = str(exc).split(": ", 1)[-1]
        raise ConfigError(f"--host: {reason}") from None
    return ServerTarget(
        config,
        xml_given,
        "--host" if args.host is not None else from_xml,
        "--port" if args.port is not None else from_xml,
    )


def announce(command: str, target: ServerTarget) -> None:
    """Say on stderr where ``command`` connects, unless it stays on this machine."""
    if not is_loopback(target.host):
        print(
            f"mmkuka {command}: connecting to {target.host}:{target.port} ({target.origin})",
            file=sys.stderr,
            flush=True,
        )


def fail(command: str, message: object, status: int = EXIT_USAGE) -> int:
    """Print ``mmkuka COMMAND: message`` on stderr once; return ``status`` (default 2)."""
    print(f"mmkuka {command}: {message}", file=sys.stderr, flush=True)
    return status


_LITERAL = re.compile(r"``(.+?)``")
_ROLE = re.compile(r":[a-z]+:`~?([^`]+?)`")


def plain(text: str) -> str:
    """Docstring text as a terminal shows it, without reST inline markup.

    Double-backquoted literals lose their quotes; a role such as ``:func:`a.b``` keeps
    the last part of its target (``b``).
    """
    text = _LITERAL.sub(r"\1", text)
    return _ROLE.sub(lambda m: m.group(1).rsplit(".", 1)[-1], text)
