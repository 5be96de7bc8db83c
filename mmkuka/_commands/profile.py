"""``mmkuka profile``: show the active wire profile, or check a trace against one.

``show`` prints the profile as the TOML file a user edits (it loads back unchanged).
``check`` replays every request and reply record of a trace (client, proxy or emulator)
against a profile and lists each record that does not decode, with the reason, so an
edited profile can be confirmed against what a real server sent.
"""

from __future__ import annotations

import argparse
import collections
import sys
from collections.abc import Mapping
from typing import Any

import attrs

from mmkuka._errors import ConfigError
from mmkuka._trace import TraceFormatError, decode_record, iter_trace, show_bytes
from mmkuka.protocol.codec import WireCodec
from mmkuka.protocol.profile import WireProfile, load_profile

__all__ = ["Finding", "check_trace", "register", "run"]

_EPILOG = """\
check: what is checked per record
  request  decodes with the profile (code, field count, each field's rule), and ends
           with the profile's request_terminator
  reply    decodes with the profile, matched to the request before it on the same
           connection (it must echo that command), and ends with reply_terminator
  --ignore-terminators skips the terminator checks.

exit status:
  show   0, or 2 for a bad profile file
  check  0 every record decodes, 1 some record does not, 2 unreadable trace or profile
         (a trace line that is not a trace record, or over 1 MiB, is named as FILE:LINE)
"""


