"""Learn a wire profile from captured traces (sans-IO: trace records in, a profile out).

A :class:`Learner` is fed the records of one or more traces (the JSON Lines format of
:mod:`mmkuka._trace`, written by ``mmkuka proxy --log``, ``trace=`` or the emulator's
``log=``) and tallies what they show, from the wire text itself (``record`` and
``raw``), never from ``decoded`` (which only says what the profile of the writer made
of it):

* per command, how many request fields there are and which kind each is (``int``,
  ``float``, ``text``), and whether every value fits the profile's rule for it;
* per command and status, how many output fields a reply carries and their kinds;
* which bytes end the records in each direction (CR, LF, CR LF; NUL padding);
* which status codes were seen.

:meth:`Learner.result` turns the tally into a :class:`LearnedProfile`: a
:class:`~mmkuka.protocol.profile.WireProfile` and the TOML text of it, every value
with a comment giving its evidence (how many records, one example line). The rules:

* one consistent answer: it is written, with its evidence;
* conflicting evidence (two reply lengths for one status) or evidence the base
  profile cannot read (a request with a field too many): the base profile's value is
  kept and the problem is said (``CONFLICT`` / ``DOES NOT FIT``);
* no evidence (a command never seen): the base value is kept (``NOT SEEN``);
* what a trace cannot tell (which field is ``Judge`` and which ``Failed_Count1``):
  kept in the base profile's order and marked ``CONFIRM:``; :class:`OutputMap`
  (``--map Judge=4``) says it instead. A value that breaks an output's rule at its
  position (a 3 where ``Judge`` must be 0 or 1) makes that layout not fit, and the
  note names a layout that fits, if one does.

Memory is bounded whatever the trace's size: counts, one example and the first and
last line per distinct layout (at most :data:`MAX_LAYOUTS` of them per command and
status), per-field tallies for the first :data:`MAX_FIELDS` fields, and the open
connections' state (:data:`MAX_STREAMS`).
"""

from __future__ import annotations

import collections
import json
import textwrap
from collections.abc import Hashable, Iterable, Mapping, Sequence
from typing import Any

import attrs

from mmkuka._errors import FieldError, InvalidArgument
from mmkuka._status import describe
from mmkuka._trace import RecordEnds, SettledRecord, TraceProblem, name_terminator, show_bytes
from mmkuka.protocol._fields import KRL_INT, REAL, Field
from mmkuka.protocol.profile import (
    COMMANDS,
    DEFAULT_PROFILE,
    UNNAMED_FIELDS,
    CommandProfile,
    WireProfile,
    profile_from_mapping,
)

__all__ = [
    "MAX_FIELDS",
    "MAX_LAYOUTS",
    "MAX_STREAMS",
    "LearnedProfile",
    "Learner",
    "Note",
    "OutputMap",
    "field_kind",
    "field_value",
    "learn_profile",
    "parse_map",
]

MAX_LAYOUTS = 16
"""Distinct field counts tallied per command and status (more are counted together)."""
MAX_FIELDS = 64
"""Fields per record whose kinds are tallied (the longest real record, 701's, has 15)."""
MAX_STREAMS = 65536
"""Connections whose state is held at once (a trace that never closes one stays bounded)."""
_MAX_CODES = 32  # distinct unknown command codes / statuses per command kept apart
_SHOW = 60  # characters of an example line shown in a comment
_WIDTH = 96  # of the comments in the TOML text
_MAX_TERMINATOR = 4  # characters, the profile's limit
_PADDING = b" \t\r\n\x00"

Location = tuple[str, int]
"""``(trace file, line number)`` of a record."""


def field_value(text: str) -> int | float | str:
    """One field's text as the value it reads as: a KRL INT, else a number, else the text."""
    try:
        return KRL_INT.parse(text)
    except FieldError:
        pass
    try:
        return REAL.parse(text)
    except FieldError:
        return text


_KIND_NAMES = {int: "int", float: "float", str: "text"}


def field_kind(text: str) -> str:
    """The kind of one field's text: ``"int"`` (a KRL INT), ``"float"`` or ``"text"``."""
    return _KIND_NAMES[type(field_value(text))]


def _fits(rule: Field, text: str) -> bool:
    try:
        rule.parse(text)
    except FieldError:
        return False
    return True


def _unnamed_for(kinds: set[str]) -> str:
    """The narrowest unnamed field that takes every kind seen."""
    if kinds <= {"int"}:
        return "_int"
    if kinds <= {"int", "float"}:
        return "_float"
    return "_text"


def _at(where: Location) -> str:
    return f"{where[0]}:{where[1]}"


def _show(data: bytes) -> str:
    text = show_bytes(data)
    return text if len(text) <= _SHOW else text[:_SHOW] + f"... ({len(data)} bytes)"


# -- evidence -------------------------------------------------------------------------


