"""Issue 6 item 8: nothing lost — disconnects at any point, concurrent parts, history file.

* A client that disconnects (close, reset, half-close) right after sending any command
  of the cycle loses nothing: the command is executed exactly once. One that
  disconnects in the middle of a line changes nothing. A pipelined cycle cut off by a
  reset while the emulator is busy is executed whole, in order.
* 99 parts measured at once, with distinct SNs and seeded random deviations, never mix
  data: each history entry equals the one a sequential, sans-IO run produces.
* ``history_file``/``--history``: one fsynced line per closed task, restored at start
  (805 works after a restart), a cut last line ignored with a warning, corrupt files
  refused untouched, bounded by ``max_history``, and a ``kill -9`` in the middle of a
  stream of finished parts leaves only whole records, every acknowledged part among them.

127.0.0.1 only; every wait is a bounded poll; every server and subprocess is stopped in
a ``finally``.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import queue
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import attrs
import pytest
from netutil import wait_for

from mmkuka._errors import ConfigError
from mmkuka._trace import read_trace
from mmkuka.emulator import CellState, Emulator, PartRecord, cell_from_mapping
from mmkuka.emulator import _history as history
from mmkuka.emulator._history import HistoryFile, record_line
from mmkuka.protocol.codec import WireCodec
from mmkuka.protocol.profile import DEFAULT_PROFILE

HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[2]
LINGER_0 = struct.pack("ii", 1, 0)  # close() then sends RST instead of FIN

# The seed's cycle for part ID 1 of the default cell, and the exact replies.
CYCLE: list[tuple[bytes, bytes]] = [
    (b"800,1,1", b"800,8105"),
    (b"801,1,zcl,,1,10,20,30,40,50,60,70,80", b"801,8100,0"),
    (b"802,1,1", b"802,8101"),
    (b"802,1,2", b"802,8101"),
    (b"802,1,3", b"802,8101"),
    (b"804,1,ert", b"804,8103"),
    (b"803,1", b"803,8102,1,0,0,0"),
    (b"805,1,ert", b"805,8104"),
]


# -- helpers ---------------------------------------------------------------------------


def read_line(sock: socket.socket) -> bytes:
    got = b""
    while not got.endswith(b"\r\n"):
        chunk = sock.recv(4096)
        assert chunk, f"closed after {got!r}"
        got += chunk
    return got[:-2]


def ask(port: int, line: bytes) -> bytes:
    """One request on its own connection (KUKA style); the reply without CR LF."""
    with socket.create_connection((HOST, port), timeout=10) as sock:
        sock.sendall(line + b"\r\n")
        return read_line(sock)


def abandon(port: int, data: bytes, how: str) -> socket.socket | None:
    """Send ``data`` and leave without reading: ``close`` (FIN), ``reset`` (RST) or
    ``half`` (shut the write side; the socket is returned, still open)."""
    sock = socket.create_connection((HOST, port), timeout=10)
    if how == "reset":
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, LINGER_0)
    sock.sendall(data)
    if how == "half":
        sock.shutdown(socket.SHUT_WR)
        return sock
    sock.close()
    return None


def essence(record: PartRecord) -> PartRecord:
    """The record without what differs between runs (task number, times)."""
    return attrs.evolve(record, number=0, opened_at=0.0, closed_at=0.0)


def snapshot(emulator: Emulator) -> tuple[Any, ...]:
    return (emulator.history, emulator.open_tasks, emulator.active_project, emulator.main_view)


@pytest.fixture(scope="module")
def reference() -> PartRecord:
    """The record a clean run of CYCLE leaves."""
    with Emulator(host=HOST) as emulator:
        for line, reply in CYCLE:
            assert ask(emulator.port, line) == reply
        (record,) = emulator.history
        assert emulator.main_view == record
        return essence(record)


def assert_cycle_done(emulator: Emulator, reference: PartRecord) -> None:
    """Exactly one part in the history, equal to the clean run's; nothing left open."""
    assert wait_for(lambda: emulator.connections == 0)
    (record,) = emulator.history
    assert essence(record) == reference
    assert emulator.open_tasks == {}
    assert emulator.main_view == record
    assert [x.request for x in emulator.exchanges] == [line for line, _ in CYCLE]


# -- disconnect at any point of the cycle ----------------------------------------------

