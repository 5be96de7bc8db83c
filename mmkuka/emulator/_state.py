"""The measurement state machine, as Mech-Metrics behaves (sans-IO, thread-safe).

State is kept per part ID, shared by every connection: the KUKA routines open a new
connection for each command, so nothing may be tied to a connection.

Rules (checked in this order, the first failing one answers):

1. A request that does not decode (wrong field count, a field that breaks its rule,
   unknown command code) is answered ``<code>,8002`` before any state check — by the
   server, this module only sees decoded requests.
2. ``800`` (MSR_SW_PROJ): a Job not in the cell's projects -> 8003 (the active
   project is unchanged); else the project becomes active -> 8105. Switching to a
   *different* project aborts every open task (kept in the history, ``aborted``,
   reason ``"project switched"``): its data belong to the old project. The part ID
   of 800 is not checked (the switch is global).
3. Every other command: no active project -> 8003; the part ID is not configured, or
   not in the active project -> 8004.
4. ``801`` (MSR_Start_Measure): a pinned part name that differs -> 8004 (the request
   is well formed, the part by that name does not exist). Otherwise a task opens ->
   ``8100,<Continuous_Mode>``. **801 while a task is open**: the open task is closed
   as *aborted* (kept in the history with ``aborted=True``, reason ``"restarted by
   801"``, logged as a warning, never judged and never shown by 805) and the new task
   opens; the reply is the normal 8100. Qc_Mode 1 or 2 sets the part's inspection
   mode; any other value keeps the current one (initially 1, full).
5. ``802`` (MSR_Measure_Feature): no open task -> 8005; the part has no such feature
   -> 8006; a feature configured with ``status`` -> that status (nothing recorded);
   else its items are measured and recorded -> 8101. Measuring a feature again in
   the same task replaces its earlier values.
6. ``804`` (MSR_Set_Piece_Info): no open task -> 8005; else the task's SN is set
   (a later 804 overrides) -> 8103.
7. ``803`` (MSR_End_Measure): no open task -> 8005; else the task is judged and
   closed -> ``8102,<Judge>,<FC1>,<FC2>,<FC3>``: ``Failed_Count[n]`` = items beyond
   tolerance n (``abs(deviation) > tol_n``), Judge 1 when ``Failed_Count[1]`` is 0.
   A task with no measured feature is judged 1 with counts 0 (strict mode: 8005,
   see below). The record goes to the
   history under the task's SN at closing time (so 801 with an empty SN, 804 "ert",
   803 stores it as "ert").
8. ``805`` (MSR_View_Piece_Data): no finished (judged, not aborted) part with this SN
   for this part ID -> 8004; else the latest one becomes the "main view" -> 8104
   (strict mode: 8002 while the part ID has an open task, see below).

Strict mode (``strict=True``; off by default): two calls that break the vendor's
calling rules are refused instead of answered as a lenient server would:

* 803 on a task in which no feature was measured (no 802 answered 8101) -> 8005
  (measurement task not started: no measurement ran). The task stays open, nothing
  is judged or stored, so the robot may still measure and end it.
* 805 for a part ID whose task is open -> 8002 (the vendor: 805 "can be sent at any
  point when no measurement is in progress"; it has no "busy" code, and the request
  is not valid at that moment). Checked before the SN is looked up.

Off, 803 on an empty task judges it OK with counts 0 (rule 7) and 805 is answered at
any time (rule 8): what every earlier release did, and what the vendor's manuals
document for well-behaved programs.

Continuous mode: a part with ``rounds = N`` answers Continuous_Mode 1 to the 801 of
rounds 1..N-1 and 0 to round N. A round counts as done when its 803 judges it; an
aborted task does not use up a round (the next 801 repeats it). After round N the
series starts again at round 1.

Measured values: ``nominal + deviation`` for a fixed deviation; for a random one,
``nominal + gauss(mean, sigma)`` from a generator seeded with the cell seed, the item
seed, the part ID, the SN known when 802 runs (``#<task number>`` when the SN is
still empty), the feature, the item name and the round: a rerun gives the same
numbers.
"""

from __future__ import annotations

