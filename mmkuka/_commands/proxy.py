"""``mmkuka proxy``: a transparent, recording relay between a robot and a server.

Point the robot (or any mmkuka script) at the proxy and the proxy at the server. Bytes
are forwarded unchanged, both ways; every record is written to the ``--log`` JSON Lines
trace, flushed before it is forwarded (a kill at any moment loses no forwarded record),
and printed as one readable line. A record the profile cannot decode is marked
``[UNDECODED: reason]``: that is where the real server differs from the assumed wire
profile. A connection silent both ways for ``--idle-timeout`` seconds is closed, and at
``--max-connections`` a new connection replaces the one silent longest.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import Any

from mmkuka._errors import ConfigError
from mmkuka._proxy import DEFAULT_IDLE_TIMEOUT_S, Proxy, is_loopback, parse_address
from mmkuka._trace import RECORD_DIRECTIONS, RecordSink, format_record

__all__ = ["listen_warning", "register", "run", "serve"]

_EPILOG = """\
terminal output, one line per record, and one per failure:
  12:00:00.123 #3 robot>server 802,1,1\\r\\n  MSR_Measure_Feature RobotID=1 Index_Num=1
  12:00:00.125 #3 server>robot 802,8101\\r\\n  MSR_Measure_Feature status 8101 OK (...)
  12:00:00.130 #4 server>robot 803,8102,1\\r  [UNDECODED: reason]
  12:00:01.000 #5 error 10.0.0.7:50123 [ERROR: cannot connect to target ...]
connection events (open, eof, close) are in the --log file; --events prints them too.

exit status: 0 after Ctrl-C / SIGTERM / --duration; 2 for a usage, address,
profile or log file error.

example (robot -> this PC port 4000 -> the Mech-Metrics IPC):
  mmkuka proxy --listen 0.0.0.0:4000 --to 192.168.174.1:4000 --log cell.jsonl
"""


def register(subparsers: Any) -> None:
    """Add the ``proxy`` sub-command to ``subparsers``."""
    parser = subparsers.add_parser(
        "proxy",
        help="relay a robot and a server, recording every record",
        description=(__doc__ or "").replace("``", ""),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--listen",
        default="127.0.0.1:4000",
        metavar="HOST:PORT",
        help="where the robot connects (default: %(default)s, this machine only); a bare "
        "PORT listens on 127.0.0.1; port 0 picks a free one",
    )
    parser.add_argument("--to", required=True, metavar="HOST:PORT", help="the real server")
    parser.add_argument("--log", metavar="FILE", help="append every record to this JSON Lines file")
    parser.add_argument("--profile", metavar="FILE", help="wire profile used to decode records")
    parser.add_argument(
        "--quiet", action="store_true", help="do not print records (the --log file still has all)"
    )
    parser.add_argument(
        "--max-connections", type=int, default=64, metavar="N",
        help="most connections relayed at once (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--connect-timeout", type=float, default=2.0, metavar="SECONDS",
        help="seconds to connect to the server (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--idle-timeout", type=float, default=DEFAULT_IDLE_TIMEOUT_S, metavar="SECONDS",
        help="close a connection silent both ways for this long (default: %(default)g)",
    )  # fmt: skip
    parser.add_argument(
        "--events", action="store_true",
        help="also print connection events (open, eof, close), not only records and failures",
    )  # fmt: skip
    parser.add_argument(
        "--duration", type=float, metavar="SECONDS",
        help="stop after this long (default: run until Ctrl-C or SIGTERM)",
    )  # fmt: skip
    parser.set_defaults(func=run)


def listen_warning(host: str) -> str | None:
    """The warning printed when the proxy listens beyond this machine, else ``None``."""
    if is_loopback(host):
        return None
    return (
        f"warning: listening on {host}, reachable from other machines; the relay has "
        "no authentication (use --listen 127.0.0.1:PORT unless a robot must connect)"
    )


def _printer(events: bool) -> RecordSink:
    """The terminal's record sink: records and failures; connection events if asked."""

    def show(record: dict[str, Any]) -> None:
        if events or record.get("dir") in RECORD_DIRECTIONS or record.get("dir") == "error":
            print(format_record(record), flush=True)

    return show


def serve(
    args: argparse.Namespace,
    *,
    ready: Callable[[Proxy], None] | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Run the proxy until ``stop`` is set, ``--duration`` passes, or a signal.

    Args:
        args: the parsed ``mmkuka proxy`` arguments.
        ready: called with the started :class:`~mmkuka._proxy.Proxy` (tests use it to
            learn the port when listening on port 0).
        stop: set it to stop the proxy (default: a private event).
    """
    try:
        listen = parse_address(args.listen)
        target = parse_address(args.to)
    except ValueError as exc:
        print(f"mmkuka proxy: {exc}", file=sys.stderr)
        return 2
    if target[1] == 0:
        print("mmkuka proxy: --to needs a real port, not 0", file=sys.stderr)
        return 2
    if args.max_connections < 1 or not args.connect_timeout > 0:
        print("mmkuka proxy: --max-connections and --connect-timeout must be > 0", file=sys.stderr)
        return 2
    idle = getattr(args, "idle_timeout", DEFAULT_IDLE_TIMEOUT_S)
    if not 0 < idle < math.inf:
        print(f"mmkuka proxy: --idle-timeout {idle:g} must be seconds > 0", file=sys.stderr)
        return 2
    warning = listen_warning(listen[0])
    if warning:
        print(warning, file=sys.stderr, flush=True)
    try:
        proxy = Proxy(
            listen, target, log=args.log, profile=args.profile,
            on_record=None if args.quiet else _printer(getattr(args, "events", False)),
            max_connections=args.max_connections, connect_timeout=args.connect_timeout,
            idle_timeout=idle,
        )  # fmt: skip
        proxy.start()
    except (ConfigError, ValueError) as exc:
        print(f"mmkuka proxy: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"mmkuka proxy: cannot listen on {args.listen} or open the log: {exc}",
              file=sys.stderr)  # fmt: skip
        return 2
    stop = stop if stop is not None else threading.Event()
    previous: Any = None
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:

        def on_signal(signum: int, frame: FrameType | None) -> None:
            stop.set()

        previous = signal.signal(signal.SIGTERM, on_signal)
    try:
        host, port = proxy.address or listen
        log_note = f", logging to {args.log}" if args.log else ""
        print(
            f"mmkuka proxy: listening on {host}:{port}, relaying to {target[0]}:{target[1]}"
            f"{log_note}; profile {proxy.tracer.profile.source}",
            flush=True,
        )
        if ready is not None:
            ready(proxy)
        # wait() in slices: a KeyboardInterrupt is only delivered between them.
        end = None if args.duration is None else time.monotonic() + args.duration
        while not stop.wait(0.2 if end is None else max(0.0, min(0.2, end - time.monotonic()))):
            if end is not None and time.monotonic() >= end:
                break
    except KeyboardInterrupt:
        pass
    finally:
        proxy.stop()
        if in_main:
            signal.signal(signal.SIGTERM, previous)
        print("mmkuka proxy: stopped", flush=True)
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``mmkuka proxy`` (see :func:`serve`); returns the exit status."""
    return serve(args)