@attrs.define
class _Evidence:
    """How often something was seen, where first and last, and one example."""

    count: int = 0
    first: Location | None = None
    last: Location | None = None
    example: bytes = b""

    def add(self, where: Location, example: bytes) -> None:
        if not self.count:
            self.first, self.example = where, example[:400]
        self.count += 1
        self.last = where

    def cite(self) -> str:
        """``N record(s), e.g. FILE:LINE "example"`` (lines FIRST..LAST when they differ)."""
        if self.first is None or self.last is None:
            return "no records"
        span = ""
        if self.last != self.first:
            span = (
                f", lines {self.first[1]}..{self.last[1]}"
                if self.last[0] == self.first[0]
                else f", {_at(self.first)} .. {_at(self.last)}"
            )
        return f'{self.count} record(s){span}, e.g. {_at(self.first)} "{_show(self.example)}"'


@attrs.define
class _Layout:
    """One field count of one command (and status): how often, field kinds, rule fits.

    ``candidates[i]`` are the names whose rule is checked at position ``i``;
    ``broken[i][name]`` is the first value (and where) that breaks it.
    """

    size: int
    candidates: tuple[tuple[tuple[str, Field], ...], ...]
    evidence: _Evidence = attrs.field(factory=_Evidence)
    kinds: list[set[str]] = attrs.field(factory=list)
    broken: list[dict[str, tuple[Location, str]]] = attrs.field(factory=list)

    def __attrs_post_init__(self) -> None:
        tracked = min(self.size, MAX_FIELDS)
        self.kinds = [set() for _ in range(tracked)]
        self.broken = [{} for _ in range(tracked)]

    def add(self, where: Location, fields: Sequence[str], example: bytes) -> None:
        self.evidence.add(where, example)
        for i, (kinds, broken) in enumerate(zip(self.kinds, self.broken, strict=False)):
            text = fields[i]
            if len(kinds) < 3:
                kinds.add(field_kind(text))
            for name, rule in self.candidates[i] if i < len(self.candidates) else ():
                if name not in broken and not _fits(rule, text):
                    broken[name] = (where, text)

    def kind_list(self) -> str:
        if not self.size:
            return "no fields"
        shown = ["/".join(sorted(k)) or "?" for k in self.kinds]
        if self.size > len(self.kinds):
            shown.append(f"... {self.size - len(self.kinds)} more")
        return f"{self.size} field(s): " + ", ".join(shown)


class _Layouts:
    """The layouts seen for one command (and status), bounded to MAX_LAYOUTS."""

    def __init__(self) -> None:
        self.by_size: dict[int, _Layout] = {}
        self.other = _Evidence()

    def add(
        self,
        where: Location,
        fields: Sequence[str],
        example: bytes,
        candidates: tuple[tuple[tuple[str, Field], ...], ...],
    ) -> None:
        layout = self.by_size.get(len(fields))
        if layout is None:
            if len(self.by_size) >= MAX_LAYOUTS:
                self.other.add(where, example)
                return
            layout = self.by_size[len(fields)] = _Layout(len(fields), candidates)
        layout.add(where, fields, example)

    @property
    def count(self) -> int:
        return sum(layout.evidence.count for layout in self.by_size.values()) + self.other.count

    def describe(self) -> str:
        parts = [
            f"{size} field(s) in {layout.evidence.cite()}" for size, layout in self.by_size.items()
        ]
        if self.other.count:
            parts.append(f"other field counts in {self.other.cite()}")
        return "; ".join(parts)


@attrs.define
class _Command:
    """Everything seen of one command."""

    requests: _Layouts = attrs.field(factory=_Layouts)
    replies: dict[int, _Layouts] = attrs.field(factory=dict)  # status -> layouts
    other_statuses: _Evidence = attrs.field(factory=_Evidence)


# -- notes and results ----------------------------------------------------------------

_PROBLEMS = frozenset({"conflict", "misfit", "skipped"})
_TAGS = {
    "learned": "learned",
    "confirm": "CONFIRM",
    "conflict": "CONFLICT",
    "misfit": "DOES NOT FIT",
    "missing": "NOT SEEN",
    "skipped": "SKIPPED",
    "info": "note",
}


@attrs.frozen
class Note:
    """One thing the learner says about the evidence.

    Attributes:
        kind: ``learned``; ``confirm`` (a trace cannot tell: the engineer must);
            ``conflict`` (the evidence disagrees with itself: the base value is kept);
            ``misfit`` (the evidence does not fit the profile written);
            ``missing`` (no evidence: the base value is kept); ``skipped`` (input
            that is not a trace record); ``info``.
        part: what it is about, e.g. ``"[commands.MSR_End_Measure] reply"``.
        message: the evidence, for a person.
    """

    kind: str
    part: str
    message: str

    @property
    def problem(self) -> bool:
        """True for the kinds that make the learned profile not fit the evidence."""
        return self.kind in _PROBLEMS

    def __str__(self) -> str:
        return f"{_TAGS[self.kind]}: {self.part}: {self.message}"


