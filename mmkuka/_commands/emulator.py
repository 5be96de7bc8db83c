"""``mmkuka emulator``: run the Mech-Metrics emulator until Ctrl-C (or SIGTERM).

Prints ``mmkuka emulator listening on HOST:PORT`` (flushed, so a script can read the
port when ``--port 0`` picks one), serves, and exits 0 after SIGINT or SIGTERM. Use
``mmkuka -v emulator`` to see every exchange logged on stderr.

Binds 127.0.0.1 unless ``--host`` names another address; then it prints a warning on
stderr before serving (the interface has no authentication). ``--history FILE`` keeps
the finished parts across restarts (see :mod:`mmkuka.emulator._history`). ``--loop``
picks the event loop (uvloop when installed, unless ``--loop asyncio``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType
from typing import Any

from mmkuka._errors import ConfigError
from mmkuka.emulator._server import EVENT_LOOPS, Emulator, is_loopback

__all__ = ["register", "run"]

DEFAULT_PORT = 4000
"""The port of the bundled ``XML_Kuka_MSR.xml``: a KRL script only needs the host changed."""


def register(subparsers: Any) -> None:
    """Add the ``emulator`` sub-command."""
    parser = subparsers.add_parser(
        "emulator",
        help="run the Mech-Metrics emulator (a server) until Ctrl-C",
        description="Serve the Mech-Metrics KUKA interface on TCP until interrupted. "
        "Binds to loopback unless --host says otherwise.",
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1; other addresses expose an "
        "unauthenticated server)",
    )
    parser.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help=f"port to listen on (default {DEFAULT_PORT}; 0 picks a free one)",
    )
    parser.add_argument(
        "--cell",
        metavar="FILE",
        help="cell file (TOML, see examples/cell.toml); default: built-in cell",
    )
    parser.add_argument("--profile", metavar="FILE", help="wire profile override (TOML)")
    parser.add_argument(
        "--log",
        metavar="FILE",
        help="append every request, reply and connection event as JSON Lines",
    )
    parser.add_argument(
        "--history",
        metavar="FILE",
        help="keep the history (finished parts) in this JSON Lines file across restarts: "
        "loaded at start, one fsynced line per closed task",
    )
    parser.add_argument(
        "--idle-timeout",
        type=float,
        default=30.0,
        metavar="SECONDS",
        help="close a connection that completes no request for this long (default 30)",
    )
    parser.add_argument(
        "--max-connections",
        type=int,
        default=1024,
        metavar="N",
        help="connections served at once (default 1024)",
    )
    parser.add_argument(
        "--loop",
        choices=EVENT_LOOPS,
        default="auto",
        help="event loop: auto (default: uvloop when installed, pip install 'mmkuka[fast]'), "
        "asyncio (the standard library's, even with uvloop installed) or uvloop",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; returns the exit status (0 clean, 2 bad setup)."""
    try:
        emulator = Emulator(
            args.cell,
            args.host,
            args.port,
            args.profile,
            args.log,
            idle_timeout=args.idle_timeout,
            max_connections=args.max_connections,
            history_file=args.history,
            loop=args.loop,
        )
    except (ConfigError, ValueError) as exc:
        print(f"mmkuka emulator: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    # Handlers first, so that a signal arriving right after the address is printed
    # already stops cleanly.
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():  # signals go to it only
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            emulator.start()
        except (OSError, ConfigError) as exc:
            print(
                f"mmkuka emulator: cannot start on {args.host}:{args.port}: {exc}", file=sys.stderr
            )
            return 2
        try:
            if not is_loopback(emulator.host):
                print(
                    f"mmkuka emulator: WARNING: {emulator.host} is not a loopback address; "
                    "anyone who can reach it can drive this unauthenticated server",
                    file=sys.stderr,
                    flush=True,
                )
            host = f"[{emulator.host}]" if ":" in emulator.host else emulator.host  # IPv6
            print(f"mmkuka emulator listening on {host}:{emulator.port}", flush=True)
            print(
                f"cell: {emulator.cell.source}; profile: {emulator.profile.source}; "
                f"event loop: {emulator.event_loop}; Ctrl-C to stop",
                flush=True,
            )
            # Wake up now and then: the signal handler runs in this thread between waits.
            while not stop.wait(0.25):
                pass
        finally:
            emulator.stop()
        print(
            f"mmkuka emulator stopped ({len(emulator.exchanges)} exchange(s), "
            f"{len(emulator.history)} part(s) in the history)",
            flush=True,
        )
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
