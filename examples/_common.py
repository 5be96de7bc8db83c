"""The plumbing the teaching examples share; not an example itself, and not runnable.

Every script in examples/ needs the same few things around its KRL sequence: the
``--host``/``--port``/``-v`` options, "an in-process emulator unless a server was
named", and a printer that shows what one KRL call put on the wire. They live here
once, so that each example's file holds what it exists to teach: the KRL calls, in
order, with their comments. Nothing here calls a KRL routine.

Each example imports this module as ``from _common import ...``: running
``python examples/NAME.py`` puts examples/ first on ``sys.path`` whatever the current
directory is.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
from typing import TYPE_CHECKING, NamedTuple

from mmkuka import FailedCount, KrlSession, describe

if TYPE_CHECKING:  # for the annotations only: see server_from_args for the import
    from mmkuka.emulator import Emulator

#: The cell the examples are written against (parts, features, projects, judgements):
#: the bundled cell ``teaching`` (mmkuka/emulator/cells/teaching.toml). A running
#: server reproduces it with ``mmkuka emulator --cell teaching``.
TEACHING_CELL = "teaching"


def example_parser(doc: str | None) -> argparse.ArgumentParser:
    """An argument parser with the options every example takes.

    Args:
        doc: The example's module docstring; its first paragraph becomes the
            ``--help`` description. ``None`` (docstrings stripped by ``python -OO``)
            gives no description rather than an error.

    Returns:
        A parser with ``--host``, ``--port`` and ``-v``/``--verbose``; the example
        adds its own options to it, then calls :func:`parse_args`.
    """
    description = doc.split("\n\n")[0] if doc else None
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--host", help="connect to this server instead of an in-process emulator")
    parser.add_argument("--port", type=int, help="the server's port (default 4000)")
    parser.add_argument("-v", "--verbose", action="store_true", help="show mmkuka's log")
    return parser


def parse_args(
    parser: argparse.ArgumentParser,
    argv: list[str] | None,
    *,
    log_format: str = logging.BASIC_FORMAT,
) -> argparse.Namespace:
    """Parse the command line; with ``-v``, show mmkuka's log on stderr.

    Args:
        parser: Usually from :func:`example_parser`, with the example's own options.
        argv: The arguments (``None``: ``sys.argv[1:]``), as ``main(argv)`` got them.
        log_format: The log line format; multi_robot.py adds the thread name, since
            its robots log at the same time.

    Returns:
        The parsed options.
    """
    args = parser.parse_args(argv)
    if args.verbose:  # mmkuka logs every exchange at INFO (the library never prints)
        logging.basicConfig(level=logging.INFO, format=log_format)
    return args


class Server(NamedTuple):
    """The server an example talks to; unpacks as ``host, port, emulator``."""

    host: str
    port: int
    #: The in-process emulator, or ``None`` for a server named by --host/--port.
    #: Examples look into it (history, faults) only when it is there.
    emulator: Emulator | None


def server_from_args(
    stack: contextlib.ExitStack,
    args: argparse.Namespace,
    *,
    cell: str | None = TEACHING_CELL,
    announce: bool = True,
) -> Server:
    """Start an in-process emulator unless ``--host`` or ``--port`` names a server.

    The emulator binds 127.0.0.1 on a free port, so that examples run side by side
    (and under the tests) without a port clash, and nothing listens beyond loopback.
    ``stack`` stops it when the example's ``with`` block ends, also on a HALT
    (SystemExit) or an error.

    Args:
        stack: The example's exit stack; the emulator is entered into it.
        args: Options from :func:`parse_args`: ``host`` and ``port`` (either may be
            ``None``; a missing one is 127.0.0.1, or 4000, the XML file's port).
        cell: The emulator's cell (a bundled cell name or a path); ``None`` for the
            emulator's built-in one.
        announce: Print which server it is: ``in-process emulator on H:P (cell C)``
            or ``server H:P``. calibration.py says so in its own first line instead.

    Returns:
        Where to connect, and the emulator if this process runs it.
    """
    if args.host is not None or args.port is not None:
        server = Server(args.host or "127.0.0.1", args.port or 4000, None)
        if announce:
            print(f"server {server.host}:{server.port}")
        return server
    # Imported only here so that --host/--port work without the emulator's own
    # dependencies installed: a real robot cell needs the client side alone.
    from mmkuka.emulator import Emulator

    emulator = stack.enter_context(Emulator(cell=cell))
    if announce:
        which = f"cell {cell}" if cell is not None else "built-in cell"
        print(f"in-process emulator on {emulator.host}:{emulator.port} ({which})")
    return Server(emulator.host, emulator.port, emulator)


def show(session: KrlSession, MSR_Status: int, **outs: object) -> None:
    """Print the last call's request and reply lines, then its OUT values.

    ``last_exchange`` holds the request bytes as sent (with CR LF) and the reply
    record as the robot reads it (its end-of-record already removed). The routine
    name takes 20 columns, so OUT values start in column 23, under the reply; the
    examples indent their own notes on a call by 23 to line up with them.

    Args:
        session: The session the call went through (its client keeps the exchange).
        MSR_Status: The status the call returned.
        **outs: The call's other OUT values, by their KRL names, in KRL order; a
            :class:`~mmkuka.FailedCount` prints as the 1-based ``[1..3]`` array.
    """
    exchange = session.client.last_exchange
    assert exchange is not None  # only called after a routine that made an exchange
    reply = "(no reply)" if exchange.reply is None else repr(exchange.reply.decode("latin-1"))
    print(f"{exchange.routine:<20} -> {exchange.request.decode('latin-1')!r}")
    print(f"{'':<20} <- {reply}")
    text = "".join(
        f"{name}[1..3] = {list(v)}, " if isinstance(v, FailedCount) else f"{name} = {v}, "
        for name, v in outs.items()
    )
    print(f"{'':<23}{text}MSR_Status = {MSR_Status} ({describe(MSR_Status)})")
    reason = failure_reason(session, MSR_Status)
    if reason is not None:
        print(f"{'':<23}{reason}")


def failure_reason(session: KrlSession, MSR_Status: int) -> str | None:
    """Why a routine gave -99, as the robot cannot see it; ``None`` for any other status.

    -99 says only "the exchange failed"; the session keeps the reason in
    ``last_error`` (a :class:`~mmkuka.CommunicationError`: refused, timed out, closed,
    a protocol error ...). Every example prints it beside the -99.

    Args:
        session: The session the call went through.
        MSR_Status: The status the call returned.
    """
    if MSR_Status != -99 or session.last_error is None:
        return None
    error = session.last_error
    return f"last_error = {type(error).__name__}: {error}"


def halt_unless(MSR_Status: int, success: int) -> None:
    """What the KRL program does after each call: stop unless it got the success code.

    (In KRL: ``IF MSR_Status<>8101 THEN ... HALT``.)

    Args:
        MSR_Status: The status the call returned.
        success: The call's success code (8100..8105; 8004 where "not found" is the
            point of the call).

    Raises:
        SystemExit: ``MSR_Status`` is not ``success``. The script ends with exit
            status 1 and the message on stderr; the ``with`` blocks still close the
            session and the emulator.
    """
    if MSR_Status != success:
        raise SystemExit(
            f"HALT: MSR_Status = {MSR_Status} ({describe(MSR_Status)}), expected {success}"
        )
