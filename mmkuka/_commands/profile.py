"""``mmkuka profile``: show the wire profile, check a trace against one, or learn one.

``show`` prints the profile as the TOML file a user edits (it loads back unchanged).
``check`` replays every request and reply record of a trace (client, proxy or emulator)
against a profile and lists each record that does not decode, with the reason, so an
edited profile can be confirmed against what a real server sent. ``learn`` writes a
profile from traces, every value commented with its evidence
(:mod:`mmkuka.protocol.learn`).
"""

from __future__ import annotations

import argparse
import collections
import sys
from collections.abc import Mapping
from typing import Any

import attrs

from mmkuka._errors import ConfigError, InvalidArgument
from mmkuka._trace import (
    RecordEnds,
    SettledRecord,
    TraceFormatError,
    TraceProblem,
    decode_record,
    iter_trace,
    name_terminator,
    scan_trace,
    show_bytes,
)
from mmkuka.protocol.codec import WireCodec
from mmkuka.protocol.learn import Learner, parse_map
from mmkuka.protocol.profile import WireProfile, load_profile

__all__ = ["Finding", "check_trace", "register", "run"]

_EPILOG = """\
check: what is checked per record
  request  decodes with the profile (code, field count, each field's rule), and ends
           with the profile's request_terminator
  reply    decodes with the profile, matched to the request before it on the same
           connection (it must echo that command), and ends with reply_terminator
  --ignore-terminators skips the terminator checks.

learn: what is learned (the rest is kept from --profile, default the built-in one)
  per command  request field count and kinds; success reply output count and kinds
               (an output no KRL routine reads is written as _int, _float or _text)
  terminators  request_terminator and reply_terminator, from the raw bytes
  noted only   statuses seen, error replies, NUL padding, unanswered requests
  A trace cannot tell which field is which output: CONFIRM marks it, and
  --map OUTPUT=POSITION (e.g. --map Judge=4) says it. Conflicting evidence, or a
  command never seen, keeps the base value and is said on stderr and in the file.

exit status:
  show   0, or 2 for a bad profile file
  check  0 every record decodes, 1 some record does not, 2 unreadable trace or profile
         (a trace line that is not a trace record, or over 1 MiB, is named as FILE:LINE)
  learn  0 the profile written fits every record; 1 written, but some evidence
         conflicts or does not fit, or some lines are not trace records (skipped);
         2 nothing written: unreadable trace, no request/reply records, bad --map,
         bad --profile, or the output cannot be written
"""