def register(subparsers: Any) -> None:
    """Add the ``profile`` sub-command (``show``, ``check``) to ``subparsers``."""
    parser = subparsers.add_parser(
        "profile",
        help="show the wire profile as TOML, or check a trace against a profile",
        description=(__doc__ or "").replace("``", ""),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = parser.add_subparsers(dest="profile_action", metavar="ACTION")
    show = actions.add_parser("show", help="print the active wire profile as TOML")
    show.add_argument("--profile", metavar="FILE", help="profile override (default: built in)")
    show.set_defaults(func=run)
    check = actions.add_parser(
        "check",
        help="list every record of a trace that the profile does not decode",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    check.add_argument("trace", metavar="TRACE.jsonl", help="a JSON Lines trace (any source)")
    check.add_argument("--profile", metavar="FILE", help="profile to check against")
    check.add_argument(
        "--ignore-terminators", action="store_true", help="do not check record terminators"
    )
    check.set_defaults(func=run)


@attrs.frozen
class Finding:
    """A trace record that does not match the profile.

    Attributes:
        line: line number in the trace file (from 1).
        conn: the record's connection id.
        direction: ``request`` or ``reply``.
        raw: the record's bytes as recorded.
        reason: why it does not decode (several reasons joined by ``"; "``).
    """

    line: int
    conn: object
    direction: str
    raw: bytes
    reason: str


_EOL = b"\r\n"


def _trailing(raw: bytes) -> bytes:
    return raw[len(raw.rstrip(_EOL)) :]


def _leading(raw: bytes) -> bytes:
    return raw[: len(raw) - len(raw.lstrip(_EOL))]


class _Pending:
    """A record whose terminator is judged once the next record of its stream is seen.

    A CR LF split across two segments, with CR alone an end string, leaves the LF at
    the start of the next record's ``raw``; the terminator is CR plus that LF.
    """

    def __init__(self, line: int, record: Mapping[str, Any], raw: bytes, reasons: list[str]):
        self.line = line
        self.record = record
        self.raw = raw
        self.reasons = reasons
        self.terminator = _trailing(raw)


def _show_terminator(data: bytes) -> str:
    names = {13: "CR", 10: "LF"}
    return " ".join(names.get(b, f"0x{b:02x}") for b in data) or "nothing"


class _Checker:
    def __init__(self, profile: WireProfile, check_terminators: bool) -> None:
        self.profile = profile
        self.codec = WireCodec(profile)
        self.check_terminators = check_terminators
        # Per connection, the routines of requests not answered yet, oldest first.
        self.asked: dict[tuple[object, object], collections.deque[str | None]] = {}
        self.pending: dict[tuple[object, object, str], _Pending] = {}
        self.findings: list[Finding] = []
        self.checked = 0

    def expected(self, direction: str) -> bytes:
        return (
            self.profile.request_terminator
            if direction == "request"
            else self.profile.reply_terminator
        )

    def settle(self, key: tuple[object, object, str], next_raw: bytes | None) -> None:
        pending = self.pending.pop(key, None)
        if pending is None:
            return
        terminator = pending.terminator
        if next_raw is not None and terminator.endswith(b"\r"):
            terminator += _leading(next_raw)[:1] if next_raw.startswith(b"\n") else b""
        direction = key[2]
        expected = self.expected(direction)
        # A writer that kept no terminator in raw (raw == record) leaves nothing to check.
        if self.check_terminators and terminator and terminator != expected:
            name = f"{direction}_terminator"
            pending.reasons.append(
                f"ends with {_show_terminator(terminator)}, but the profile's {name} is "
                f"{_show_terminator(expected)}"
            )
        if pending.reasons:
            conn, reason = pending.record.get("conn"), "; ".join(pending.reasons)
            self.findings.append(Finding(pending.line, conn, direction, pending.raw, reason))

    def feed(self, line: int, record: Mapping[str, Any]) -> None:
        direction = record.get("dir")
        stream = (record.get("source"), record.get("conn"))
        if direction in ("open", "close"):
            for d in ("request", "reply"):
                self.settle((*stream, d), None)
            self.asked.pop(stream, None)
            return
        if direction not in ("request", "reply"):
            return
        self.checked += 1
        raw = str(record.get("raw") or "").encode("latin-1", errors="replace")
        text = record.get("record")
        body = (
            str(text).encode("latin-1", errors="replace")
            if text is not None
            else raw.strip(b" \t\r\n\x00")
        )
        key = (*stream, direction)
        self.settle(key, raw)
        reasons: list[str] = []
        if record.get("partial"):
            # Cut off when recorded: the connection closed mid-record, or over BUFFSIZE.
            reasons.append(f"no record end: {record.get('error') or 'partial record'}")
        else:
            asked = self.asked.setdefault(stream, collections.deque(maxlen=1024))
            if direction == "request":
                decoded, error, routine = decode_record(self.codec, "request", body)
                asked.append(routine)
            else:
                routine = asked.popleft() if asked else None
                decoded, error, _ = decode_record(self.codec, "reply", body, routine)
            if decoded is None:
                reasons.append(error or "does not decode")
        self.pending[key] = _Pending(line, record, raw or body, reasons)

    def finish(self) -> list[Finding]:
        for key in list(self.pending):
            self.settle(key, None)
        return sorted(self.findings, key=lambda f: f.line)


def check_trace(
    path: str, profile: WireProfile, *, check_terminators: bool = True
) -> tuple[int, list[Finding]]:
    """Replay a trace against ``profile``.

    Returns:
        ``(records checked, findings)``: how many request/reply records were checked,
        and each one that does not match, in file order.

    Raises:
        TraceFormatError: a line of the trace is not a trace record.
        OSError: the trace cannot be read.
    """
    checker = _Checker(profile, check_terminators)
    for line, record in iter_trace(path):
        checker.feed(line, record)
    return checker.checked, checker.finish()


def run(args: argparse.Namespace) -> int:
    """Run ``mmkuka profile show|check``; returns the exit status (see the epilog)."""
    try:
        profile = load_profile(args.profile)
    except ConfigError as exc:
        print(f"mmkuka profile: {exc}", file=sys.stderr)
        return 2
    if args.profile_action == "show":
        sys.stdout.write(profile.to_toml())
        return 0
    try:
        checked, findings = check_trace(
            args.trace, profile, check_terminators=not args.ignore_terminators
        )
    except (TraceFormatError, OSError) as exc:
        print(f"mmkuka profile check: {exc}", file=sys.stderr)
        return 2
    for finding in findings:
        print(
            f"{args.trace}:{finding.line}: #{finding.conn} {finding.direction} "
            f"{show_bytes(finding.raw)}: {finding.reason}"
        )
    where = f"profile {profile.source}"
    if not checked:
        print(f"warning: {args.trace} holds no request or reply records", file=sys.stderr)
    if findings:
        print(f"{len(findings)} of {checked} record(s) do not decode under {where}")
        return 1
    print(f"all {checked} record(s) decode under {where}")
    return 0
