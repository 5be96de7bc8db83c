"""``mmkuka send``: send raw command lines to a server and show what each reply means.

The point is to probe a real server, so lines go out exactly as given (only a line
with CR, LF or NUL inside is refused: it would be two lines, or garbage, on the wire),
followed by the request terminator. Each reply is printed raw and then decoded with
the wire profile: routine, status and its description, outputs by name. A reply the
profile cannot decode is printed raw and flagged, never a crash.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any

import attrs

from mmkuka._checks import check_seconds
from mmkuka._config import EkiConfig, load_config
from mmkuka._errors import (
    ConfigError,
    ConnectError,
    InvalidArgument,
    MmkukaError,
    RemoteProtocolError,
)
from mmkuka._status import describe
from mmkuka._trace import ClientTracer, client_tracer, decode_record, show_bytes
from mmkuka._transport import Transport
from mmkuka.protocol._framing import DEFAULT_EOS
from mmkuka.protocol.codec import Reply, WireCodec
from mmkuka.protocol.profile import WireProfile, load_profile

__all__ = ["EXIT_ERROR_STATUS", "EXIT_FAILED", "EXIT_OK", "register", "run"]

EXIT_OK = 0
EXIT_ERROR_STATUS = 1
EXIT_FAILED = 2

TERMINATORS = {"crlf": b"\r\n", "cr": b"\r", "lf": b"\n"}
DEFAULT_TIMEOUT_S = 5.0
DEFAULT_CONNECT_TIMEOUT_S = 2.0

_EPILOG = """\
lines:
  LINE...  each argument is one request line, e.g. 802,1,1 (no terminator)
  -        read the lines from standard input, one per line (blank lines skipped)

output, per line:
  > the request as sent     < the reply as received (CR, LF, NUL... escaped)
  = routine, status OK/ERROR with its description, outputs by name
  ! not decodable: REASON   the reply does not match the wire profile
  ! no reply: REASON        nothing complete arrived before --timeout

exit status:
  0  every line got a reply with a success status
  1  some reply had an error status (and nothing worse happened)
  2  some reply was missing or not decodable, the connection failed, or a usage,
     configuration or line error

examples:
  mmkuka send --host 127.0.0.1 --port 7000 800,1,1 803,1
  mmkuka send --xml XML_Kuka_MSR.xml --persistent - < lines.txt
"""


def register(subparsers: Any) -> None:
    """Add the ``send`` sub-command to ``subparsers``."""
    parser = subparsers.add_parser(
        "send",
        help="send raw command lines to a server and decode each reply",
        description=(__doc__ or "").replace("``", ""),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("lines", nargs="+", metavar="LINE", help="request lines, or - for stdin")
    parser.add_argument(
        "--xml", metavar="FILE", help="EthernetKRL XML: server <IP>/<PORT>, timeouts and EOS"
    )
    parser.add_argument("--host", help="server address (overrides the XML; default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="server port (overrides the XML)")
    parser.add_argument(
        "--persistent", action="store_true", help="send every line on one connection"
    )
    parser.add_argument(
        "--timeout",
        type=float,
        metavar="SECONDS",
        help="deadline per line for connect + reply (default: the XML's Receive timeout, "
        f"else {DEFAULT_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--terminator",
        choices=sorted(TERMINATORS),
        help="request terminator (default: the profile's request_terminator)",
    )
    parser.add_argument("--profile", metavar="FILE", help="wire profile TOML (default: built in)")
    parser.add_argument(
        "--trace", metavar="FILE", help="also append the exchange to this JSON Lines trace"
    )
    parser.set_defaults(func=run)


@attrs.frozen
class _Server:
    host: str
    port: int
    eos: tuple[bytes, ...]
    buffer_limit: int
    connect_timeout_s: float
    receive_timeout_s: float | None


def _server(args: argparse.Namespace) -> _Server:
    """Where to send, from ``--xml`` and/or ``--host``/``--port``.

    Raises:
        ConfigError: the XML is unusable, or no server was named.
    """
    if args.xml is not None:
        config: EkiConfig = load_config(args.xml)
        if args.host is not None or args.port is not None:
            config = config.with_server(args.host, args.port)
        return _Server(
            config.ip, config.port, tuple(config.eos), config.buffsize_limit,
            config.connect_timeout_s, config.receive_timeout_s,
        )  # fmt: skip
    if args.port is None:
        raise ConfigError("name the server: --xml FILE, or --port PORT (and --host HOST)")
    if not 0 < args.port <= 65535:
        raise ConfigError(f"--port {args.port} must be 1..65535")
    host = args.host or "127.0.0.1"
    return _Server(host, args.port, DEFAULT_EOS, 65534, DEFAULT_CONNECT_TIMEOUT_S, None)


def refusal(line: bytes) -> str | None:
    """Why ``line`` cannot be sent as one request line, or ``None`` if it can."""
    if not line:
        return "the line is empty"
    for byte, name in ((b"\r", "CR"), (b"\n", "LF"), (b"\x00", "NUL")):
        at = line.find(byte)
        if at != -1:
            return f"the line holds {name} at offset {at} (it would not be one line)"
    return None


def _stdin_lines(stream: Iterable[bytes]) -> Iterator[bytes]:
    for raw in stream:
        # The line's own ending is not part of it (a CR LF file from Windows included).
        line = raw[:-1] if raw.endswith(b"\n") else raw
        line = line[:-1] if line.endswith(b"\r") else line
        if line.strip():
            yield line


def _routine_of(codec: WireCodec, line: bytes) -> str | None:
    """The routine whose code ``line`` starts with (its reply is decoded as that)."""
    head = line.split(b",", 1)[0]
    command = codec.profile.by_code.get(int(head)) if head.isdigit() and len(head) < 9 else None
    return command.routine if command is not None else None


def _print_reply(reply: Reply) -> int:
    """Print the decoded meaning of ``reply``; return the line's exit status."""
    verdict = "OK" if reply.ok else "ERROR"
    print(f"  = {reply.routine}  status {reply.status} {verdict}: {describe(reply.status)}",
          flush=True)  # fmt: skip
    if reply.ok:
        for name, value in reply.outputs.items():
            print(f"      {name} = {value}", flush=True)
    return EXIT_OK if reply.ok else EXIT_ERROR_STATUS


