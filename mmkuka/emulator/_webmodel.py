"""What the emulator's web view shows, as JSON-ready data (no I/O, no web library).

:class:`Dashboard` turns the emulator's exchanges and state into the messages the page
and the JSON API send; :mod:`mmkuka.emulator._web` only moves them. Split so, the
cost on the emulator's service path is one list append per exchange (:meth:`add`, an
:attr:`Emulator.listeners <mmkuka.emulator.Emulator.listeners>` callback); the rest
happens in :meth:`tick`, a few times a second, batched, and only formats for pages
when one is open:

* counters per command and status, and latency samples per command (the emulator's
  service time: request complete to reply handed to the socket), for every exchange;
* the wire log: the last :data:`LOG_SIZE` exchanges, formatted (decoded meaning
  included) once each, and at most :data:`TICK_LOG_MAX` per tick: at a higher rate
  the older ones scroll past unseen (counted as ``skipped``);
* the state (open tasks, last results, main view, ...) rebuilt only when
  :attr:`CellState.version <mmkuka.emulator.CellState.version>` moved, the armed
  faults only when they changed.

Thread-safety: every method runs on the emulator's event loop.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import attrs

from mmkuka import __version__
from mmkuka._status import describe
from mmkuka._trace import decode_record, gist, show_bytes
from mmkuka.emulator._cell import Cell, Item
from mmkuka.emulator._faults import FAULT_KINDS, FAULT_OPTIONS, Fault
from mmkuka.emulator._state import PartRecord, TaskView

if TYPE_CHECKING:
    from mmkuka.emulator._server import Emulator, RecordedExchange

__all__ = ["LOG_SIZE", "SAMPLES", "TICK_LOG_MAX", "Dashboard", "fault_json", "record_json"]

LOG_SIZE = 300
"""Exchanges kept for the wire log (two lines each on the page: request and reply)."""
SAMPLES = 120
"""Latency samples kept per command for the chart."""
TICK_LOG_MAX = 150
"""Most new exchanges formatted per tick; more scroll past unseen."""
RECENT = 12
"""Closed tasks listed as "recent" on the page."""

# Faults whose reply the robot cannot use: it gets -99 for them, whatever the status.
_MANGLING = frozenset({"partial", "garbage", "wrong_echo", "oversize"})


def _item_json(item: Item) -> dict[str, Any]:
    made: dict[str, Any] = {
        "name": item.name,
        "nominal": item.nominal,
        "tolerances": list(item.tolerances),
    }
    if item.random is not None:
        made["random"] = {"sigma": item.random.sigma, "mean": item.random.mean}
    else:
        made["deviation"] = item.deviation
    return made


def cell_json(cell: Cell) -> dict[str, Any]:
    """The cell configuration: projects, parts, features, items and tolerances."""
    return {
        "name": cell.name,
        "source": cell.source,
        "projects": list(cell.projects),
        "parts": [
            {
                "part_id": part.part_id,
                "name": part.name,
                "rounds": part.rounds,
                "projects": sorted(part.projects) if part.projects is not None else None,
                "features": [
                    {
                        "index": feature.index,
                        "name": feature.name,
                        "status": feature.status,
                        "items": [_item_json(item) for item in feature.items],
                    }
                    for feature in part.features.values()
                ],
            }
            for part in cell.parts.values()
        ],
    }


def record_json(record: PartRecord) -> dict[str, Any]:
    """A history record as JSON data: the history file's format (``as_dict``)."""
    return record.as_dict()


def _task_json(task: TaskView) -> dict[str, Any]:
    return attrs.asdict(task, recurse=True)  # tuples become JSON lists


_SUMMARY = ("number", "part_id", "name", "sn", "judge", "failed_count", "aborted",
            "abort_reason", "closed_at")  # fmt: skip


def _summary(record: PartRecord) -> dict[str, Any]:
    return {name: getattr(record, name) for name in _SUMMARY}


def fault_json(
    index: int, fault: Fault, seen: int, fired: int, codes: Mapping[str, int]
) -> dict[str, Any]:
    """One armed fault: what, when, the kind's parameters and how often it fired."""
    options: dict[str, Any] = {}
    for name in FAULT_OPTIONS[fault.kind]:
        value = getattr(fault, name)
        options[name] = value.decode("latin-1") if isinstance(value, bytes) else value
    return {
        "index": index,
        "fault": fault.kind,
        "command": fault.command,
        "code": codes.get(fault.command) if fault.command is not None else None,
        "part": fault.part,
        "count": fault.count,
        "after": fault.after,
        "process": fault.process,
        "options": options,
        "seen": seen,
        "fired": fired,
        "left": None if fault.count is None else fault.count - fired,
        "describe": fault.describe(),
    }


class _Entry:
    """One exchange in the wire log, formatted on first use."""

    __slots__ = ("exchange", "json", "seq")

    def __init__(self, seq: int, exchange: RecordedExchange) -> None:
        self.seq = seq
        self.exchange = exchange
        self.json: dict[str, Any] | None = None