@attrs.frozen
class LearnedProfile:
    """What :meth:`Learner.result` gives.

    Attributes:
        profile: the learned profile (equal to what loading :attr:`text` gives).
        text: the profile as a TOML file, every value commented with its evidence.
        notes: everything said about the evidence, in file order.
        records: request and reply records used.
    """

    profile: WireProfile
    text: str
    notes: tuple[Note, ...]
    records: int

    @property
    def fits(self) -> bool:
        """No conflict, misfit or skipped input: the profile fits every record used."""
        return not any(note.problem for note in self.notes)


@attrs.frozen
class OutputMap:
    """Put one reply output at a position (``--map Judge=4``).

    Attributes:
        routine: the KRL routine whose reply it is.
        name: the output name.
        position: 1-based, counting the output fields after the status.
    """

    routine: str
    name: str
    position: int

    def __str__(self) -> str:
        return f"{self.name}={self.position}"


def _output_owner(name: str) -> str | None:
    for routine, spec in COMMANDS.items():
        if name in spec.outputs:
            return routine
    return None


def parse_map(text: str) -> OutputMap:
    """Read ``OUTPUT=POSITION`` or ``ROUTINE.OUTPUT=POSITION`` (e.g. ``Judge=4``).

    Raises:
        InvalidArgument: not that form, an unknown output, or a position below 1.
    """
    name, sep, position = text.partition("=")
    rule = "must be OUTPUT=POSITION (e.g. Judge=4; positions count the fields after the status)"
    if not sep or not name.strip() or not position.strip():
        raise InvalidArgument("map", text, rule)
    routine, dot, output = name.strip().rpartition(".")
    owner = _output_owner(output)
    if owner is None or (dot and routine != owner):
        known = ", ".join(n for spec in COMMANDS.values() for n in spec.outputs)
        raise InvalidArgument("map", text, f"{output!r} is no reply output; outputs: {known}")
    try:
        number = int(position.strip())
    except ValueError:
        raise InvalidArgument("map", text, rule) from None
    if number < 1:
        raise InvalidArgument("map", text, "the position must be 1 or more")
    return OutputMap(owner, output, number)


def _check_maps(maps: Sequence[OutputMap]) -> dict[str, dict[int, str]]:
    by_routine: dict[str, dict[int, str]] = collections.defaultdict(dict)
    names: set[str] = set()
    for m in maps:
        if m.name in names:
            raise InvalidArgument("map", str(m), f"{m.name} is mapped twice")
        taken = by_routine[m.routine].get(m.position)
        if taken is not None:
            raise InvalidArgument("map", str(m), f"position {m.position} is already {taken}")
        names.add(m.name)
        by_routine[m.routine][m.position] = m.name
    return dict(by_routine)


# -- the learner ----------------------------------------------------------------------


@attrs.frozen
class _Seen:
    """A record waiting in RecordEnds for its terminator."""

    direction: str
    where: Location
    partial: bool


@attrs.define
class _FileTally:
    requests: int = 0
    replies: int = 0
    sources: set[str] = attrs.field(factory=set)

    def count(self, direction: str) -> None:
        if direction == "request":
            self.requests += 1
        else:
            self.replies += 1


class _Terminators:
    """The ends seen in one direction."""

    def __init__(self) -> None:
        self.ends: dict[bytes, _Evidence] = {}
        self.open_cr = _Evidence()  # a CR last on its stream: an LF may have followed unseen
        self.bare = _Evidence()  # raw kept no terminator
        self.nul = _Evidence()

    def add(self, settled: SettledRecord[_Seen]) -> None:
        where = settled.item.where
        if b"\x00" in settled.data:
            self.nul.add(where, settled.data)
        if not settled.terminator:
            self.bare.add(where, settled.data)
        elif settled.terminator == b"\r" and settled.last:
            self.open_cr.add(where, settled.data)
        elif settled.terminator in self.ends or len(self.ends) < _MAX_CODES:
            self.ends.setdefault(settled.terminator, _Evidence()).add(where, settled.data)