def run(args: argparse.Namespace) -> int:
    """Run ``mmkuka send``; returns the exit status (see the epilog)."""
    try:
        profile: WireProfile = load_profile(args.profile)
        server = _server(args)
    except (ConfigError, OSError) as exc:
        print(f"mmkuka send: {exc}", file=sys.stderr)
        return EXIT_FAILED
    # Only --timeout is checked here: the XML's Receive timeout was checked when the
    # file was loaded, and a message about it must name the file, not --timeout.
    timeout = DEFAULT_TIMEOUT_S if server.receive_timeout_s is None else server.receive_timeout_s
    if args.timeout is not None:
        try:
            timeout = check_seconds("--timeout", args.timeout)
        except InvalidArgument as exc:
            print(f"mmkuka send: {exc}", file=sys.stderr)
            return EXIT_FAILED
    terminator = TERMINATORS[args.terminator] if args.terminator else profile.request_terminator

    lines: Iterable[bytes]
    if args.lines == ["-"]:
        lines = _stdin_lines(sys.stdin.buffer)
    elif "-" in args.lines:
        print("mmkuka send: '-' (standard input) must be the only LINE", file=sys.stderr)
        return EXIT_FAILED
    else:
        lines = [os.fsencode(text) for text in args.lines]
        # Refuse the whole batch before anything is sent: no half-run batches.
        for number, line in enumerate(lines, 1):
            why = refusal(line)
            if why is not None:
                print(f"mmkuka send: line {number} {line!r} refused: {why}", file=sys.stderr)
                return EXIT_FAILED

    tracer: ClientTracer | None = None
    try:
        if args.trace:
            tracer = client_tracer(args.trace, profile=profile)
    except OSError as exc:
        print(f"mmkuka send: cannot open trace {args.trace}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    codec = WireCodec(profile)
    transport = Transport(
        server.host, server.port, profile=codec,
        connect_timeout=min(server.connect_timeout_s, timeout), eos=server.eos,
        buffer_limit=server.buffer_limit, persistent=args.persistent, listener=tracer,
    )  # fmt: skip
    worst, count = EXIT_OK, 0
    try:
        for line in lines:
            why = refusal(line)
            if why is not None:  # from standard input: report it and go on
                print(f"! refused {line!r}: {why}", flush=True)
                worst = EXIT_FAILED
                continue
            count += 1
            data = line + terminator
            print(f"> {show_bytes(data)}", flush=True)
            decoded_request, request_error, _ = decode_record(codec, "request", line)
            if decoded_request is None:
                print(f"  (note: the profile would not accept this request: {request_error})")
            routine = _routine_of(codec, line)
            try:
                deadline = time.monotonic() + timeout
                with transport.link(deadline) as link:
                    reply = link.exchange_line(data, routine, deadline)
            except ConnectError as exc:
                print(f"  ! connection failed: {exc}; stopping", flush=True)
                worst = EXIT_FAILED
                break
            except RemoteProtocolError as exc:
                if exc.raw and not exc.partial:
                    print(f"< {show_bytes(exc.raw)}", flush=True)
                    print(f"  ! not decodable: {exc}", flush=True)
                else:
                    if exc.raw:
                        print(f"< {show_bytes(exc.raw)}", flush=True)
                    print(f"  ! no reply: {exc}", flush=True)
                worst = EXIT_FAILED
                continue
            except MmkukaError as exc:
                held = getattr(exc, "raw", b"")
                if held:
                    print(f"< {show_bytes(held)}", flush=True)
                print(f"  ! no reply: {exc}", flush=True)
                worst = EXIT_FAILED
                continue
            print(f"< {show_bytes(reply.raw)}", flush=True)
            worst = max(worst, _print_reply(reply))
    finally:
        transport.close()
        if tracer is not None:
            tracer.finish()
    if count == 0 and worst == EXIT_OK:
        print("mmkuka send: no lines to send", file=sys.stderr)
        return EXIT_FAILED
    return worst