import collections
import hashlib
import itertools
import logging
import random
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any, TypeVar

import attrs

from mmkuka._checks import check_int, check_real
from mmkuka._status import Status
from mmkuka.emulator._cell import Cell, Item, Part
from mmkuka.protocol._fields import FieldValue
from mmkuka.protocol.codec import Request
from mmkuka.protocol.profile import WireProfile

__all__ = ["CellState", "ItemResult", "PartRecord", "TaskView"]

log = logging.getLogger("mmkuka.emulator.state")

# The first request field of every measurement command is the part ID, whatever its
# KRL spelling (Robot_Id, RobotID, Robot_ID).
PART_ID_PARAM: Mapping[str, str] = {
    "MSR_SW_PROJ": "Robot_Id",
    "MSR_Start_Measure": "RobotID",
    "MSR_Measure_Feature": "RobotID",
    "MSR_End_Measure": "Robot_ID",
    "MSR_Set_Piece_Info": "Robot_Id",
    "MSR_View_Piece_Data": "Robot_Id",
}

Answer = tuple[int, dict[str, FieldValue]]
"""``(status, outputs)`` of one handled request."""
Args = Mapping[str, FieldValue]

_NO_PROJECT = int(Status.PROJECT_NOT_OPEN)
_NO_PART = int(Status.PART_NOT_FOUND)
_NO_TASK = int(Status.TASK_NOT_STARTED)
_NO_FEATURE = int(Status.MSR_NOT_OPEN)
_STRICT_NOTHING_MEASURED = int(Status.TASK_NOT_STARTED)
_STRICT_VIEW_DURING_MEASUREMENT = int(Status.INVALID_PARAMETER)


@attrs.frozen
class ItemResult:
    """One measured item.

    Attributes:
        feature: the Index_Num it belongs to.
        name: the item name.
        nominal: the nominal value.
        value: the measured value, ``nominal + deviation``.
        deviation: how far the value is from the nominal one.
        tolerances: ``(tol1, tol2, tol3)``.
        beyond: how many bands the item is beyond (0..3): 1 means beyond tol1 only.
    """

    feature: int
    name: str
    nominal: float
    value: float
    deviation: float
    tolerances: tuple[float, float, float]
    beyond: int