class Learner:
    """Tallies trace records; :meth:`result` gives the learned profile.

    Args:
        base: the profile whose values are kept where the evidence is missing,
            conflicting, or cannot tell (default: the built-in profile).
    """

    def __init__(self, base: WireProfile = DEFAULT_PROFILE) -> None:
        self.base = base
        self._commands: dict[str, _Command] = {r: _Command() for r in base.commands}
        self._ends: RecordEnds[_Seen] = RecordEnds(MAX_STREAMS)
        self._terminators = {"request": _Terminators(), "reply": _Terminators()}
        self._asked: dict[Hashable, collections.deque[str]] = {}
        self._unknown: dict[str, _Evidence] = {}
        self._unknown_other = _Evidence()
        self._malformed = _Evidence()
        self._echo: dict[tuple[str, str], _Evidence] = {}
        self._partial = _Evidence()
        self._unanswered = 0
        self._skipped: list[TraceProblem] = []
        self._skipped_count = 0
        self._truncated: list[TraceProblem] = []
        self._files: dict[str, _FileTally] = {}
        self.records = 0

    # -- feeding ----------------------------------------------------------------------

    def skip(self, problem: TraceProblem) -> None:
        """A line that is not a trace record (see :func:`~mmkuka._trace.scan_trace`)."""
        if problem.truncated:
            self._truncated.append(problem)
            return
        self._skipped_count += 1
        if len(self._skipped) < 10:
            self._skipped.append(problem)

    def feed(self, path: str, line: int, record: Mapping[str, Any]) -> None:
        """Add one record of a trace (a dict of the trace format) read at ``path:line``."""
        tally = self._files.get(path)
        if tally is None:
            tally = self._files[path] = _FileTally()
        direction = str(record.get("dir"))
        source = str(record.get("source", "?"))
        if len(tally.sources) < 8:
            tally.sources.add(source[:20])
        stream = (path, source, record.get("peer"), record.get("conn"))
        if direction in ("open", "close"):
            self._end_stream(stream)
            return
        if direction not in ("request", "reply"):
            return
        tally.count(direction)
        where = (path, line)
        raw = str(record.get("raw") or "").encode("latin-1", errors="replace")
        text = record.get("record")
        body = str(text).encode("latin-1", errors="replace") if text else raw.strip(_PADDING)
        partial = bool(record.get("partial"))
        for settled in self._ends.add(
            (stream, direction), raw or body, _Seen(direction, where, partial)
        ):
            self._settle(settled)
        if partial:
            self._partial.add(where, raw)
            return
        self.records += 1
        try:
            line_text = body.decode("ascii")
        except UnicodeDecodeError:
            self._malformed.add(where, body)
            return
        fields = line_text.split(",")
        if direction == "request":
            self._request(stream, where, fields, body)
        else:
            self._reply(stream, where, fields, body)

    def _end_stream(self, stream: Hashable) -> None:
        for settled in self._ends.end((stream, "request"), (stream, "reply")):
            self._settle(settled)
        asked = self._asked.pop(stream, None)
        if asked:
            self._unanswered += len(asked)

    def _settle(self, settled: SettledRecord[_Seen]) -> None:
        if not settled.item.partial:
            self._terminators[settled.item.direction].add(settled)

    def _command(self, code: str, where: Location, body: bytes) -> tuple[str, _Command] | None:
        command = self.base.by_code.get(int(code)) if code.isdigit() and len(code) <= 9 else None
        if command is None:
            evidence = self._unknown.get(code[:20])
            if evidence is None and len(self._unknown) < _MAX_CODES:
                evidence = self._unknown[code[:20]] = _Evidence()
            (evidence or self._unknown_other).add(where, body)
            return None
        return command.routine, self._commands[command.routine]

    def _request(self, stream: Hashable, where: Location, fields: list[str], body: bytes) -> None:
        asked = self._asked.get(stream)
        if asked is None:
            if len(self._asked) >= MAX_STREAMS:
                self._asked.pop(next(iter(self._asked)))
            asked = self._asked[stream] = collections.deque(maxlen=1024)
        asked.append(fields[0])
        found = self._command(fields[0], where, body)
        if found is None:
            return
        routine, seen = found
        base = self.base[routine]
        values = fields[1:]
        candidates: tuple[tuple[tuple[str, Field], ...], ...] = ()
        if len(values) == len(base.request):
            params = base.spec.params
            candidates = tuple(((name, params[name]),) for name in base.request)
        seen.requests.add(where, values, body, candidates)

    def _reply(self, stream: Hashable, where: Location, fields: list[str], body: bytes) -> None:
        asked = self._asked.get(stream)
        code = fields[0]
        if asked:
            expected = asked.popleft()
            if expected != code:
                key = (expected[:20], code[:20])
                if key in self._echo or len(self._echo) < _MAX_CODES:
                    self._echo.setdefault(key, _Evidence()).add(where, body)
        if len(fields) < 2 or not _fits(KRL_INT, fields[1]):
            self._malformed.add(where, body)
            return
        found = self._command(code, where, body)
        if found is None:
            return
        routine, seen = found
        status = int(fields[1])
        layouts = seen.replies.get(status)
        if layouts is None:
            if len(seen.replies) >= _MAX_CODES:
                seen.other_statuses.add(where, body)
                return
            layouts = seen.replies[status] = _Layouts()
        candidates: tuple[tuple[tuple[str, Field], ...], ...] = ()
        if status == self.base[routine].success:
            outputs = tuple(self.base[routine].spec.outputs.items())
            candidates = (outputs,) * min(len(fields) - 2, MAX_FIELDS)
        layouts.add(where, fields[2:], body, candidates)

    # -- the result -------------------------------------------------------------------

    def result(
        self, maps: Sequence[OutputMap] = (), *, source: str = "<learned>"
    ) -> LearnedProfile:
        """The learned profile, its TOML text and the notes.

        Args:
            maps: output positions given by the engineer (:func:`parse_map`).
            source: the profile's ``source`` (e.g. the output file).

        Raises:
            InvalidArgument: an output mapped twice, or two outputs on one position.
        """
        by_routine = _check_maps(maps)
        for settled in self._ends.finish():
            self._settle(settled)
        for stream in list(self._asked):
            self._end_stream(stream)
        return _Writer(self, by_routine, source).build()