def register(subparsers: Any) -> None:
    """Add the ``profile`` sub-command (``show``, ``check``, ``learn``) to ``subparsers``."""
    parser = subparsers.add_parser(
        "profile",
        help="show the wire profile as TOML, check a trace against it, or learn it from traces",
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
    learn = actions.add_parser(
        "learn",
        help="write a wire profile learned from traces, with the evidence for each value",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    learn.add_argument(
        "traces", metavar="TRACE.jsonl", nargs="+", help="JSON Lines traces (any source)"
    )
    learn.add_argument(
        "-o", "--output", metavar="FILE", help="write the profile here (default: stdout)"
    )
    learn.add_argument(
        "--map",
        metavar="OUTPUT=POSITION",
        action="append",
        default=[],
        help="put a reply output at a position (1 = first field after the status); repeatable",
    )
    learn.add_argument(
        "--profile", metavar="FILE", help="base profile: what is not learned is kept from it"
    )
    learn.set_defaults(func=run)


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


class _Pending:
    """A checked record waiting for its terminator (see :class:`RecordEnds`)."""

    def __init__(self, line: int, record: Mapping[str, Any], raw: bytes, reasons: list[str]):
        self.line = line
        self.record = record
        self.raw = raw
        self.reasons = reasons


class _Checker:
    def __init__(self, profile: WireProfile, check_terminators: bool) -> None:
        self.profile = profile
        self.codec = WireCodec(profile)
        self.check_terminators = check_terminators
        # Per connection, the routines of requests not answered yet, oldest first.
        self.asked: dict[tuple[object, object], collections.deque[str | None]] = {}
        self.ends: RecordEnds[_Pending] = RecordEnds()
        self.findings: list[Finding] = []
        self.checked = 0

    def expected(self, direction: str) -> bytes:
        return (
            self.profile.request_terminator
            if direction == "request"
            else self.profile.reply_terminator
        )

    def settle(self, settled: list[SettledRecord[_Pending]]) -> None:
        for done in settled:
            pending, terminator = done.item, done.terminator
            direction = str(pending.record.get("dir"))
            expected = self.expected(direction)
            # A writer that kept no terminator in raw (raw == record) leaves nothing to check.
            if self.check_terminators and terminator and terminator != expected:
                name = f"{direction}_terminator"
                pending.reasons.append(
                    f"ends with {name_terminator(terminator)}, but the profile's {name} is "
                    f"{name_terminator(expected)}"
                )
            if pending.reasons:
                conn, reason = pending.record.get("conn"), "; ".join(pending.reasons)
                self.findings.append(Finding(pending.line, conn, direction, pending.raw, reason))

    def feed(self, line: int, record: Mapping[str, Any]) -> None:
        direction = record.get("dir")
        stream = (record.get("source"), record.get("conn"))
        if direction in ("open", "close"):
            self.settle(self.ends.end((*stream, "request"), (*stream, "reply")))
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
        pending = _Pending(line, record, raw or body, reasons)
        self.settle(self.ends.add((*stream, direction), raw or body, pending))

    def finish(self) -> list[Finding]:
        self.settle(self.ends.finish())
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


def _learn(args: argparse.Namespace, base: WireProfile) -> int:
    prog = "mmkuka profile learn"
    try:
        maps = [parse_map(text) for text in args.map]
    except InvalidArgument as exc:
        print(f"{prog}: --map: {exc}", file=sys.stderr)
        return 2
    learner = Learner(base)
    for path in args.traces:
        try:
            for line, item in scan_trace(path):
                if isinstance(item, TraceProblem):
                    learner.skip(item)
                else:
                    learner.feed(path, line, item)
        except OSError as exc:
            print(f"{prog}: cannot read {path}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    try:
        learned = learner.result(maps, source=args.output or "<stdout>")
    except InvalidArgument as exc:
        print(f"{prog}: --map: {exc}", file=sys.stderr)
        return 2
    if not learned.records:  # the notes would only say that nothing was seen
        for note in learned.notes:
            if note.kind == "skipped":
                print(f"{prog}: {note}", file=sys.stderr)
        print(f"{prog}: no request or reply records in {', '.join(args.traces)}", file=sys.stderr)
        return 2
    for note in learned.notes:
        if note.kind != "learned":
            print(f"{prog}: {note}", file=sys.stderr)
    if args.output:
        try:
            with open(args.output, "w", encoding="utf-8") as stream:
                stream.write(learned.text)
        except OSError as exc:
            print(f"{prog}: cannot write {args.output}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    else:
        sys.stdout.write(learned.text)
    tally = collections.Counter(note.kind for note in learned.notes)
    said = ", ".join(
        f"{tally[kind]} {kind}"
        for kind in ("confirm", "conflict", "misfit", "missing", "skipped")
        if tally[kind]
    )
    where = f"wrote {args.output}" if args.output else "written to stdout"
    verdict = "fits every record" if learned.fits else "does NOT fit every record"
    print(
        f"{prog}: {learned.records} record(s) from {len(args.traces)} trace(s); {where}; "
        f"the profile {verdict}" + (f" ({said})" if said else ""),
        file=sys.stderr,
    )
    return 0 if learned.fits else 1


def run(args: argparse.Namespace) -> int:
    """Run ``mmkuka profile show|check|learn``; returns the exit status (see the epilog)."""
    try:
        profile = load_profile(args.profile)
    except ConfigError as exc:
        print(f"mmkuka profile: {exc}", file=sys.stderr)
        return 2
    if args.profile_action == "learn":
        return _learn(args, profile)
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