STEPS = [line.split(b",")[0].decode() + f"#{i}" for i, (line, _) in enumerate(CYCLE)]


@pytest.mark.parametrize("how", ["close", "reset", "half"])
@pytest.mark.parametrize("step", range(len(CYCLE)), ids=STEPS)
@pytest.mark.slow
def test_disconnect_right_after_sending_loses_nothing(
    step: int, how: str, reference: PartRecord
) -> None:
    held: list[socket.socket] = []
    try:
        with Emulator(host=HOST) as emulator:
            for i, (line, reply) in enumerate(CYCLE):
                if i != step:
                    assert ask(emulator.port, line) == reply
                    continue
                sock = abandon(emulator.port, line + b"\r\n", how)
                if sock is not None:
                    held.append(sock)
                # Executed although nobody reads the reply (a lost request would
                # never show up here).
                assert wait_for(lambda n=i + 1: len(emulator.exchanges) == n)  # type: ignore[misc]
            assert_cycle_done(emulator, reference)
    finally:
        for sock in held:
            sock.close()


def closes(trace: Path) -> int:
    """Connections the emulator has finished with (its trace's ``close`` events)."""
    return sum(1 for r in read_trace(trace) if r["dir"] == "close") if trace.exists() else 0


@pytest.mark.parametrize("how", ["close", "reset"])
@pytest.mark.parametrize("step", range(len(CYCLE)), ids=STEPS)
@pytest.mark.slow
def test_disconnect_in_the_middle_of_a_line_changes_nothing(
    step: int, how: str, reference: PartRecord, tmp_path: Path
) -> None:
    trace = tmp_path / "trace.jsonl"
    with Emulator(host=HOST, log=trace) as emulator:
        for i, (line, reply) in enumerate(CYCLE):
            if i == step:
                before = snapshot(emulator)
                abandon(emulator.port, line[: len(line) // 2 + 1], how)
                # The emulator has read the half line and seen the client go.
                assert wait_for(lambda n=i + 1: closes(trace) == n)  # type: ignore[misc]
                assert snapshot(emulator) == before  # the cut request did nothing
                assert len(emulator.exchanges) == i
            assert ask(emulator.port, line) == reply  # sent again, whole: done once
        assert_cycle_done(emulator, reference)


@pytest.mark.parametrize("how", ["close", "reset"])
@pytest.mark.slow
def test_pipelined_cycle_cut_off_while_the_emulator_is_busy_is_executed_whole(
    how: str, reference: PartRecord
) -> None:
    lines = [line + b"\r\n" for line, _ in CYCLE]
    with Emulator(host=HOST) as emulator:
        # 801 is processed, then its reply waits 0.5 s: the rest of the cycle arrives
        # meanwhile, and then the client is gone (FIN, or RST).
        emulator.inject("MSR_Start_Measure", "delay", seconds=0.5, count=1)
        sock = socket.create_connection((HOST, emulator.port), timeout=10)
        if how == "reset":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, LINGER_0)
        try:
            sock.sendall(b"".join(lines[:2]))
            assert read_line(sock) == b"800,8105"
            assert wait_for(lambda: len(emulator.exchanges) >= 1)
            time.sleep(0.1)  # the emulator sits in the 801 delay now
            sock.sendall(b"".join(lines[2:]))
            time.sleep(0.1)
        finally:
            sock.close()
        assert wait_for(lambda: len(emulator.exchanges) == len(CYCLE)), emulator.exchanges
        assert_cycle_done(emulator, reference)


# -- concurrent parts never mix --------------------------------------------------------

PARTS = range(1, 100)


def _random_cell() -> Any:
    def items(feature: int) -> list[dict[str, Any]]:
        return [
            {
                "name": f"f{feature}i{n}",
                "nominal": 10.0 * n,
                "tol1": 0.05,
                "tol2": 0.1,
                "tol3": 0.2,
                "random": {"sigma": 0.06, "seed": 100 * feature + n},
            }
            for n in range(3)
        ]

    parts = {
        str(p): {"features": {"1": {"items": items(1)}, "2": {"items": items(2)}}} for p in PARTS
    }
    return cell_from_mapping({"seed": 11, "projects": [1], "parts": parts}, source="99-random")


def _lines(p: int) -> list[bytes]:
    return [
        b"801,%d,P%d,A%d,1,%d,0,0,0,0,0,0,%d" % (p, p, p, p, 1000 + p),
        b"802,%d,1" % p,
        b"802,%d,2" % p,
        b"804,%d,B%d" % (p, p),
        b"803,%d" % p,
        b"805,%d,B%d" % (p, p),
    ]


@pytest.mark.slow
def test_99_concurrent_parts_with_random_deviations_never_mix() -> None:
    cell = _random_cell()
    # What each part must come out as: the same requests, one part after the other,
    # straight into the state machine (no sockets, no concurrency).
    state = CellState(cell, DEFAULT_PROFILE)
    codec = WireCodec(DEFAULT_PROFILE)
    for p in PARTS:
        for line in _lines(p):
            state.handle(codec.decode_request(line))
    expected = {r.sn: essence(r) for r in state.history}
    assert len(expected) == len(PARTS)
    judges = {r.judge for r in expected.values()}
    assert judges == {0, 1}, "the seeded deviations should give both OK and NG parts"

    results: dict[int, Any] = {}

    def robot(port: int, p: int, barrier: threading.Barrier, emulator: Emulator) -> None:
        try:
            barrier.wait(timeout=30)
            replies = {}
            for line in _lines(p):
                if line.startswith(b"803") and p % 3:
                    # Two thirds of the robots vanish right after sending 803 (close or
                    # reset), then wait until the task is closed, as a retry would.
                    abandon(port, line + b"\r\n", "reset" if p % 3 == 1 else "close")
                    assert wait_for(lambda: p not in emulator.open_tasks)
                    continue
                replies[line[:3]] = ask(port, line)
            results[p] = replies
        except Exception as exc:  # reported by the main thread
            results[p] = exc

    with Emulator(cell, host=HOST) as emulator:
        barrier = threading.Barrier(len(PARTS))
        threads = [
            threading.Thread(target=robot, args=(emulator.port, p, barrier, emulator))
            for p in PARTS
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=60)
        assert not any(t.is_alive() for t in threads)
        errors = {p: r for p, r in results.items() if isinstance(r, Exception)}
        assert errors == {}
        history = emulator.history
        assert emulator.open_tasks == {}
    assert len(history) == len(PARTS)
    assert len({r.number for r in history}) == len(PARTS)  # task numbers unique
    got = {r.sn: essence(r) for r in history}
    assert got == expected  # every entry its own SN, part ID, customs and values
    for p in PARTS:
        record = got[f"B{p}"]
        assert (record.part_id, record.name, record.customs[0], record.customs[7]) == (
            p, f"P{p}", p, 1000 + p,
        )  # fmt: skip
        replies = results[p]
        assert replies[b"805"] == b"805,8104"
        if b"803" in replies:  # the robots that read their 803 reply
            judge = b"803,8102,%d,%d,%d,%d" % (record.judge or 0, *record.failed_count)
            assert replies[b"803"] == judge


# -- the history file ------------------------------------------------------------------


def finish(port: int, p: int, sn: str) -> bytes:
    """801 (with the SN), 802 feature 1, 803: one finished part; returns the 803 reply."""
    assert ask(port, f"801,{p},part,{sn},1,0,0,0,0,0,0,0,{p}".encode()) == b"801,8100,0"
    assert ask(port, f"802,{p},1".encode()) == b"802,8101"
    return ask(port, f"803,{p}".encode())


def file_records(path: Path) -> list[PartRecord]:
    """Every line of the file, each of which must be a whole record."""
    data = path.read_bytes()
    assert data == b"" or data.endswith(b"\n")
    return [PartRecord.from_dict(json.loads(line)) for line in data.splitlines()]


def test_history_survives_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "history.jsonl"
    with Emulator(host=HOST, history_file=path) as emulator:
        assert finish(emulator.port, 1, "S1") == b"803,8102,1,0,0,0"
        # An aborted task (801 again while one is open) is history too.
        assert ask(emulator.port, b"801,2,part,X,1,0,0,0,0,0,0,0,0") == b"801,8100,0"
        assert ask(emulator.port, b"801,2,part,S2,1,0,0,0,0,0,0,0,0") == b"801,8100,0"
        assert ask(emulator.port, b"803,2") == b"803,8102,1,0,0,0"
        before = emulator.history
        assert [r.aborted for r in before] == [False, True, False]
        # One line per closed task, in order, each exactly the record in memory.
        assert file_records(path) == before
        assert path.read_bytes() == b"".join(record_line(r) for r in before)
    with Emulator(host=HOST, history_file=path) as emulator:
        assert emulator.history == before  # floats and all, exactly
        assert ask(emulator.port, b"805,1,S1") == b"805,8104"  # finished before the restart
        assert ask(emulator.port, b"805,2,S2") == b"805,8104"
        assert ask(emulator.port, b"805,2,X") == b"805,8004"  # aborted: never shown
        assert finish(emulator.port, 1, "S3") == b"803,8102,1,0,0,0"
        new = emulator.history[-1]
        assert new.number > max(r.number for r in before)  # numbering continues
        assert file_records(path) == [*before, new]


def test_restart_keeps_the_continuous_round_and_the_inspection_mode(tmp_path: Path) -> None:
    path = tmp_path / "history.jsonl"
    cell = cell_from_mapping({"parts": {"1": {"rounds": 2}}})
    with Emulator(cell, host=HOST, history_file=path) as emulator:
        # Round 1 of 2 (continuous 1), Qc_Mode 2: partial inspection from now on.
        assert ask(emulator.port, b"801,1,p,R1,2,0,0,0,0,0,0,0,0") == b"801,8100,1"
        assert ask(emulator.port, b"803,1") == b"803,8102,1,0,0,0"
    with Emulator(cell, host=HOST, history_file=path) as emulator:
        # Round 2 of 2 (continuous 0: the last), Qc_Mode 0 keeps the partial mode.
        assert ask(emulator.port, b"801,1,p,R2,0,0,0,0,0,0,0,0,0") == b"801,8100,0"
        assert emulator.open_tasks[1].round == 2 and emulator.open_tasks[1].qc_mode == 2


class OsSpy:
    """Stands in for ``os`` in :mod:`mmkuka.emulator._history` only; overrides by name."""

    def __init__(self, **overrides: Callable[..., Any]) -> None:
        self.__dict__.update(overrides)

    def __getattr__(self, name: str) -> Any:
        return getattr(os, name)


def test_each_record_is_one_write_then_fsync_before_the_reply(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[tuple[str, Any]] = []

    def write(fd: int, data: Any) -> int:
        calls.append(("write", bytes(data)))
        return os.write(fd, data)

    def fsync(fd: int) -> None:
        calls.append(("fsync", None))
        os.fsync(fd)

    path = tmp_path / "history.jsonl"
    with Emulator(host=HOST, history_file=path) as emulator:
        monkeypatch.setattr(history, "os", OsSpy(write=write, fsync=fsync))
        assert finish(emulator.port, 1, "ONE") == b"803,8102,1,0,0,0"
        # By the time the reply arrived, the line was written whole and fsynced.
        assert calls == [("write", record_line(emulator.history[0])), ("fsync", None)]
        assert calls[0][1].endswith(b"\n") and calls[0][1].count(b"\n") == 1


CUT_TAILS = {
    "record-start": lambda line: line[:37],  # a kill during the write
    "nul-filled": lambda line: b"\x00" * 64,  # a power cut: allocated, never written
    "all-but-the-line-end": lambda line: line[:-1],  # the record is whole: kept
}


@pytest.mark.parametrize("kind", CUT_TAILS)
def test_a_cut_last_line_is_ignored_with_a_warning_and_cut_off(
    kind: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "history.jsonl"
    with Emulator(host=HOST, history_file=path) as emulator:
        for n in range(3):
            finish(emulator.port, 1, f"S{n}")
        records = emulator.history
    lines = [record_line(r) for r in records]
    path.write_bytes(lines[0] + lines[1] + CUT_TAILS[kind](lines[2]))
    kept = 3 if kind == "all-but-the-line-end" else 2
    with caplog.at_level(logging.WARNING, logger="mmkuka.emulator"):
        emulator = Emulator(host=HOST, history_file=path)  # never raises for a cut line
    assert emulator.history == records[:kept]
    warned = [r.getMessage() for r in caplog.records if "cut" in r.getMessage()]
    assert bool(warned) == (kept == 2), warned
    if warned:
        assert f"{path}:3" in warned[0]
    with emulator:
        assert path.read_bytes() == b"".join(lines[:kept])  # repaired before appending
        finish(emulator.port, 1, "AFTER")
        assert file_records(path) == emulator.history  # every line whole again
        assert ask(emulator.port, b"805,1,S1") == b"805,8104"


def test_a_corrupt_file_is_refused_and_left_untouched(tmp_path: Path) -> None:
    path = tmp_path / "history.jsonl"
    with Emulator(host=HOST, history_file=path) as emulator:
        finish(emulator.port, 1, "S1")
        finish(emulator.port, 1, "S2")
    good = path.read_bytes().splitlines(keepends=True)
    cases = {
        "not JSON in the middle": good[0] + b"this is not json\n" + good[1],
        "JSON but not a record": good[0] + b'{"number": 1}\n',
        "a cut line that is not a record's start": good[0] + b"junk",
        "a wrong type": good[0].replace(b'"judge":1', b'"judge":"1"'),
        "a boolean for an integer": good[0].replace(b'"part_id":1', b'"part_id":true'),
    }
    for name, data in cases.items():
        path.write_bytes(data)
        with pytest.raises(ConfigError, match=re.escape(str(path)) + r":\d+: not a history"):
            Emulator(host=HOST, history_file=path)
        assert path.read_bytes() == data, name  # nothing rewritten or cut
    # A trace log given by mistake is refused too, and kept.
    trace = tmp_path / "emulator.jsonl"
    with Emulator(host=HOST, log=trace) as emulator:
        ask(emulator.port, b"800,1,1")
    before = trace.read_bytes()
    with pytest.raises(ConfigError, match="not a history record"):
        Emulator(host=HOST, history_file=trace)
    assert trace.read_bytes() == before
    with pytest.raises(ConfigError, match="not a regular file"):
        Emulator(host=HOST, history_file=tmp_path)


def test_max_history_bounds_memory_and_file_alike(tmp_path: Path) -> None:
    path = tmp_path / "history.jsonl"
    with Emulator(host=HOST, history_file=path, max_history=3) as emulator:
        for n in range(10):
            finish(emulator.port, 1, f"S{n}")
            # Compacted at 2 x max_history lines: the file never holds more.
            assert 1 <= len(file_records(path)) <= 6
        before = emulator.history
        assert [r.sn for r in before] == ["S7", "S8", "S9"]
    with Emulator(host=HOST, history_file=path, max_history=3) as emulator:
        assert emulator.history == before  # exactly what memory held
        assert file_records(path) == before  # compacted at start
        assert ask(emulator.port, b"805,1,S6") == b"805,8004"  # dropped, as in memory
        assert ask(emulator.port, b"805,1,S9") == b"805,8104"
    # A bigger max_history on restart keeps everything the file had.
    with Emulator(host=HOST, history_file=path, max_history=100) as emulator:
        assert emulator.history == before


def test_reset_empties_the_file(tmp_path: Path) -> None:
    path = tmp_path / "history.jsonl"
    with Emulator(host=HOST, history_file=path) as emulator:
        finish(emulator.port, 1, "S1")
        emulator.reset()
        assert emulator.history == [] and path.read_bytes() == b""
        finish(emulator.port, 1, "S2")
        assert file_records(path) == emulator.history


def test_one_emulator_per_history_file(tmp_path: Path) -> None:
    path = tmp_path / "history.jsonl"
    with Emulator(host=HOST, history_file=path):
        second = Emulator(host=HOST, history_file=path)
        with pytest.raises(OSError) as info:
            second.start()
        assert info.value.errno == errno.EBUSY
        assert not second.running
    with Emulator(host=HOST, history_file=path):  # free again after stop
        pass


def test_a_failed_write_is_logged_undone_and_serving_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "history.jsonl"
    budget = [1]

    def full_disk(fd: int, data: Any) -> int:
        if budget[0] > 0:  # half the line goes out, then the disk is full
            budget[0] -= 1
            os.write(fd, bytes(data)[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")
        return os.write(fd, data)

    with Emulator(host=HOST, history_file=path) as emulator:
        finish(emulator.port, 1, "S1")
        monkeypatch.setattr(history, "os", OsSpy(write=full_disk))
        with caplog.at_level(logging.ERROR, logger="mmkuka.emulator"):
            assert finish(emulator.port, 1, "S2") == b"803,8102,1,0,0,0"  # still answered
        assert any("No space left" in r.getMessage() for r in caplog.records)
        finish(emulator.port, 1, "S3")
        assert [r.sn for r in emulator.history] == ["S1", "S2", "S3"]  # memory has all
        # The half line was cut back: the file holds whole records only.
        assert [r.sn for r in file_records(path)] == ["S1", "S3"]


def test_history_file_checks_its_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="max_history"):
        HistoryFile(tmp_path / "h.jsonl", 0)
    file = HistoryFile(tmp_path / "h.jsonl", 5)
    assert file.load() == [] and file.lines == 0  # a missing file is an empty history
    with pytest.raises(ValueError, match="missing keys"):
        PartRecord.from_dict({"number": 1})
    with pytest.raises(ValueError, match="must be an object"):
        PartRecord.from_dict([1, 2])


# -- kill -9 in the middle of a stream of finished parts (subprocess) ------------------

LISTENING = re.compile(r"^mmkuka emulator listening on 127\.0\.0\.1:(\d+)$")


class Running:
    """A ``mmkuka emulator`` subprocess; its first stdout line gives the port."""

    def __init__(self, *args: str) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mmkuka._cli", "emulator", "--port", "0", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        self.lines: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def port(self) -> int:
        line = self.lines.get(timeout=30)
        assert line is not None, f"exited early: {self.stop()}"
        match = LISTENING.match(line)
        assert match, line
        return int(match.group(1))

    def stop(self) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.kill()
        rc = self.proc.wait(timeout=15)
        self._reader.join(timeout=10)
        assert self.proc.stderr is not None
        err = self.proc.stderr.read()
        for pipe in (self.proc.stdout, self.proc.stderr):
            if pipe is not None:
                pipe.close()
        return rc, err


@pytest.fixture
def running() -> Iterator[list[Running]]:
    made: list[Running] = []
    try:
        yield made
    finally:
        for item in made:
            item.stop()


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.slow
def test_kill_9_mid_stream_leaves_whole_records_and_every_acknowledged_part(
    tmp_path: Path, running: list[Running], caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "history.jsonl"
    first = Running("--history", str(path))
    running.append(first)
    port = first.port()
    acked: list[str] = []  # SNs whose 803 reply (8102) arrived
    stop = threading.Event()

    def stream(p: int) -> None:
        for n in range(5000):  # bounded; ends at the kill (connection refused)
            if stop.is_set():
                return
            sn = f"K{p}n{n}"
            try:
                reply = finish(port, p, sn)
            except (OSError, AssertionError):
                return
            if reply.startswith(b"803,8102"):
                acked.append(sn)

    threads = [threading.Thread(target=stream, args=(p,), daemon=True) for p in (1, 2)]
    for thread in threads:
        thread.start()
    try:
        assert wait_for(lambda: len(acked) >= 40, timeout=60), len(acked)
        first.proc.send_signal(signal.SIGKILL)  # parts are being finished right now
        assert first.proc.wait(timeout=15) == -signal.SIGKILL
    finally:
        stop.set()
        for thread in threads:
            thread.join(timeout=30)
    assert not any(t.is_alive() for t in threads)

    # Whole lines only, or at most a cut last one, which loading ignores with a warning.
    data = path.read_bytes()
    whole, _, tail = data.rpartition(b"\n")
    records = [PartRecord.from_dict(json.loads(line)) for line in whole.splitlines()]
    with caplog.at_level(logging.WARNING, logger="mmkuka.emulator"):
        loaded = HistoryFile(path, 100_000).load()
    assert loaded == records
    assert bool(tail) == any("cut" in r.getMessage() for r in caplog.records)
    sns = [r.sn for r in records]
    assert len(sns) == len(set(sns))  # each part exactly once
    # Durable before the reply: every acknowledged part is in the file; at most one
    # per robot was finished but not yet acknowledged when the kill came.
    assert set(acked) <= set(sns)
    assert len(sns) <= len(acked) + 2

    # The restarted emulator has them all: 805 works on parts finished before the kill.
    second = Running("--history", str(path))
    running.append(second)
    port = second.port()
    for sn in (acked[0], acked[-1]):
        p = sn[1]
        assert ask(port, f"805,{p},{sn}".encode()) == b"805,8104"
    assert finish(port, 1, "AFTERKILL") == b"803,8102,1,0,0,0"
    second.proc.send_signal(signal.SIGTERM)
    assert second.proc.wait(timeout=15) == 0
    assert [r.sn for r in file_records(path)] == [*sns, "AFTERKILL"]