def learn_profile(
    items: Iterable[tuple[str, int, Mapping[str, Any] | TraceProblem]],
    *,
    base: WireProfile = DEFAULT_PROFILE,
    maps: Sequence[OutputMap] = (),
    source: str = "<learned>",
) -> LearnedProfile:
    """Learn a profile from ``(path, line, record or problem)`` items (see :class:`Learner`)."""
    learner = Learner(base)
    for path, line, item in items:
        if isinstance(item, TraceProblem):
            learner.skip(item)
        else:
            learner.feed(path, line, item)
    return learner.result(maps, source=source)


# -- writing the result ---------------------------------------------------------------


_CONTROL = {c: f"\\x{c:02x}" for c in (*range(0x20), 0x7F)}


def _comment(text: str) -> str:
    """A TOML comment, wrapped (long words, such as an example record, are not broken).

    Control characters (a file name may hold any) are escaped: TOML allows none in a
    comment, and a line break would end it.
    """
    lines = textwrap.wrap(
        text.translate(_CONTROL), width=_WIDTH, initial_indent="# ", subsequent_indent="#   ",
        break_long_words=False, break_on_hyphens=False,
    )  # fmt: skip
    return "\n".join(lines)


def _toml(value: object) -> str:
    """A TOML value: JSON's strings and lists of strings are TOML's too."""
    return json.dumps(value)


def _match(
    names: Sequence[str], size: int, broken: Sequence[Mapping[str, object]]
) -> dict[str, int] | None:
    """Positions for ``names`` where no value breaks the output's rule (or None)."""
    owner: dict[int, str] = {}

    def place(name: str, tried: set[int]) -> bool:
        # Kuhn's augmenting paths, a free position first, so that a layout close to
        # the base order comes out.
        fitting = [p for p in range(size) if p >= len(broken) or name not in broken[p]]
        for pos in (*(p for p in fitting if p not in owner), *(p for p in fitting if p in owner)):
            if pos in tried:
                continue
            tried.add(pos)
            if pos not in owner or place(owner[pos], tried):
                owner[pos] = name
                return True
        return False

    for name in names:
        if not place(name, set()):
            return None
    return {name: pos for pos, name in owner.items()}


