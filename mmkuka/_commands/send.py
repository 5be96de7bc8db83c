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

from mmkuka._client import check_seconds
from mmkuka._commands._common import add_server_options, announce, fail, plain, resolve_server
from mmkuka._errors import CommunicationError, ConfigError, InvalidArgument, MmkukaError
from mmkuka._trace import ClientTracer, client_tracer, decode_record, show_bytes, tee_observer
from mmkuka._transport import Channel, Transport
from mmkuka.protocol.codec import WireCodec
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


class _Session:
    """Sends lines one by one, per-command or on one persistent connection."""

    def __init__(self, transport: Transport, persistent: bool) -> None:
        self.transport = transport
        self.persistent = persistent
        self.channel: Channel | None = None

    def exchange(self, data: bytes, deadline: float) -> bytes:
        """Send ``data``; return the reply record.

        Raises:
            _ConnectFailed: no connection could be made.
            CommunicationError: sent, but no (complete) reply.
        """
        channel, self.channel = self.channel, None
        if channel is not None and not channel.is_reusable():
            channel.close()  # the server closed it, or sent something unasked
            channel = None
        if channel is None:
            try:
                channel = self.transport.open_channel(deadline)
            except CommunicationError as exc:
                raise _ConnectFailed(str(exc)) from exc
        kept = False
        try:
            channel.send(data, deadline)
            record = channel.receive(deadline)
            kept = self.persistent
            return record
        finally:
            if kept:
                self.channel = channel
            else:
                channel.close()

    def close(self) -> None:
        if self.channel is not None:
            self.channel.close()
            self.channel = None


class _ConnectFailed(Exception):
    pass


def _print_reply(codec: WireCodec, request: bytes, record: bytes) -> int:
    """Print the decoded meaning of ``record``; return the line's exit status."""
    routine: str | None = None
    head = request.split(b",", 1)[0]
    if head.isdigit():
        command = codec.profile.by_code.get(int(head))
        routine = command.routine if command is not None else None
    decoded, error, _ = decode_record(codec, "reply", record, routine)
    if decoded is None:
        print(f"  ! not decodable: {error}", flush=True)
        return EXIT_FAILED
    verdict = "OK" if decoded["ok"] else "ERROR"
    print(
        f"  = {decoded['routine']}  status {decoded['status']} {verdict}: {decoded['description']}",
        flush=True,
    )
    for name, value in decoded["outputs"].items():
        print(f"      {name} = {value}", flush=True)
    return EXIT_OK if decoded["ok"] else EXIT_ERROR_STATUS


def run(args: argparse.Namespace) -> int:
    """Run ``mmkuka send``; returns the exit status (see the epilog)."""
    try:
        profile: WireProfile = load_profile(args.profile)
        target = resolve_server(args)
        timeout = check_seconds(
            "--timeout",
            args.timeout if args.timeout is not None else target.config.receive_timeout_s,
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

    received = bytearray()

    def capture(event: str, conn_id: int, peer: str, data: bytes) -> None:
        if event == "rx":
            received.extend(data)

    tracer: ClientTracer | None = None
    try:
        if args.trace:
            tracer = client_tracer(args.trace, profile=profile, eos=server.eos,
                                   limit=server.buffsize_limit)  # fmt: skip
    except OSError as exc:
        return fail("send", f"cannot open trace {args.trace}: {exc}", EXIT_FAILED)
    announce("send", target)
    transport = Transport(
        server.ip, server.port, connect_timeout=min(server.connect_timeout_s, timeout),
        eos=server.eos, buffer_limit=server.buffsize_limit,
        observer=tee_observer(capture, tracer),
    )  # fmt: skip
    codec = WireCodec(profile)
    session = _Session(transport, args.persistent)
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
            received.clear()
            try:
                record = session.exchange(data, time.monotonic() + timeout)
            except _ConnectFailed as exc:
                print(f"  ! connection failed: {exc}; stopping", flush=True)
                worst = EXIT_FAILED
                break
            except MmkukaError as exc:
                if received:
                    print(f"< {show_bytes(bytes(received))}", flush=True)
                print(f"  ! no reply: {exc}", flush=True)
                worst = EXIT_FAILED
                continue
            print(f"< {show_bytes(bytes(received) or record)}", flush=True)
            worst = max(worst, _print_reply(codec, line, record))
    finally:
        session.close()
        if tracer is not None:
            tracer.finish()
    if count == 0 and worst == EXIT_OK:
        return fail("send", "no lines to send", EXIT_FAILED)
    return worst
