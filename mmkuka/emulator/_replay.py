"""Replay a captured trace: answer recorded requests with the recorded reply bytes.

A :class:`ReplayBook` holds the request -> reply pairs of one or more traces (any
source: proxy, client, emulator) and is consulted by the emulator for every request
it receives (``Emulator(replay=...)``, ``mmkuka emulator --replay``). Sans-IO: bytes
in, bytes out, no socket.

Matching: a request is replayed when a recorded request of the same part ID has the
same command and arguments (fields compared by value: ``02`` is ``2``, ``1.5`` is
``1.500000``); among several such recordings the replies are given in recorded order,
one per request. Everything else *falls back* to the emulator's state machine under
its profile. What was replayed, what fell back and which recorded requests never came
is logged on ``mmkuka.emulator.replay`` and kept in :meth:`ReplayBook.report`.

State: every request still runs through the state machine, exactly once, as it would
without a replay; a replayed reply only replaces the bytes sent. So a replayed 801
opens a task in the emulator too, a later 802 that falls back finds it, and the
history shows the emulator's own judgement of a replayed 803 (the robot gets the
recorded one; ``Emulator.exchanges`` holds the bytes sent and their status). A cell
file that matches the captured cell keeps the two in step; without one, unmatched
requests are answered as the built-in cell would.

Pairing when loading: on each connection of a trace a reply answers the oldest
unanswered request. A request that got no reply, or only a cut-off one, is not
replayed (the state machine answers it); a request cut off itself was never executed.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
from collections.abc import Hashable, Iterable, Sequence

import attrs

from mmkuka._errors import ConfigError
from mmkuka._trace import RecordEnds, SettledRecord, TraceProblem, scan_trace, show_bytes
from mmkuka.emulator._state import PART_ID_PARAM
from mmkuka.protocol.learn import field_value
from mmkuka.protocol.profile import WireProfile

__all__ = [
    "MAX_ANSWERS",
    "RecordedAnswer",
    "ReplayBook",
    "ReplayEvent",
    "ReplayReport",
    "load_replay",
    "replay_book",
]

log = logging.getLogger("mmkuka.emulator.replay")

MAX_ANSWERS = 1_000_000
"""Most recorded answers one book holds (a longer capture is refused, not truncated)."""
_MAX_EVENTS = 10_000  # per list of the report; beyond, only counted
_PADDING = b" \t\r\n\x00"

Key = tuple[int | None, tuple[int | float | str, ...]]
"""``(part ID, request fields by value)``: what a request must match."""


@attrs.frozen
class RecordedAnswer:
    """One recorded request and the reply bytes the server sent to it.

    Attributes:
        path: the trace file.
        line: the line of the recorded request in it.
        request: the request record (terminator and padding removed).
        reply: the reply's bytes exactly as recorded, terminator included.
    """

    path: str
    line: int
    request: bytes
    reply: bytes

    @property
    def where(self) -> str:
        """``FILE:LINE`` of the recorded request."""
        return f"{self.path}:{self.line}"


@attrs.frozen
class ReplayEvent:
    """What the replay did with one request received.

    Attributes:
        number: the request's number (1, 2, ...) since the book was made or rewound.
        request: the request record as received.
        part: its part ID, or None (701, or not readable).
        answer: the recorded answer sent, or None when the request fell back.
        reason: why it fell back (empty when replayed).
    """

    number: int
    request: bytes
    part: int | None
    answer: RecordedAnswer | None
    reason: str = ""


@attrs.frozen
class ReplayReport:
    """Replayed requests, requests that fell back, recorded requests that never came.

    Each list holds at most 10,000 entries; the counts are complete.
    """

    replayed: tuple[ReplayEvent, ...]
    fell_back: tuple[ReplayEvent, ...]
    never_came: tuple[RecordedAnswer, ...]
    replayed_count: int
    fell_back_count: int
    never_came_count: int

    def summary(self) -> str:
        """One line: ``replay: 12 replayed, 1 fell back, 2 recorded request(s) never came``."""
        return (
            f"replay: {self.replayed_count} replayed, {self.fell_back_count} fell back, "
            f"{self.never_came_count} recorded request(s) never came"
        )

    def lines(self, limit: int = 50) -> list[str]:
        """The summary, then up to ``limit`` lines per list, for a person."""
        out = [self.summary()]
        sections: list[tuple[str, list[str], int]] = [
            (
                "replayed",
                [
                    f"#{e.number} {show_bytes(e.request)} <- {e.answer.where}"
                    for e in self.replayed
                    if e.answer is not None
                ],
                self.replayed_count,
            ),
            (
                "fell back",
                [f"#{e.number} {show_bytes(e.request)}: {e.reason}" for e in self.fell_back],
                self.fell_back_count,
            ),
            (
                "never came",
                [f"{a.where} {show_bytes(a.request)}" for a in self.never_came],
                self.never_came_count,
            ),
        ]
        for title, entries, count in sections:
            for entry in entries[:limit]:
                out.append(f"  {title:<10} {entry}")
            if count > min(limit, len(entries)):
                out.append(f"  {title:<10} ... and {count - min(limit, len(entries))} more")
        return out


def _fields(record: bytes) -> list[str]:
    return record.decode("latin-1").split(",")


class ReplayBook:
    """Recorded answers, matched per part ID in recorded order (thread-safe).

    Args:
        answers: the recorded answers, in recorded order.
        profile: the emulator's profile (it says where each command's part ID is).
        source: what the answers came from, for messages.
        notes: what loading them found worth saying (skipped lines, unanswered
            requests); kept in ``notes``.
    """

    def __init__(
        self,
        answers: Iterable[RecordedAnswer],
        profile: WireProfile,
        *,
        source: str = "<answers>",
        notes: Sequence[str] = (),
    ) -> None:
        self.profile = profile
        self.source = source
        self.notes = tuple(notes)
        self.answers = tuple(answers)
        self._lock = threading.Lock()
        # Where each command's part ID is among its request fields.
        self._part_at: dict[str, int] = {}
        for command in profile.commands.values():
            param = PART_ID_PARAM.get(command.routine)
            if param in command.request:
                self._part_at[str(command.code)] = command.request.index(param) + 1
        self.rewind()

    def key(self, record: bytes) -> Key:
        """What a request must match: its part ID and its fields by value."""
        fields = _fields(record.strip(_PADDING))
        values = tuple(field_value(text) for text in fields)
        at = self._part_at.get(fields[0])
        part = values[at] if at is not None and at < len(values) else None
        return (part if isinstance(part, int) else None, values)

    def rewind(self) -> None:
        """Back to the start: every recorded answer unused, the report empty."""
        queues: dict[Key, collections.deque[RecordedAnswer]] = {}
        keys: dict[bytes, Key] = {}  # a capture repeats a few requests many times
        for answer in self.answers:
            key = keys.get(answer.request)
            if key is None:
                key = keys[answer.request] = self.key(answer.request)
            queues.setdefault(key, collections.deque()).append(answer)
        with self._lock:
            self._queues = queues
            self._used: dict[Key, int] = collections.Counter()
            self._replayed: list[ReplayEvent] = []
            self._fell_back: list[ReplayEvent] = []
            self._counts = [0, 0]
            self._number = 0

    def answer(self, record: bytes, reply: bytes, status: int | None) -> tuple[bytes, int | None]:
        """The bytes to send for ``record``: a recorded reply, or ``reply`` (the fallback).

        Args:
            record: the request record received.
            reply, status: what the state machine answered (sent when nothing matches).

        Returns:
            ``(reply bytes, status)``: the status read from a recorded reply (or the
            state machine's when it has none).
        """
        key = self.key(record)
        with self._lock:
            self._number += 1
            queue = self._queues.get(key)
            if queue:
                answer = queue.popleft()
                self._used[key] += 1
                event = ReplayEvent(self._number, record, key[0], answer)
                self._keep(self._replayed, event, 0)
            else:
                reason = self._why(key)
                event = ReplayEvent(self._number, record, key[0], None, reason)
                self._keep(self._fell_back, event, 1)
        if event.answer is None:
            log.info("#%d %s: fell back: %s", event.number, show_bytes(record), event.reason)
            return reply, status
        log.info("#%d %s: replayed %s", event.number, show_bytes(record), event.answer.where)
        fields = _fields(event.answer.reply.strip(_PADDING))
        recorded = field_value(fields[1]) if len(fields) > 1 else None
        return event.answer.reply, recorded if isinstance(recorded, int) else status

    def _why(self, key: Key) -> str:
        used = self._used.get(key, 0)
        part = f"part {key[0]}" if key[0] is not None else "no part ID"
        if used:
            return f"the {used} recorded request(s) like it ({part}) are used up"
        return f"not recorded ({part})"

    def _keep(self, events: list[ReplayEvent], event: ReplayEvent, index: int) -> None:
        self._counts[index] += 1
        if len(events) < _MAX_EVENTS:
            events.append(event)

    def report(self) -> ReplayReport:
        """What has been replayed, what fell back, and what was recorded but never came."""
        with self._lock:
            left = [a for queue in self._queues.values() for a in queue]
            return ReplayReport(
                tuple(self._replayed),
                tuple(self._fell_back),
                tuple(left[:_MAX_EVENTS]),
                self._counts[0],
                self._counts[1],
                len(left),
            )

    def log_report(self) -> ReplayReport:
        """Log the report at INFO (the summary, then at most 20 lines per list)."""
        report = self.report()
        log.info("%s", "\n".join(report.lines(limit=20)))
        return report


@attrs.frozen
class _Asked:
    seq: int
    path: str
    line: int
    record: bytes


def load_replay(
    paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    profile: WireProfile,
    *,
    max_answers: int = MAX_ANSWERS,
) -> ReplayBook:
    """Read the recorded answers of one or more traces (streamed) into a book.

    Lines that are not trace records are skipped and said in ``ReplayBook.notes``
    (and logged), as are requests that got no complete reply.

    Raises:
        ConfigError: a trace cannot be read, holds no recorded answer, or holds
            more than ``max_answers``.
    """
    names = (
        [os.fspath(paths)]
        if isinstance(paths, (str, os.PathLike))
        else [os.fspath(p) for p in paths]
    )
    found: list[tuple[int, RecordedAnswer]] = []
    notes: list[str] = []
    unanswered = cut = skipped = orphans = 0
    sources: set[str] = set()
    ends: RecordEnds[_Asked] = RecordEnds()
    asked: dict[Hashable, collections.deque[_Asked]] = {}
    seq = 0

    # One bytes object per distinct request or reply: a capture repeats a few of them
    # many times, and a replay holds every recorded answer.
    shared: dict[bytes, bytes] = {}

    def settle(done: Iterable[SettledRecord[_Asked]]) -> None:
        for settled in done:
            item = settled.item
            reply = shared.setdefault(settled.data, settled.data)
            found.append((item.seq, RecordedAnswer(item.path, item.line, item.record, reply)))
            if len(found) > max_answers:
                raise ConfigError(
                    f"{', '.join(names)}: more than {max_answers} recorded answers; "
                    "replay a shorter capture"
                )

    def close(stream: Hashable) -> int:
        settle(ends.end((stream, "reply")))
        return len(asked.pop(stream, ()))

    for name in names:
        try:
            for line, record in scan_trace(name):
                if isinstance(record, TraceProblem):
                    if not record.truncated:
                        skipped += 1
                        if skipped <= 10:
                            notes.append(f"skipped {record}")
                    continue
                direction = record.get("dir")
                if len(sources) < 8:
                    sources.add(str(record.get("source")))
                stream = (name, record.get("source"), record.get("peer"), record.get("conn"))
                if direction in ("open", "close"):
                    unanswered += close(stream)
                    continue
                if direction not in ("request", "reply"):
                    continue
                raw = str(record.get("raw") or "").encode("latin-1", errors="replace")
                body = str(record.get("record") or "").encode("latin-1", errors="replace")
                body = body or raw.strip(_PADDING)
                queue = asked.setdefault(stream, collections.deque(maxlen=1024))
                if direction == "request":
                    if not record.get("partial"):  # a request cut off was never executed
                        seq += 1
                        queue.append(_Asked(seq, name, line, shared.setdefault(body, body)))
                    continue
                question = queue.popleft() if queue else None
                if record.get("partial"):
                    cut += question is not None
                    continue
                if question is None:
                    orphans += 1
                else:
                    settle(ends.add((stream, "reply"), raw, question))
        except OSError as exc:
            raise ConfigError(
                f"{name}: cannot read the trace to replay: {exc.strerror or exc}"
            ) from exc
    settle(ends.finish())
    unanswered += sum(len(queue) for queue in asked.values())
    if skipped > 10:
        notes.append(f"... and {skipped - 10} more line(s) skipped")
    if unanswered or cut:
        notes.append(
            f"{unanswered + cut} recorded request(s) got no complete reply; the state "
            "machine answers them"
        )
    if orphans:
        notes.append(f"{orphans} recorded reply(s) answer no request before them; not replayed")
    if len(sources) > 1:
        notes.append(
            f"records of several writers ({', '.join(sorted(sources))}): a run recorded by "
            "two of them is replayed twice over"
        )
    if not found:
        raise ConfigError(f"{', '.join(names)}: no recorded request with a reply to replay")
    found.sort(key=lambda pair: pair[0])
    for note in notes:
        log.warning("replay %s: %s", ", ".join(names), note)
    return ReplayBook((a for _, a in found), profile, source=", ".join(names), notes=notes)


def replay_book(
    replay: ReplayBook | str | os.PathLike[str] | Sequence[str | os.PathLike[str]] | None,
    profile: WireProfile,
) -> ReplayBook | None:
    """The book for ``Emulator(replay=...)``: given, loaded from trace path(s), or None.

    A book made for another profile is remade for ``profile`` (the part IDs' places).
    """
    if replay is None:
        return None
    if isinstance(replay, ReplayBook):
        if replay.profile == profile:
            return replay
        return ReplayBook(replay.answers, profile, source=replay.source, notes=replay.notes)
    return load_replay(replay, profile)
