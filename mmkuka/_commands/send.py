"""``mmkuka send``: send raw command lines to a server and show what each reply means.

The point is to probe a real server, so lines go out exactly as given (only a line
with CR, LF or NUL inside is refused: it would be two lines, or garbage, on the wire),
followed by the request terminator. Each reply is printed raw and then decoded with
the wire profile: routine, status and its description, outputs by name. A reply the
profile cannot decode is printed raw and flagged, never a crash. The server is found
by the rule every command shares: 127.0.0.1:4000 (an emulator on this machine) unless
``--xml`` or ``--host``/``--port`` name another; a server off this machine is announced
on stderr before the first line is sent.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any

from mmkuka._checks import check_seconds
from mmkuka._commands._common import add_server_options, announce, fail, plain, resolve_server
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
from mmkuka.protocol.codec import Reply, WireCodec
from mmkuka.protocol.profile import WireProfile, load_profile

__all__ = ["EXIT_ERROR_STATUS", "EXIT_FAILED", "EXIT_OK", "register", "run"]

EXIT_OK = 0
EXIT_ERROR_STATUS = 1
EXIT_FAILED = 2

TERMINATORS = {"crlf": b"\r\n", "cr": b"\r", "lf": b"\n"}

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
  mmkuka send 800,1,1 803,1                        # mmkuka emulator on this machine
  mmkuka send --host 127.0.0.1 --port 7000 800,1,1
  mmkuka send --xml XML_Kuka_MSR --persistent - < lines.txt   # the XML's server
"""


def register(subparsers: Any) -> None:
    """Add the ``send`` sub-command to ``subparsers``."""
    parser = subparsers.add_parser(
        "send",
        help="send raw command lines to a server and decode each reply",
        description=plain(__doc__ or ""),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("lines", nargs="+", metavar="LINE", help="request lines, or - for stdin")
    add_server_options(parser)
    parser.add_argument(
        "--persistent", action="store_true", help="send every line on one connection"
    )
    parser.add_argument(
        "--timeout",
        type=float,
        metavar="SECONDS",
        help="deadline per line for connect + reply (default: the XML's Receive timeout; "
        "5 in the bundled XML)",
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
        target = resolve_server(args)
        # The XML's Receive timeout was checked when the file was loaded (a message
        # about it names the file); only a --timeout actually given is checked here.
        timeout = (
            check_seconds("--timeout", args.timeout)
            if args.timeout is not None
            else target.config.receive_timeout_s
        )
    except (ConfigError, InvalidArgument, OSError) as exc:
        return fail("send", exc, EXIT_FAILED)
    server = target.config
    terminator = TERMINATORS[args.terminator] if args.terminator else profile.request_terminator

    lines: Iterable[bytes]
    if args.lines == ["-"]:
        lines = _stdin_lines(sys.stdin.buffer)
    elif "-" in args.lines:
        return fail("send", "'-' (standard input) must be the only LINE", EXIT_FAILED)
    else:
        lines = [os.fsencode(text) for text in args.lines]
        # Refuse the whole batch before anything is sent: no half-run batches.
        for number, line in enumerate(lines, 1):
            why = refusal(line)
            if why is not None:
                return fail("send", f"line {number} {line!r} refused: {why}", EXIT_FAILED)

    tracer: ClientTracer | None = None
    try:
        if args.trace:
            tracer = client_tracer(args.trace, profile=profile)
    except OSError as exc:
        return fail("send", f"cannot open trace {args.trace}: {exc}", EXIT_FAILED)
    announce("send", target)
    codec = WireCodec(profile)
    transport = Transport(
        server.ip, server.port, profile=codec,
        connect_timeout=min(server.connect_timeout_s, timeout), eos=server.eos,
        buffer_limit=server.buffsize_limit, persistent=args.persistent, listener=tracer,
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
        return fail("send", "no lines to send", EXIT_FAILED)
    return worst
