"""``mmkuka emulator``: run the Mech-Metrics emulator until Ctrl-C (or SIGTERM).

Prints ``mmkuka emulator listening on HOST:PORT`` (flushed, so a script can read the
port when ``--port 0`` picks one), serves, and exits 0 after SIGINT or SIGTERM. Use
``mmkuka emulator -v`` to see every exchange logged on stderr.

Listens on 127.0.0.1:4000 by default: where the other commands (``send``,
``calibrate``) connect when no ``--xml``/``--host`` names a server, and the port of the
bundled ``XML_Kuka_MSR.xml``. Another ``--host`` exposes the server (it has no
authentication): the emulator then warns on stderr before serving. ``--history FILE``
keeps the finished parts across restarts. ``--replay TRACE`` answers the requests
recorded in a trace with the recorded reply bytes and everything else with the state
machine, and prints at the end which requests were replayed, which fell back and
which recorded ones never came.

``--web [HOST:]PORT`` also serves the web view (the page and its JSON control API;
needs ``pip install "mmkuka[web]"``) and prints ``web view: URL``; beyond loopback the
URL carries the control token.

``--loop`` picks the event loop (uvloop when installed, unless ``--loop asyncio``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType
from typing import Any

from mmkuka._commands._common import DEFAULT_HOST, DEFAULT_PORT, fail, plain
from mmkuka._errors import ConfigError, MissingDependency
from mmkuka._net import is_loopback
from mmkuka.emulator._cell import bundled_cell_names
from mmkuka.emulator._server import EVENT_LOOPS, Emulator

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    """Add the ``emulator`` sub-command."""
    parser = subparsers.add_parser(
        "emulator",
        help="run the Mech-Metrics emulator (a server) until Ctrl-C",
        description=plain((__doc__ or "").split("\n\n", 1)[-1]),
    )
    parser.add_argument(
        "--host",
        default=DEFAULT_HOST,
        help=f"address to bind (default {DEFAULT_HOST}; other addresses expose an "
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
        metavar="NAME|FILE",
        help=f"a bundled cell ({', '.join(bundled_cell_names())}; 'example' documents "
        "every key) or a TOML cell file (default: built-in)",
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
        "--replay",
        metavar="TRACE",
        action="append",
        help="answer requests recorded in this trace (proxy, client or emulator) with the "
        "recorded reply bytes, the rest with the state machine; repeatable",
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
        "--strict",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="refuse calls that break the vendor's calling rules: 803 with no feature "
        "measured answers 8005, 805 while that part is being measured 8002 (default: "
        "the cell's 'strict', else off)",
    )
    parser.add_argument(
        "--web",
        metavar="[HOST:]PORT",
        help="also serve the web view (live page and JSON control API) on this address "
        '(loopback unless HOST says otherwise; needs pip install "mmkuka[web]")',
    )
    parser.add_argument(
        "--web-token",
        metavar="TOKEN",
        help="the token the web view's control requests must carry (default: none on "
        "loopback, a random one printed at start beyond it)",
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
            replay=args.replay,
            strict=getattr(args, "strict", None),
            web=args.web,
            web_token=args.web_token,
            loop=args.loop,
        )
    except (ConfigError, ValueError, MissingDependency) as exc:
        return fail("emulator", exc)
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
            return fail("emulator", f"cannot start on {args.host}:{args.port}: {exc}")
        try:
            # A non-loopback address was warned about by the emulator itself (logged).
            host = f"[{emulator.host}]" if ":" in emulator.host else emulator.host  # IPv6
            print(f"mmkuka emulator listening on {host}:{emulator.port}", flush=True)
            if emulator.web is not None:
                _print_web(emulator)
            mode = "; strict mode" if emulator.strict else ""
            print(
                f"cell: {emulator.cell.source}; profile: {emulator.profile.source}{mode}; "
                f"event loop: {emulator.event_loop}; Ctrl-C to stop",
                flush=True,
            )
            if emulator.replay is not None:
                book = emulator.replay
                print(f"replaying {len(book.answers)} recorded answer(s) from {book.source}")
                for note in book.notes:
                    print(f"replay: {note}", file=sys.stderr)
                sys.stdout.flush()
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
        if emulator.replay is not None:
            print("\n".join(emulator.replay.report().lines()), flush=True)
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _print_web(emulator: Emulator) -> None:
    web = emulator.web
    assert web is not None
    if web.token is None:
        print(f"web view: {web.url}", flush=True)
        return
    if not is_loopback(web.host):
        print(
            f"mmkuka emulator: WARNING: the web view listens on {web.host}, not loopback: "
            "anyone who can reach it can watch; control needs the token below",
            file=sys.stderr,
            flush=True,
        )
    print(f"web view: {web.url}?token={web.token}", flush=True)
    print(f"web control token: {web.token} (header X-Mmkuka-Token)", flush=True)