@attrs.frozen
class PartRecord:
    """A task in the history: a finished (judged) part, or an aborted task.

    Attributes:
        number: the emulator-wide task number (1, 2, ...).
        part_id: the part ID.
        name: the Piece_Name.
        sn: the SN at closing time.
        project: the active project when the task opened.
        qc_mode: the inspection mode in effect (1 full, 2 partial).
        customs: Custom_int1..8 as sent.
        round: the continuous-mode round of this task.
        rounds: the part's rounds.
        continuous_mode: what 801 answered.
        items: every measured item, in measuring order.
        features: the Index_Nums measured, in order (a repeat counts once).
        judge: 1 OK, 0 NG; None for an aborted task.
        failed_count: items beyond tolerance 1, 2, 3.
        aborted: True if the task was closed without 803.
        abort_reason: why it was aborted, or None.
        opened_at: when the task opened (wall clock, ``time.time()``).
        closed_at: when it closed (wall clock).
    """

    number: int
    part_id: int
    name: str
    sn: str
    project: int
    qc_mode: int
    customs: tuple[int, ...]
    round: int
    rounds: int
    continuous_mode: int
    items: tuple[ItemResult, ...]
    features: tuple[int, ...]
    judge: int | None
    failed_count: tuple[int, int, int]
    aborted: bool
    abort_reason: str | None
    opened_at: float
    closed_at: float

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly dict of the record (tuples become lists)."""
        return attrs.asdict(self, recurse=True)

    @classmethod
    def from_dict(cls, data: object) -> PartRecord:
        """The record whose :meth:`as_dict` is ``data`` (e.g. a line of a history file).

        Strict, because the data comes from a file: every key must be present with
        a value of the right type, and no other key may be.

        Raises:
            ValueError: a key is missing or unknown, or a value has the wrong type.
        """
        row = _mapping(data, "record", _RECORD_KEYS)
        items = []
        for n, raw in enumerate(_list(row["items"], "items")):
            item = _mapping(raw, f"items[{n}]", _ITEM_KEYS)
            items.append(
                ItemResult(
                    feature=_int(item["feature"], "feature"),
                    name=_str(item["name"], "name"),
                    nominal=_float(item["nominal"], "nominal"),
                    value=_float(item["value"], "value"),
                    deviation=_float(item["deviation"], "deviation"),
                    tolerances=_floats3(item["tolerances"], "tolerances"),
                    beyond=_int(item["beyond"], "beyond"),
                )
            )
        judge, reason = row["judge"], row["abort_reason"]
        counts = tuple(_int(v, "failed_count") for v in _list(row["failed_count"], "failed_count"))
        if len(counts) != 3:
            raise ValueError("failed_count must hold 3 integers")
        aborted = row["aborted"]
        if not isinstance(aborted, bool):
            raise ValueError(f"aborted must be true or false, not {aborted!r}")
        return cls(
            number=_int(row["number"], "number"),
            part_id=_int(row["part_id"], "part_id"),
            name=_str(row["name"], "name"),
            sn=_str(row["sn"], "sn"),
            project=_int(row["project"], "project"),
            qc_mode=_int(row["qc_mode"], "qc_mode"),
            customs=tuple(_int(v, "customs") for v in _list(row["customs"], "customs")),
            round=_int(row["round"], "round"),
            rounds=_int(row["rounds"], "rounds"),
            continuous_mode=_int(row["continuous_mode"], "continuous_mode"),
            items=tuple(items),
            features=tuple(_int(v, "features") for v in _list(row["features"], "features")),
            judge=None if judge is None else _int(judge, "judge"),
            failed_count=(counts[0], counts[1], counts[2]),
            aborted=aborted,
            abort_reason=None if reason is None else _str(reason, "abort_reason"),
            opened_at=_float(row["opened_at"], "opened_at"),
            closed_at=_float(row["closed_at"], "closed_at"),
        )


@attrs.frozen
class TaskView:
    """A snapshot of an open task (see :attr:`CellState.open_tasks`).

    ``customs`` (Custom_int1..8 as sent) and ``continuous_mode`` (what 801 answered)
    come last, with defaults, so that positional construction keeps working.
    """

    number: int
    part_id: int
    name: str
    sn: str
    project: int
    qc_mode: int
    round: int
    items: tuple[ItemResult, ...]
    features: tuple[int, ...]
    customs: tuple[int, ...] = ()
    continuous_mode: int = 0


@attrs.define
class _Task:
    number: int
    part: Part
    name: str
    sn: str
    project: int
    qc_mode: int
    customs: tuple[int, ...]
    round: int
    continuous_mode: int
    opened_at: float
    # (feature, item name) -> result; dicts keep insertion order, re-measuring replaces.
    items: dict[tuple[int, str], ItemResult] = attrs.field(factory=dict)
    features: dict[int, None] = attrs.field(factory=dict)

    def view(self) -> TaskView:
        return TaskView(
            self.number,
            self.part.part_id,
            self.name,
            self.sn,
            self.project,
            self.qc_mode,
            self.round,
            tuple(self.items.values()),
            tuple(self.features),
            self.customs,
            self.continuous_mode,
        )

    def record(
        self, judge: int | None, counts: tuple[int, int, int], reason: str | None
    ) -> PartRecord:
        return PartRecord(
            number=self.number,
            part_id=self.part.part_id,
            name=_shared(self.name),
            sn=self.sn,
            project=self.project,
            qc_mode=self.qc_mode,
            customs=_shared(self.customs),
            round=self.round,
            rounds=self.part.rounds,
            continuous_mode=self.continuous_mode,
            items=_shared(tuple(self.items.values()), by_identity=True),
            features=_shared(tuple(self.features)),
            judge=judge,
            failed_count=_shared(counts),
            aborted=reason is not None,
            abort_reason=reason,
            opened_at=self.opened_at,
            closed_at=time.time(),
        )


_SHARED_MAX = 4096
_SHARED: dict[Any, Any] = {}
_T = TypeVar("_T", str, tuple[Any, ...])


def _shared(value: _T, *, by_identity: bool = False) -> _T:
    """One object for equal names and tuples across history records (memory: a cell
    measures the same few combinations over and over). ``by_identity``: a tuple of
    items, told apart by the identity of its items (shared too, see
    ``CellState._measure``) so that no item is hashed. Bounded; forgotten at once
    when full."""
    key: Any = (tuple, *map(id, value)) if by_identity else value
    known = _SHARED.get(key)
    if known is not None and known == value:
        return known  # type: ignore[no-any-return]
    if len(_SHARED) >= _SHARED_MAX:
        _SHARED.clear()
    _SHARED[key] = value
    return value


def _beyond(item: Item, deviation: float) -> int:
    size = abs(deviation)
    return sum(1 for tol in item.tolerances if size > tol)


def _result(feature: int, item: Item, deviation: float) -> ItemResult:
    return ItemResult(
        feature,
        item.name,
        item.nominal,
        item.nominal + deviation,
        deviation,
        item.tolerances,
        _beyond(item, deviation),
    )


def _rng(*parts: object) -> random.Random:
    # A string seed hashed with SHA-256: stable across processes and Python versions,
    # unlike hash(), which is salted per process.
    digest = hashlib.sha256("|".join(map(str, parts)).encode("utf-8")).digest()
    return random.Random(int.from_bytes(digest[:8], "big"))


# -- checks for PartRecord.from_dict ---------------------------------------------------


def _mapping(value: object, what: str, keys: frozenset[str]) -> Mapping[str, object]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{what} must be an object, not {type(value).__name__}")
    missing = sorted(keys - value.keys())
    unknown = sorted(str(k) for k in value.keys() - keys)
    if missing or unknown:
        raise ValueError(f"{what}: missing keys {missing}, unknown keys {unknown}")
    return value


def _list(value: object, what: str) -> list[object]:
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{what} must be a list, not {type(value).__name__}")
    return list(value)


def _int(value: object, what: str) -> int:
    return check_int(what, value, -(2**63), 2**63 - 1, "must be an integer")


def _float(value: object, what: str) -> float:
    return check_real(what, value)


def _str(value: object, what: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string, not {value!r}")
    return value


def _floats3(value: object, what: str) -> tuple[float, float, float]:
    values = [_float(v, what) for v in _list(value, what)]
    if len(values) != 3:
        raise ValueError(f"{what} must hold 3 numbers")
    return values[0], values[1], values[2]


class CellState:
    """The live state of an emulated cell; every method is thread-safe.

    Args:
        cell: the cell configuration.
        profile: the wire profile (its success codes are the ones answered).
        max_history: most records kept; the oldest are dropped beyond it, so a long
            run cannot grow memory without bound.
        strict: strict mode (see the module docstring); ``None`` takes the cell's.
    """

    def __init__(
        self,
        cell: Cell,
        profile: WireProfile,
        *,
        max_history: int = 100_000,
        strict: bool | None = None,
    ) -> None:
        if max_history < 1:
            raise ValueError(f"max_history={max_history!r} must be >= 1")
        if strict is not None and not isinstance(strict, bool):
            raise ValueError(f"strict={strict!r} must be True, False or None (the cell's)")
        self.cell = cell
        self.strict: bool = cell.strict if strict is None else strict
        """Whether strict mode is on (see the module docstring)."""
        self._success = {r: c.success for r, c in profile.commands.items()}
        self._success_measure = self._success.get("MSR_Measure_Feature", 0)
        self._max_history = max_history
        self._lock = threading.RLock()
        # (part ID, Index_Num) -> the results of its items with a fixed deviation, and
        # when no item has a random one, the ((feature, item name), result) pairs a
        # measurement stores (made once, stored with one dict update)
        self._fixed: dict[
            tuple[int, int],
            tuple[tuple[ItemResult, ...], tuple[tuple[tuple[int, str], ItemResult], ...] | None],
        ] = {}
        self.sink: Callable[[PartRecord], None] | None = None
        """Called with every record as it enters the history, under the state lock and
        before the reply is encoded (the emulator's history file appends it here, so a
        reply means the record is on disk)."""
        self._resets = -1  # reset() below makes it 0
        self._version = 0
        self.reset()

    def reset(self) -> None:
        """Back to the state at start: active project of the cell, no task, no history."""
        with self._lock:
            self._active: int | None = self.cell.active_project
            self._tasks: dict[int, _Task] = {}
            self._history: collections.deque[PartRecord] = collections.deque()
            self._finished: dict[tuple[int, str], PartRecord] = {}  # for 805
            self._done_rounds: dict[int, int] = {}
            self._qc: dict[int, int] = {}
            self._numbers = 0
            self._main_view: PartRecord | None = None
            self._last: dict[int, PartRecord] = {}  # part ID -> last judged record
            self._resets += 1
            self._version += 1

    # -- inspection -------------------------------------------------------------------

    @property
    def lock(self) -> threading.RLock:
        """The lock every state change holds (reentrant)."""
        return self._lock

    @property
    def active_project(self) -> int | None:
        """The active project, or None."""
        with self._lock:
            return self._active

    @property
    def history(self) -> list[PartRecord]:
        """Every closed task (finished or aborted), oldest first."""
        with self._lock:
            return list(self._history)

    @property
    def open_tasks(self) -> dict[int, TaskView]:
        """Part ID -> snapshot of its open task."""
        with self._lock:
            return {pid: task.view() for pid, task in self._tasks.items()}

    @property
    def main_view(self) -> PartRecord | None:
        """The part last selected by 805, or None."""
        with self._lock:
            return self._main_view

    @property
    def last_results(self) -> dict[int, PartRecord]:
        """Part ID -> its last judged (not aborted) task, as long as the state lives.

        Kept apart from the history, so a part's last result stays known after
        ``max_history`` dropped it; :meth:`reset` forgets it.
        """
        with self._lock:
            return dict(self._last)

    @property
    def version(self) -> int:
        """A number that grows at every request handled and every reset or restore.

        A reader that polls (the web view) compares it with the last one it saw
        instead of copying the state to find out whether anything changed.
        """
        return self._version

    @property
    def resets(self) -> int:
        """How many times :meth:`reset` ran since the state was made."""
        return self._resets

    def recent(self, count: int) -> list[PartRecord]:
        """The ``count`` newest records of the history, newest first (no full copy)."""
        with self._lock:
            return list(itertools.islice(reversed(self._history), max(0, count)))

    def find(self, sn: str, part_id: int | None = None, limit: int = 50) -> list[PartRecord]:
        """Closed tasks whose SN contains ``sn`` (any case), newest first.

        Args:
            sn: the text to look for; empty matches every record.
            part_id: only this part ID, or None for every part.
            limit: most records returned.
        """
        needle = sn.casefold()
        found: list[PartRecord] = []
        with self._lock:
            for record in reversed(self._history):
                if len(found) >= limit:
                    break
                if part_id is not None and record.part_id != part_id:
                    continue
                if needle in record.sn.casefold():
                    found.append(record)
        return found

    # -- the protocol -----------------------------------------------------------------

    def handle(self, request: Request) -> Answer:
        """Apply one decoded measurement request (800..805).

        Returns:
            ``(status, outputs)``; outputs matter only for a success status.

        Raises:
            KeyError: ``request`` is not a measurement command (701 is handled by the
                calibration driver).
        """
        routine = request.routine
        args = request.args
        if routine == "MSR_SW_PROJ":
            with self._lock:
                self._version += 1
                return self._switch_project(int(args["Job"]))
        handler = _HANDLERS[routine]
        lock = self._lock
        lock.acquire()  # not `with`: half the cost on Python 3.11 (every request passes here)
        try:
            self._version += 1
            if self._active is None:
                return _NO_PROJECT, {}
            part = self.cell.parts.get(int(args[PART_ID_PARAM[routine]]))
            # part.in_project(self._active), inline (every request passes here)
            if part is None or (part.projects is not None and self._active not in part.projects):
                return _NO_PART, {}
            return handler(self, part, args)
        finally:
            lock.release()

    def _ok(self, routine: str, outputs: dict[str, FieldValue] | None = None) -> Answer:
        return self._success[routine], outputs or {}

    def _switch_project(self, job: int) -> Answer:
        if job not in self.cell.projects:
            return _NO_PROJECT, {}
        if job != self._active:
            for part_id in list(self._tasks):
                self._abort(part_id, "project switched")
            log.info("project %s is now active (was %s)", job, self._active)
            self._active = job
        return self._ok("MSR_SW_PROJ")

    def abort_tasks(self, reason: str, part_id: int | None = None) -> list[PartRecord]:
        """Close open tasks without judging them, as a project switch does.

        Each one goes to the history as aborted with ``reason`` (logged as a warning);
        the part's next 801 starts afresh and the round is not used up.

        Args:
            reason: why (kept in the record's ``abort_reason``).
            part_id: only this part's task, or None for every open task.

        Returns:
            The aborted records (empty if no such task was open).
        """
        with self._lock:
            self._version += 1
            ids = list(self._tasks) if part_id is None else [part_id]
            return [self._abort(pid, reason) for pid in ids if pid in self._tasks]

    def _abort(self, part_id: int, reason: str) -> PartRecord:
        task = self._tasks.pop(part_id)
        record = task.record(None, (0, 0, 0), reason)
        log.warning(
            "part %d: open task #%d (name %r, SN %r, %d item(s)) aborted: %s; kept in the history",
            part_id,
            task.number,
            task.name,
            task.sn,
            len(task.items),
            reason,
        )
        self._store(record)
        return record

    def restore(self, records: Iterable[PartRecord]) -> None:
        """Start from a saved history (oldest first), as after an emulator restart.

        Replaces the history with the last ``max_history`` of ``records`` and rebuilds
        what depends on it: the parts 805 finds, the task numbering (new tasks get
        numbers after the highest restored one), each part's continuous-mode round
        and inspection mode. Open tasks and the active project are left as they are:
        they are not part of the history. :attr:`sink` is not called.
        """
        with self._lock:
            self._version += 1
            self._history.clear()
            self._finished.clear()
            self._last.clear()
            for record in records:
                self._keep(record)
                self._numbers = max(self._numbers, record.number)
                self._qc[record.part_id] = record.qc_mode
                if record.aborted:
                    continue  # an aborted task does not use up a round
                if record.round >= record.rounds:
                    self._done_rounds.pop(record.part_id, None)
                else:
                    self._done_rounds[record.part_id] = record.round

    def _store(self, record: PartRecord) -> None:
        self._keep(record)
        sink = self.sink
        if sink is not None:
            sink(record)

    def _keep(self, record: PartRecord) -> None:
        if len(self._history) >= self._max_history:
            old = self._history.popleft()
            key = (old.part_id, old.sn)
            if self._finished.get(key) is old:
                del self._finished[key]
        self._history.append(record)
        if not record.aborted:
            self._last[record.part_id] = record
            if record.sn:
                self._finished[(record.part_id, record.sn)] = record

    def _start(self, part: Part, args: Args) -> Answer:
        name = str(args["Piece_Name"])
        if part.name is not None and name != part.name:
            log.info(
                "part %d: 801 name %r differs from the pinned %r -> 8004",
                part.part_id,
                name,
                part.name,
            )
            return _NO_PART, {}
        if part.part_id in self._tasks:
            self._abort(part.part_id, "restarted by 801")
        qc = int(args["Qc_Mode"])
        if qc in (1, 2):
            self._qc[part.part_id] = qc
        round_ = self._done_rounds.get(part.part_id, 0) + 1
        continuous = 1 if round_ < part.rounds else 0
        self._numbers += 1
        assert self._active is not None  # checked by handle()
        self._tasks[part.part_id] = _Task(
            number=self._numbers,
            part=part,
            name=name,
            sn=str(args["Piece_SN"]),
            project=self._active,
            qc_mode=self._qc.get(part.part_id, 1),
            customs=tuple(int(args[f"Custom_int{i}"]) for i in range(1, 9)),
            round=round_,
            continuous_mode=continuous,
            opened_at=time.time(),
        )
        return self._ok("MSR_Start_Measure", {"MSR_Continuous_Mode": continuous})

    def _measure(self, part: Part, args: Args) -> Answer:
        task = self._tasks.get(part.part_id)
        if task is None:
            return _NO_TASK, {}
        index = int(args["Index_Num"])
        feature = part.features.get(index)
        if feature is None:
            return _NO_FEATURE, {}
        if feature.status is not None:
            return feature.status, {}
        made = self._fixed.get((part.part_id, index))
        if made is None:  # the results of fixed deviations, made once (CPU and memory)
            fixed = tuple(_result(index, item, item.deviation) for item in feature.items)
            pairs = None
            if all(item.random is None for item in feature.items):
                pairs = tuple(
                    ((index, item.name), result)
                    for item, result in zip(feature.items, fixed, strict=True)
                )
            made = self._fixed[(part.part_id, index)] = (fixed, pairs)
        fixed, pairs = made
        if pairs is not None:  # no random deviation: the same results every time
            task.items.update(pairs)
            task.features[index] = None
            return self._success_measure, {}
        for item, result in zip(feature.items, fixed, strict=True):
            if item.random is not None:
                rng = _rng(
                    self.cell.seed,
                    item.random.seed,
                    part.part_id,
                    task.sn or f"#{task.number}",
                    index,
                    item.name,
                    task.round,
                )
                result = _result(index, item, rng.gauss(item.random.mean, item.random.sigma))
            task.items[(index, item.name)] = result
        task.features[index] = None
        return self._ok("MSR_Measure_Feature")

    def _set_sn(self, part: Part, args: Args) -> Answer:
        task = self._tasks.get(part.part_id)
        if task is None:
            return _NO_TASK, {}
        task.sn = str(args["Piece_Sn"])
        return self._ok("MSR_Set_Piece_Info")

    def _end(self, part: Part, args: Args) -> Answer:
        task = self._tasks.get(part.part_id)
        if task is None:
            return _NO_TASK, {}
        if self.strict and not task.features:
            # Left open: the robot may still measure and end it.
            log.info("part %d: strict: 803 with no feature measured -> 8005", part.part_id)
            return _STRICT_NOTHING_MEASURED, {}
        del self._tasks[part.part_id]
        beyond = [r.beyond for r in task.items.values()]
        fc1, fc2, fc3 = (sum(1 for b in beyond if b >= n) for n in (1, 2, 3))
        judge = 1 if fc1 == 0 else 0
        self._store(task.record(judge, (fc1, fc2, fc3), None))
        if task.round >= part.rounds:
            self._done_rounds.pop(part.part_id, None)  # the series starts again
        else:
            self._done_rounds[part.part_id] = task.round
        outputs: dict[str, FieldValue] = {
            "Judge": judge,
            "Failed_Count1": fc1,
            "Failed_Count2": fc2,
            "Failed_Count3": fc3,
        }
        return self._ok("MSR_End_Measure", outputs)

    def _view(self, part: Part, args: Args) -> Answer:
        if self.strict and part.part_id in self._tasks:
            log.info("part %d: strict: 805 during a measurement -> 8002", part.part_id)
            return _STRICT_VIEW_DURING_MEASUREMENT, {}
        record = self._finished.get((part.part_id, str(args["Piece_Sn"])))
        if record is None:
            return _NO_PART, {}
        self._main_view = record
        return self._ok("MSR_View_Piece_Data")


_RECORD_KEYS = frozenset(f.name for f in attrs.fields(PartRecord))
_ITEM_KEYS = frozenset(f.name for f in attrs.fields(ItemResult))

_Handler = Callable[[CellState, Part, Args], Answer]

# MSR_SW_PROJ is not here: it has no part check (see CellState.handle).
_HANDLERS: Mapping[str, _Handler] = {
    "MSR_Start_Measure": CellState._start,
    "MSR_Measure_Feature": CellState._measure,
    "MSR_End_Measure": CellState._end,
    "MSR_Set_Piece_Info": CellState._set_sn,
    "MSR_View_Piece_Data": CellState._view,
}