class _Writer:
    """Turns a Learner's tally into notes, the TOML text and the profile."""

    def __init__(self, learner: Learner, maps: Mapping[str, Mapping[int, str]], source: str):
        self.learner = learner
        self.maps = maps
        self.source = source
        self.notes: list[Note] = []
        self.lines: list[str] = []
        self.data: dict[str, Any] = {"commands": {}}

    def note(self, kind: str, part: str, message: str) -> str:
        """Record a note; returns the comment line for the TOML text."""
        self.notes.append(Note(kind, part, message))
        return _comment(f"{_TAGS[kind]}: {message}")

    def build(self) -> LearnedProfile:
        learner = self.learner
        self._header()
        self._terminator("request")
        self._terminator("reply")
        for routine in learner.base.commands:
            self._command(routine)
        text = "\n".join(self.lines).rstrip("\n") + "\n"
        profile = profile_from_mapping(self.data, source=self.source)
        return LearnedProfile(profile, text, tuple(self.notes), learner.records)

    # -- sections ---------------------------------------------------------------------

    def _header(self) -> None:
        learner = self.learner
        lines = [
            "# mmkuka wire profile learned by `mmkuka profile learn` from "
            f"{len(learner._files)} trace(s):",
        ]
        for path, tally in learner._files.items():
            sources = ", ".join(sorted(tally.sources)) or "none"
            lines.append(
                f"#   {path.translate(_CONTROL)}: {tally.requests} request(s), "
                f"{tally.replies} reply(s) (source {sources.translate(_CONTROL)})"
            )
        lines += [
            "# Each value says what it rests on. CONFIRM: a trace cannot tell (e.g. which field",
            "# is which output): check it against the cell. NOT SEEN, CONFLICT, DOES NOT FIT:",
            "# the base profile's value is kept. Load it with profile=FILE or --profile FILE.",
        ]
        if learner.base.source != "default":
            lines.append(_comment(f"Base profile: {learner.base.source}"))
        self.lines += lines
        general = "trace"
        for problem in learner._truncated:
            self.lines.append(
                self.note("info", general, f"{problem}: skipped (what a crash mid-write leaves)")
            )
        if learner._skipped_count:
            shown = "; ".join(str(p) for p in learner._skipped)
            more = learner._skipped_count - len(learner._skipped)
            tail = f" (and {more} more)" if more > 0 else ""
            self.lines.append(
                self.note(
                    "skipped",
                    general,
                    f"{learner._skipped_count} line(s) are not trace records and were "
                    f"skipped: {shown}{tail}",
                )
            )
        if learner._partial.count:
            self.lines.append(
                self.note(
                    "info",
                    general,
                    "records cut off when recorded (no record end) are not evidence: "
                    + learner._partial.cite(),
                )
            )
        if learner._malformed.count:
            self.lines.append(
                self.note(
                    "misfit",
                    general,
                    "records with no integer status, or not ASCII, fit no profile: "
                    + learner._malformed.cite(),
                )
            )
        for code, evidence in learner._unknown.items():
            self.lines.append(
                self.note(
                    "misfit",
                    general,
                    f"command code {code!r} is in no command of the profile: {evidence.cite()}",
                )
            )
        if learner._unknown_other.count:
            self.lines.append(
                self.note(
                    "misfit",
                    general,
                    f"more unknown command codes: {learner._unknown_other.cite()}",
                )
            )
        for (asked, echoed), evidence in learner._echo.items():
            self.lines.append(
                self.note(
                    "misfit",
                    general,
                    f"replies echo {echoed!r} to a {asked!r} request: {evidence.cite()}",
                )
            )
        if learner._unanswered:
            self.lines.append(
                self.note(
                    "info",
                    general,
                    f"{learner._unanswered} request(s) got no reply before their "
                    "connection closed or the trace ended",
                )
            )
        if not learner.records:
            self.lines.append(
                self.note("missing", general, "no request or reply records: nothing learned")
            )

    def _terminator(self, direction: str) -> None:
        learner = self.learner
        key = f"{direction}_terminator"
        base = getattr(learner.base, key)
        seen = learner._terminators[direction]
        plural = f"{direction}s" if direction == "request" else "replies"
        lines = [""]
        value = base
        ends = seen.ends
        open_cr = seen.open_cr
        if not ends and not open_cr.count:
            why = f"no {direction} kept its terminator in the trace"
            if not seen.bare.count:
                why = f"no {direction} seen"
            lines.append(self.note("missing", key, f"{why}: kept {name_terminator(base)}"))
        else:
            # A CR last on its connection agrees with CR, and with CR LF (its LF unseen).
            kinds = set(ends) or {b"\r"}
            compatible = not open_cr.count or kinds in ({b"\r"}, {b"\r\n"})
            if len(kinds) == 1 and len(next(iter(kinds))) > _MAX_TERMINATOR:
                (end,) = kinds
                lines.append(
                    self.note(
                        "misfit",
                        key,
                        f"{plural} end with {name_terminator(end)} ({ends[end].cite()}), longer "
                        f"than a profile's {_MAX_TERMINATOR} characters: kept "
                        f"{name_terminator(base)}",
                    )
                )
            elif len(kinds) == 1 and compatible:
                (value,) = kinds
                parts = [f"{name_terminator(end)} in {ev.cite()}" for end, ev in ends.items()]
                if open_cr.count:
                    parts.append(
                        f"CR as the last bytes of their connection in {open_cr.cite()} "
                        "(an LF may have followed unseen)"
                    )
                lines.append(
                    self.note(
                        "learned",
                        key,
                        f"{name_terminator(value)} ends the {plural}: " + "; ".join(parts),
                    )
                )
            else:
                parts = [f"{name_terminator(end)} in {ev.cite()}" for end, ev in ends.items()]
                if open_cr.count:
                    parts.append(f"CR (last on its connection) in {open_cr.cite()}")
                lines.append(
                    self.note(
                        "conflict",
                        key,
                        f"{plural} end in different ways: {'; '.join(parts)}; "
                        f"kept {name_terminator(base)}",
                    )
                )
        if seen.nul.count:
            lines.append(
                self.note(
                    "info",
                    key,
                    f"NUL padding around {plural}: {seen.nul.cite()} (mmkuka strips it when "
                    "reading; the emulator does not pad, a replay sends it as recorded)",
                )
            )
        lines.append(f"{key} = {_toml(value.decode('ascii'))}")
        self.data[key] = value.decode("ascii")
        self.lines += lines

    def _command(self, routine: str) -> None:
        learner = self.learner
        base = learner.base[routine]
        seen = learner._commands[routine]
        part = f"[commands.{routine}]"
        reply_count = sum(layouts.count for layouts in seen.replies.values())
        reply_count += seen.other_statuses.count
        maps = self.maps.get(routine, {})
        if not seen.requests.count and not reply_count:
            if maps:
                self.note(
                    "conflict",
                    f"{part} reply",
                    f"--map {', '.join(f'{n}={p}' for p, n in sorted(maps.items()))} not "
                    f"applied: no {base.code} reply seen",
                )
            self._unseen(routine, base, part)
            return
        table: dict[str, Any] = {}
        lines = ["", part]
        lines.append(
            f"# code {base.code} (the base profile's): seen in {seen.requests.count} "
            f"request(s) and {reply_count} reply(s)"
        )
        lines.append(f"code = {base.code}")
        table["code"] = base.code
        lines += self._statuses(routine, base, seen)
        lines.append(f"success = {base.success}")
        table["success"] = base.success
        request, request_lines = self._request(routine, base, seen)
        lines += request_lines
        lines.append(f"request = {_toml(list(request))}")
        table["request"] = list(request)
        reply, reply_lines = self._reply_layout(routine, base, seen, maps)
        lines += reply_lines
        lines.append(f"reply = {_toml(list(reply))}")
        table["reply"] = list(reply)
        lines += self._error_replies(routine, base, seen)
        self.data["commands"][routine] = table
        self.lines += lines

    def _unseen(self, routine: str, base: CommandProfile, part: str) -> None:
        message = f"no {base.code} request or reply in the trace(s): the base profile's values"
        lines = ["", self.note("missing", part, message)]
        table = {"code": base.code, "success": base.success}
        body = [
            f"code = {base.code}",
            f"success = {base.success}",
            f"request = {_toml(list(base.request))}",
            f"reply = {_toml(list(base.reply))}",
        ]
        if base == DEFAULT_PROFILE.commands.get(routine):
            # Left to the defaults, so that a later mmkuka's defaults apply to it.
            lines += [f"# {line}" for line in [part, *body]]
        else:
            lines += [part, *body]
            self.data["commands"][routine] = {
                **table,
                "request": list(base.request),
                "reply": list(base.reply),
            }
        self.lines += lines

    def _statuses(self, routine: str, base: CommandProfile, seen: _Command) -> list[str]:
        part = f"[commands.{routine}] success"
        if not seen.replies and not seen.other_statuses.count:
            return [self.note("missing", part, f"no {base.code} reply seen: kept {base.success}")]
        shown = [
            f"{status} x{layouts.count} ({describe(status)})"
            for status, layouts in sorted(seen.replies.items())
        ]
        if seen.other_statuses.count:
            shown.append(f"other statuses in {seen.other_statuses.cite()}")
        lines = [_comment(f"statuses seen: {', '.join(shown)}")]
        if base.success not in seen.replies:
            lines.append(
                self.note(
                    "confirm",
                    part,
                    f"no reply with the success status {base.success} seen: kept it; if one "
                    "of the statuses seen is this command's success, write it here",
                )
            )
        return lines

    def _request(
        self, routine: str, base: CommandProfile, seen: _Command
    ) -> tuple[tuple[str, ...], list[str]]:
        part = f"[commands.{routine}] request"
        layouts = seen.requests
        if not layouts.count:
            message = f"no {base.code} request seen: kept the base profile's fields"
            return base.request, [self.note("missing", part, message)]
        if len(layouts.by_size) != 1 or layouts.other.count:
            message = (
                f"requests carry different field counts: {layouts.describe()}; "
                "kept the base profile's fields"
            )
            return base.request, [self.note("conflict", part, message)]
        ((size, layout),) = layouts.by_size.items()
        if size != len(base.request):
            message = (
                f"requests carry {size} field(s) after the code ({layout.evidence.cite()}), "
                f"the base profile {len(base.request)} ({', '.join(base.request) or 'none'}): "
                "kept them; write `request` with the fields in wire order"
            )
            return base.request, [self.note("misfit", part, message)]
        lines = [
            self.note(
                "learned",
                part,
                f"{layout.kind_list()} in {layout.evidence.cite()}",
            )
        ]
        for pos, name in enumerate(base.request):
            if pos < len(layout.broken) and name in layout.broken[pos]:
                where, text = layout.broken[pos][name]
                rule = base.spec.params[name].rule
                lines.append(
                    self.note(
                        "misfit",
                        part,
                        f"field {pos + 1} ({name}) holds {text[:40]!r} at {_at(where)}, "
                        f"outside its rule: {rule}",
                    )
                )
        return base.request, lines

    def _reply_layout(
        self, routine: str, base: CommandProfile, seen: _Command, maps: Mapping[int, str]
    ) -> tuple[tuple[str, ...], list[str]]:
        part = f"[commands.{routine}] reply"
        layouts = seen.replies.get(base.success)
        mapping = ", ".join(f"{name}={pos}" for pos, name in sorted(maps.items()))
        if layouts is None:
            lines = [
                self.note(
                    "missing",
                    part,
                    f"no {base.code},{base.success} reply seen: kept the base profile's outputs",
                )
            ]
            if maps:
                lines.append(self.note("conflict", part, f"--map {mapping} not applied"))
            return base.reply, lines
        if len(layouts.by_size) != 1 or layouts.other.count:
            lines = [
                self.note(
                    "conflict",
                    part,
                    f"{base.success} replies carry different output counts: "
                    f"{layouts.describe()}; kept the base profile's outputs (if the trace "
                    "mixes captures of different cells, learn each on its own)",
                )
            ]
            if maps:
                lines.append(self.note("conflict", part, f"--map {mapping} not applied"))
            return base.reply, lines
        ((size, layout),) = layouts.by_size.items()
        lines = [
            self.note(
                "learned",
                part,
                f"{base.success} replies carry {layout.kind_list()} after the status, in "
                f"{layout.evidence.cite()}",
            )
        ]
        outside = [pos for pos in maps if pos > size]
        if outside:
            lines.append(
                self.note(
                    "conflict",
                    part,
                    f"--map {mapping} not applied: the replies carry {size} output field(s)",
                )
            )
            maps = {}
        named = [name for name in base.reply if name not in UNNAMED_FIELDS]
        slots: list[str | None]
        if maps:
            slots = [maps.get(pos + 1) for pos in range(size)]
            free = [name for name in named if name not in maps.values()]
            for pos in range(size):
                if slots[pos] is None and free:
                    slots[pos] = free.pop(0)
            dropped = free
        elif size == len(base.reply):
            slots = [None if name in UNNAMED_FIELDS else name for name in base.reply]
            dropped = []
        else:
            slots = [*named[:size], *[None] * max(0, size - len(named))]
            dropped = named[size:]
        reply = tuple(
            name
            if name is not None
            else _unnamed_for(layout.kinds[pos] if pos < len(layout.kinds) else {"text"})
            for pos, name in enumerate(slots)
        )
        lines += self._confirm(routine, part, reply, maps, dropped)
        lines += self._reply_fit(part, base, reply, layout, maps)
        return reply, lines

    def _confirm(
        self,
        routine: str,
        part: str,
        reply: Sequence[str],
        maps: Mapping[int, str],
        dropped: Sequence[str],
    ) -> list[str]:
        spec = COMMANDS[routine]
        unmapped = [
            f"{name}={pos + 1}"
            for pos, name in enumerate(reply)
            if name not in UNNAMED_FIELDS and pos + 1 not in maps
        ]
        unnamed = [
            f"{pos + 1} ({name})" for pos, name in enumerate(reply) if name in UNNAMED_FIELDS
        ]
        unused = [n for n in spec.outputs if n not in reply]
        lines = []
        if maps:
            mapped = ", ".join(f"{name}={pos}" for pos, name in sorted(maps.items()))
            lines.append(_comment(f"set by --map: {mapped}"))
        says = []
        if len(reply) >= 2 and unmapped:
            says.append(
                "a trace cannot tell which field is which output: kept in the base "
                f"profile's order: {', '.join(unmapped)}"
            )
        if dropped:
            says.append(f"{', '.join(dropped)} found no field (the KRL routine reads them as 0)")
        if unnamed:
            text = f"field {', '.join(unnamed)} carries no output the base profile names"
            if unused:
                says.append(f"{text}; if it is {' or '.join(unused)}, say so")
            elif says:
                says.append(text)
            else:
                lines.append(_comment(f"{text} (written by its kind)"))
        if says:
            lines.append(
                self.note("confirm", part, "; ".join(says) + "; set positions with --map OUTPUT=N")
            )
        return lines

    def _reply_fit(
        self,
        part: str,
        base: CommandProfile,
        reply: Sequence[str],
        layout: _Layout,
        maps: Mapping[int, str],
    ) -> list[str]:
        bad = []
        for pos, name in enumerate(reply):
            if pos < len(layout.broken) and name in layout.broken[pos]:
                where, text = layout.broken[pos][name]
                rule = base.spec.outputs[name].rule
                fields = [
                    str(p + 1)
                    for p in range(len(reply))
                    if p >= len(layout.broken) or name not in layout.broken[p]
                ]
                where_text = f"field {pos + 1} holds {text[:40]!r} at {_at(where)}"
                fits = f"field {' or '.join(fields)}" if fields else "no field"
                bad.append(f"{where_text}, outside {name}'s rule ({rule}): {name} fits {fits}")
        if not bad:
            return []
        named = [n for n in reply if n not in UNNAMED_FIELDS]
        fit = _match(named, len(reply), layout.broken)
        if fit is None:
            hint = "no arrangement of these outputs fits every value"
        else:
            hint = "one layout that fits every value: " + " ".join(
                f"--map {name}={pos + 1}" for name, pos in sorted(fit.items(), key=lambda i: i[1])
            )
        return [self.note("misfit", part, "; ".join(bad) + f"; {hint}")]

    def _error_replies(self, routine: str, base: CommandProfile, seen: _Command) -> list[str]:
        lines = []
        for status, layouts in sorted(seen.replies.items()):
            if status == base.success:
                continue
            part = f"[commands.{routine}] status {status}"
            if len(layouts.by_size) == 1 and not layouts.other.count:
                ((size, layout),) = layouts.by_size.items()
                lines.append(
                    _comment(
                        f"status {status} ({describe(status)}): {size} output field(s) in "
                        f"{layout.evidence.cite()}"
                    )
                )
            else:
                lines.append(
                    self.note(
                        "info",
                        part,
                        f"replies carry different field counts: {layouts.describe()} "
                        "(the profile does not describe error replies; their outputs are ignored)",
                    )
                )
        return lines