class Dashboard:
    """Counters, latency samples, the wire log and the state, for the web view.

    Args:
        emulator: the emulator whose exchanges :meth:`add` receives.
        log_size: exchanges kept for the wire log.
        samples: latency samples kept per command.
    """

    def __init__(
        self, emulator: Emulator, *, log_size: int = LOG_SIZE, samples: int = SAMPLES
    ) -> None:
        self.emulator = emulator
        self._codec = emulator.codec
        self._success = {r: c.success for r, c in emulator.profile.commands.items()}
        self._codes = {r: c.code for r, c in emulator.profile.commands.items()}
        self._pending: list[RecordedExchange] = []
        self._log: collections.deque[_Entry] = collections.deque(maxlen=log_size)
        self._samples_size = samples
        self._records: dict[int, dict[str, Any]] = {}  # task number -> record_json
        self.started_at = time.time()
        self._resets = emulator.state.resets
        self.clear()

    def clear(self) -> None:
        """Forget counters, samples and the log (after an emulator reset)."""
        self._pending.clear()
        self._log.clear()
        self._seq = 0
        self._counts: dict[str, dict[str, int]] = {}
        self._samples: dict[str, collections.deque[tuple[float, float]]] = {}
        self._fresh: dict[str, list[tuple[float, float]]] = {}
        self._version = -1
        self._faults_seen: object = None
        self._connections = -1

    # -- on the service path ------------------------------------------------------

    def add(self, exchange: RecordedExchange) -> None:
        """Take one exchange (the emulator's listener: one append, nothing else)."""
        self._pending.append(exchange)

    # -- a few times a second -----------------------------------------------------

    def reset_seen(self) -> bool:
        """True (once) when the emulator was reset since the last call: counters, log
        and samples are then forgotten, and the pages must resynchronise."""
        resets = self.emulator.state.resets
        if resets == self._resets:
            return False
        self._resets = resets
        self.clear()
        return True

    def tick(self, pages: bool) -> dict[str, Any] | None:
        """Count what arrived; return the update for the pages (``None``: nothing new).

        Args:
            pages: whether a page is open; without one only the counting is done.
        """
        pending, self._pending = self._pending, []
        view: RecordedExchange | None = None
        new: list[_Entry] = []
        for exchange in pending:
            self._seq += 1
            entry = _Entry(self._seq, exchange)
            self._log.append(entry)
            new.append(entry)
            routine = exchange.routine
            key = routine or "other"
            counts = self._counts.setdefault(key, {})
            label = self._label(exchange)
            counts[label] = counts.get(label, 0) + 1
            if exchange.replied_at is not None and routine is not None:
                sample = (exchange.received_at, (exchange.replied_at - exchange.received_at) * 1e3)
                kept = self._samples.get(routine)
                if kept is None:
                    kept = self._samples[routine] = collections.deque(maxlen=self._samples_size)
                kept.append(sample)
                self._fresh.setdefault(routine, []).append(sample)
            if routine == "MSR_View_Piece_Data" and exchange.status == self._success[routine]:
                view = exchange
        if not pages:
            self._fresh.clear()
            return None
        update: dict[str, Any] = {}
        if new:
            shown = new[-TICK_LOG_MAX:]
            update["log"] = [self._entry_json(e) for e in shown]
            if len(new) > len(shown):
                update["skipped"] = len(new) - len(shown)
            update["counters"] = self.counters()
        if self._fresh:
            update["latency"] = {
                r: [[round(t, 3), round(v, 3)] for t, v in s[-self._samples_size :]]
                for r, s in self._fresh.items()
            }
            self._fresh = {}
        state = self.emulator.state
        version = state.version
        if version != self._version:
            self._version = version  # read first: a change while building shows next tick
            update["state"] = self.state_json()
        faults = self.emulator.faults.counts()
        if faults != self._faults_seen:
            self._faults_seen = faults
            update["faults"] = self._faults_json(faults)
        connections = self.emulator.connections
        if connections != self._connections:
            self._connections = connections
            update["connections"] = connections
        if view is not None:
            shown_record = state.main_view
            if shown_record is not None:
                update["view"] = {
                    "record": self._record(shown_record),
                    "conn": view.conn,
                    "at": view.received_at,
                }
        return update or None

    def _label(self, exchange: RecordedExchange) -> str:
        # What the robot got: no reply, a reply it cannot use (-99 on its side), or
        # a status.
        if exchange.reply is None:
            return "no reply"
        if exchange.fault in _MANGLING:
            return exchange.fault
        return str(exchange.status) if exchange.status is not None else "?"

    # -- JSON views ---------------------------------------------------------------

    def counters(self) -> dict[str, Any]:
        """Per command (routine, or ``other`` for undecodable requests): status -> count."""
        return {
            "by_command": {k: dict(v) for k, v in self._counts.items()},
            "total": self._seq,
        }

    def _record(self, record: PartRecord) -> dict[str, Any]:
        made = self._records.get(record.number)
        if made is None or made["closed_at"] != record.closed_at:
            made = self._records[record.number] = record_json(record)
        return made

    def state_json(self) -> dict[str, Any]:
        """Active project, open tasks, last results, main view, recent tasks."""
        state = self.emulator.state
        last = state.last_results
        main = state.main_view
        wanted = {r.number for r in last.values()}
        if main is not None:
            wanted.add(main.number)
        made = {
            "active_project": state.active_project,
            "open_tasks": {str(pid): _task_json(t) for pid, t in state.open_tasks.items()},
            "last_results": {str(pid): self._record(r) for pid, r in last.items()},
            "main_view": self._record(main) if main is not None else None,
            "recent": [_summary(r) for r in state.recent(RECENT)],
        }
        for number in [n for n in self._records if n not in wanted]:
            del self._records[number]  # keep only what the page still shows
        return made

    def _faults_json(self, faults: list[tuple[Fault, int, int]]) -> list[dict[str, Any]]:
        return [
            fault_json(n, fault, seen, fired, self._codes)
            for n, (fault, seen, fired) in enumerate(faults)
        ]

    def faults_json(self) -> list[dict[str, Any]]:
        """The armed faults, in matching order."""
        return self._faults_json(self.emulator.faults.counts())

    def _entry_json(self, entry: _Entry) -> dict[str, Any]:
        made = entry.json
        if made is not None:
            return made
        ex = entry.exchange
        decoded, error, _ = decode_record(self._codec, "request", ex.request)
        request_text = gist(decoded) if decoded is not None else f"not understood: {error}"
        request_ok = decoded is not None
        reply_raw = reply_text = None
        ok = False
        if ex.reply is not None:
            terminator = self.emulator.profile.reply_terminator
            body = ex.reply[: -len(terminator)] if ex.reply.endswith(terminator) else ex.reply
            reply_raw = show_bytes(ex.reply)
            decoded, error, _ = decode_record(self._codec, "reply", body, ex.routine)
            if decoded is not None:
                reply_text = gist(decoded)
                ok = bool(decoded["ok"])
            else:
                reply_text = f"not a valid reply: {error}"
        else:
            reply_text = "no reply" + (f" (fault {ex.fault})" if ex.fault else "")
        made = entry.json = {
            "seq": entry.seq,
            "conn": ex.conn,
            "peer": ex.peer,
            "t": round(ex.received_at, 6),
            "t_reply": round(ex.replied_at, 6) if ex.replied_at is not None else None,
            "ms": (
                round((ex.replied_at - ex.received_at) * 1e3, 3)
                if ex.replied_at is not None
                else None
            ),
            "routine": ex.routine,
            "code": self._codes.get(ex.routine) if ex.routine is not None else None,
            "request": show_bytes(ex.request),
            "request_text": request_text,
            "request_ok": request_ok,
            "reply": reply_raw,
            "reply_text": reply_text,
            "status": ex.status,
            "status_text": describe(ex.status) if ex.status is not None else None,
            "ok": ok and ex.fault is None,
            "fault": ex.fault,
        }
        return made

    def log_json(self, limit: int = LOG_SIZE) -> list[dict[str, Any]]:
        """The newest ``limit`` exchanges of the wire log, oldest first."""
        entries = list(self._log)[-limit:] if limit > 0 else []
        return [self._entry_json(e) for e in entries]

    def latency_json(self) -> dict[str, list[list[float]]]:
        """Per command: the kept ``[time, milliseconds]`` samples, oldest first."""
        return {r: [[round(t, 3), round(v, 3)] for t, v in s] for r, s in self._samples.items()}

    def commands_json(self) -> list[dict[str, Any]]:
        """Every command of the profile: routine, code, success status."""
        return [
            {"routine": r, "code": self._codes[r], "success": self._success[r]} for r in self._codes
        ]

    def snapshot(self, server: Mapping[str, Any]) -> dict[str, Any]:
        """Everything a page needs to draw itself from nothing.

        Args:
            server: facts about the servers (addresses, token policy) to include.
        """
        # Exchanges still pending are not in it: the next update brings them, to
        # this page as to the others.
        emulator = self.emulator
        return {
            "server": {
                **server,
                "version": __version__,
                "started_at": self.started_at,
                "profile": emulator.profile.source,
            },
            "cell": cell_json(emulator.cell),
            "commands": self.commands_json(),
            "fault_kinds": {k: list(FAULT_OPTIONS[k]) for k in FAULT_KINDS},
            "state": self.state_json(),
            "faults": self.faults_json(),
            "connections": emulator.connections,
            "counters": self.counters(),
            "latency": self.latency_json(),
            "log": self.log_json(),
        }
