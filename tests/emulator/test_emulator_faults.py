"""Fault injection: each kind at the wire level, and what the KRL routines make of it.

127.0.0.1, port 0. Timeouts are short but every wait is bounded; timing asserts only
check lower bounds with generous margins.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import mmkuka
from mmkuka._config import bundled_config_path
from mmkuka._trace import read_trace
from mmkuka.emulator import FAULT_KINDS, Emulator, Fault, cell_from_mapping, fault_from_mapping

HOST = "127.0.0.1"
START = b"801,1,p,,1,0,0,0,0,0,0,0,0\r\n"


def receive_all(sock: socket.socket, timeout: float = 5.0, limit: int = 1 << 20) -> bytes:
    """Everything the server sends until it closes, or until nothing comes for ``timeout``."""
    sock.settimeout(timeout)
    got = b""
    while len(got) < limit:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        if not chunk:
            break
        got += chunk
    return got


def read_line(sock: socket.socket, timeout: float = 5.0) -> tuple[bytes, int]:
    """One line ending in CR LF and the number of recv calls it took."""
    sock.settimeout(timeout)
    got, calls = b"", 0
    while not got.endswith(b"\r\n") and len(got) < 1 << 20:
        chunk = sock.recv(65536)
        calls += 1
        assert chunk, f"closed after {got!r}"
        got += chunk
    return got, calls


def ask(port: int, line: bytes, timeout: float = 5.0) -> bytes:
    with socket.create_connection((HOST, port), timeout=timeout) as sock:
        sock.sendall(line)
        return read_line(sock, timeout)[0]


@pytest.fixture
def emu() -> Iterator[Emulator]:
    with Emulator(host=HOST) as emulator:
        yield emulator


def krl(emulator: Emulator, time_out: float = 2.0) -> mmkuka.KrlSession:
    return mmkuka.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, time_out, host=HOST, port=emulator.port,
        config_dir=bundled_config_path().parent,
    )  # fmt: skip


def open_task(emulator: Emulator) -> None:
    assert ask(emulator.port, START) == b"801,8100,0\r\n"


# -- each kind -------------------------------------------------------------------------


@pytest.mark.slow
def test_no_reply_keeps_the_connection_silent_and_changes_nothing(emu: Emulator) -> None:
    emu.inject("MSR_Start_Measure", "no_reply", count=1)
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(START)
        sock.settimeout(0.3)
        with pytest.raises(TimeoutError):
            sock.recv(100)
        # Still open and serving: the fault fired once.
        sock.sendall(b"800,1,1\r\n")
        assert read_line(sock)[0] == b"800,8105\r\n"
    assert emu.open_tasks == {}  # not processed
    (first, _) = emu.exchanges
    assert (first.fault, first.reply, first.replied_at, first.status) == ("no_reply", None,
                                                                          None, None)  # fmt: skip


@pytest.mark.slow
def test_no_reply_gives_krl_minus_99_at_the_deadline(emu: Emulator) -> None:
    session = krl(emu, time_out=0.4)
    emu.inject("MSR_Measure_Feature", "no_reply")
    assert mmkuka.MSR_Start_Measure(1, "p", "", 1).MSR_Status == 8100
    start = time.monotonic()
    assert mmkuka.MSR_Measure_Feature(1, 1) == -99
    assert time.monotonic() - start >= 0.3
    assert isinstance(session.last_error, mmkuka.ReplyTimeout)


@pytest.mark.slow
def test_no_reply_with_process_models_a_lost_reply(emu: Emulator) -> None:
    krl(emu, time_out=0.3)
    emu.inject("MSR_Start_Measure", "no_reply", count=1, process=True)
    assert mmkuka.MSR_Start_Measure(1, "p", "", 1).MSR_Status == -99
    assert 1 in emu.open_tasks  # the server did it; only the reply was lost
    # The robot retries: the first task is aborted into the history, not lost.
    assert mmkuka.MSR_Start_Measure(1, "p", "", 1).MSR_Status == 8100
    assert emu.history[0].aborted


@pytest.mark.slow
def test_delay_sends_the_real_reply_late(emu: Emulator) -> None:
    emu.inject("MSR_SW_PROJ", "delay", seconds=0.3)
    start = time.monotonic()
    assert ask(emu.port, b"800,1,2\r\n") == b"800,8105\r\n"
    assert time.monotonic() - start >= 0.25
    assert emu.active_project == 2  # processed
    assert emu.exchanges[0].fault == "delay"


@pytest.mark.slow
def test_delay_past_time_out_is_minus_99_and_within_it_succeeds(emu: Emulator) -> None:
    krl(emu, time_out=0.2)
    emu.inject("MSR_SW_PROJ", "delay", seconds=1.0, count=1)
    assert mmkuka.MSR_SW_PROJ(1, 1) == -99
    krl(emu, time_out=5)
    emu.inject("MSR_SW_PROJ", "delay", seconds=0.1, count=1)
    assert mmkuka.MSR_SW_PROJ(1, 1) == 8105


def test_close_closes_without_replying(emu: Emulator) -> None:
    emu.inject("MSR_End_Measure", "close")
    open_task(emu)
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"803,1\r\n")
        assert receive_all(sock) == b""
    assert 1 in emu.open_tasks  # not processed
    krl(emu)
    result = mmkuka.MSR_End_Measure(1)
    assert (result.Judge, list(result.Failed_Count), result.MSR_Status) == (0, [0, 0, 0], -99)


def test_partial_cuts_the_record_and_closes(emu: Emulator) -> None:
    emu.inject("MSR_SW_PROJ", "partial", count=1)
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"800,1,2\r\n")
        assert receive_all(sock) == b"800,"
    emu.inject("MSR_SW_PROJ", "partial", size=6)
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"800,1,1\r\n")
        assert receive_all(sock) == b"800,81"
    session = krl(emu)
    assert mmkuka.MSR_SW_PROJ(1, 1) == -99
    assert isinstance(session.last_error, mmkuka.ProtocolError)


@pytest.mark.slow
def test_split_sends_the_reply_in_pieces(emu: Emulator) -> None:
    emu.inject("MSR_Measure_Feature", "split", chunk=2, pause=0.05)
    open_task(emu)
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"802,1,1\r\n")
        line, calls = read_line(sock)
    assert line == b"802,8101\r\n"
    assert calls >= 2  # 5 pieces 50 ms apart cannot all arrive in one recv
    krl(emu)
    assert mmkuka.MSR_Measure_Feature(1, 2) == 8101  # the client reassembles it


def test_garbage_is_sent_exactly(emu: Emulator) -> None:
    emu.inject("MSR_SW_PROJ", "garbage", count=1)
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"800,1,2\r\n")
        assert read_line(sock)[0] == Fault("garbage").data == b"\xff\xfeGARBAGE,@@\r\n"
    assert emu.active_project == 1  # not processed
    emu.inject("MSR_SW_PROJ", "garbage", data=b"hello\n")
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"800,1,2\r\n")
        sock.settimeout(5)
        assert sock.recv(100) == b"hello\n"
    session = krl(emu)
    assert mmkuka.MSR_SW_PROJ(1, 1) == -99
    assert isinstance(session.last_error, mmkuka.ProtocolError)


def test_wrong_echo(emu: Emulator) -> None:
    emu.inject("MSR_Measure_Feature", "wrong_echo", count=1)
    open_task(emu)
    assert ask(emu.port, b"802,1,1\r\n") == b"803,8101\r\n"
    assert emu.open_tasks[1].features == (1,)  # processed by default
    emu.inject(802, "wrong_echo", echo="999")
    assert ask(emu.port, b"802,1,2\r\n") == b"999,8101\r\n"
    krl(emu)
    assert mmkuka.MSR_Measure_Feature(1, 3) == -99


def test_oversize_reply_is_over_buffsize(emu: Emulator) -> None:
    emu.inject("MSR_SW_PROJ", "oversize", count=1)
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        sock.sendall(b"800,1,2\r\n")
        data, _ = read_line(sock)
    assert len(data) == 70_000 and data.startswith(b"800,99") and data.endswith(b"9\r\n")
    assert data.count(b"\r\n") == 1
    emu.inject("MSR_SW_PROJ", "oversize", size=100)
    assert len(ask(emu.port, b"800,1,1\r\n")) == 100
    emu.clear_faults()
    session = krl(emu)
    emu.inject("MSR_SW_PROJ", "oversize")
    assert mmkuka.MSR_SW_PROJ(1, 1) == -99
    assert "BUFFSIZE" in str(session.last_error)


def test_status_answers_a_fixed_error(emu: Emulator) -> None:
    emu.inject("MSR_Measure_Feature", "status")
    open_task(emu)
    assert ask(emu.port, b"802,1,1\r\n") == b"802,8007\r\n"
    assert emu.open_tasks[1].features == ()  # not processed
    emu.clear_faults()
    emu.inject("MSR_End_Measure", "status", status=8021)
    session = krl(emu)
    result = mmkuka.MSR_End_Measure(1)
    assert result.MSR_Status == 8021 and result.Judge == 0
    assert isinstance(session.last_error, mmkuka.MsrError)
    assert emu.exchanges[-1].status == 8021


def test_status_on_an_unknown_code_echoes_it(emu: Emulator) -> None:
    emu.inject(None, "status", status=8021)
    assert ask(emu.port, b"999,1\r\n") == b"999,8021\r\n"


# -- selecting requests ----------------------------------------------------------------


def test_count_and_after(emu: Emulator) -> None:
    emu.inject("MSR_SW_PROJ", "status", status=8021, after=1, count=2)
    replies = [ask(emu.port, b"800,1,1\r\n") for _ in range(5)]
    assert replies == [b"800,8105\r\n", b"800,8021\r\n", b"800,8021\r\n", b"800,8105\r\n",
                       b"800,8105\r\n"]  # fmt: skip
    assert emu.faults.faults == []  # used up


def test_part_filter_and_any_command(emu: Emulator) -> None:
    emu.inject("MSR_SW_PROJ", "status", part=2, status=8021)
    assert ask(emu.port, b"800,1,1\r\n") == b"800,8105\r\n"
    assert ask(emu.port, b"800,2,1\r\n") == b"800,8021\r\n"
    emu.clear_faults()
    emu.inject(None, "close", count=3)
    for line in (b"800,1,1\r\n", b"999\r\n", b"802,1\r\n"):  # any request, even malformed
        with socket.create_connection((HOST, emu.port), timeout=5) as sock:
            sock.sendall(line)
            assert receive_all(sock) == b""
    assert ask(emu.port, b"800,1,1\r\n") == b"800,8105\r\n"


def test_first_armed_fault_wins_and_remove(emu: Emulator) -> None:
    first = emu.inject("MSR_SW_PROJ", "status", status=8021)
    emu.inject("MSR_SW_PROJ", "status", status=8007)
    assert ask(emu.port, b"800,1,1\r\n") == b"800,8021\r\n"
    assert emu.faults.remove(first)
    assert ask(emu.port, b"800,1,1\r\n") == b"800,8007\r\n"
    assert not emu.faults.remove(first)


def test_inject_accepts_codes_and_refuses_nonsense(emu: Emulator) -> None:
    assert emu.inject("802", "close").command == "MSR_Measure_Feature"
    assert emu.inject(701, "close").command == "MM_Calib"
    with pytest.raises(ValueError, match="neither a KRL routine"):
        emu.inject(999, "close")
    with pytest.raises(ValueError, match="neither a KRL routine"):
        emu.inject("MSR_Nothing", "close")
    with pytest.raises(ValueError, match="unknown"):
        emu.inject("MSR_SW_PROJ", "explode")
    with pytest.raises(ValueError, match="unexpected keyword"):
        emu.inject("MSR_SW_PROJ", "delay", wait=1)
    with pytest.raises(ValueError, match="seconds"):
        emu.inject("MSR_SW_PROJ", "delay", seconds=-1)


def test_every_kind_is_covered_here() -> None:
    names = {n for n in globals() if n.startswith("test_")}
    for kind in FAULT_KINDS:
        assert any(kind in n for n in names), kind


def test_faults_from_the_cell_file(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(
        '[[faults]]\nfault = "garbage"\ncommand = "MSR_SW_PROJ"\ndata = "\\u00ffX\\r\\n"\n'
        "count = 1\n"
        '[[faults]]\nfault = "delay"\ncommand = "MSR_SW_PROJ"\nseconds = 0\n'
        '[parts.1]\n[[parts.1.features.1.items]]\nname = "a"\ntol1 = 1\ntol2 = 2\ntol3 = 3\n',
        encoding="utf-8",
    )
    with Emulator(path, host=HOST) as emulator:
        assert ask(emulator.port, b"800,1,1\r\n") == b"\xffX\r\n"
        assert ask(emulator.port, b"800,1,1\r\n") == b"800,8105\r\n"
        assert emulator.exchanges[-1].fault == "delay"
        emulator.reset()  # re-arms the cell's faults
        assert ask(emulator.port, b"800,1,1\r\n") == b"\xffX\r\n"


def test_fault_from_mapping_errors() -> None:
    with pytest.raises(mmkuka.ConfigError, match="where: unknown key"):
        fault_from_mapping({"fault": "close", "when": 1}, "where")
    with pytest.raises(mmkuka.ConfigError, match="process"):
        fault_from_mapping({"fault": "close", "process": 1}, "where")
    assert fault_from_mapping({"fault": "delay", "seconds": 2}, "w").seconds == 2.0


def test_fault_on_calibration(emu: Emulator) -> None:
    emu.inject("MM_Calib", "status", status=7002)
    assert ask(emu.port, b"701,0," + b"0," * 12 + b"0\r\n") == b"701,7002\r\n"


# -- the JSON Lines log ----------------------------------------------------------------


def test_log_is_the_trace_format_flushed_per_line(tmp_path: Path) -> None:
    path = tmp_path / "emulator.jsonl"
    with Emulator(host=HOST, log=path) as emulator:
        port = emulator.port
        assert ask(port, b"800,1,1\r\n") == b"800,8105\r\n"
        # Flushed per line: the records are in the file while the emulator runs.
        live = list(read_trace(path))
        assert [r["dir"] for r in live][:3] == ["open", "request", "reply"]
        ask(port, START)
        ask(port, b"999,1\r\n")
        emulator.inject("MSR_Measure_Feature", "garbage", count=1)
        ask(port, b"802,1,1\r\n")
        with socket.create_connection((HOST, port), timeout=5) as sock:
            sock.sendall(b"802,1")  # unfinished, then close
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:  # the server notices the close on its own time
            if sum(r["dir"] == "close" for r in read_trace(path)) == 5:
                break
            time.sleep(0.02)
    records = list(read_trace(path))
    assert all(r["source"] == "emulator" for r in records)
    assert {r["dir"] for r in records} <= {"open", "request", "reply", "eof", "close", "error"}
    lines = path.read_text(encoding="utf-8").splitlines()
    assert len(lines) == len(records) and all(json.loads(line) for line in lines)
    by_dir: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by_dir.setdefault(r["dir"], []).append(r)
    first_req, first_rep = by_dir["request"][0], by_dir["reply"][0]
    assert first_req["raw"] == "800,1,1\r\n" and first_req["record"] == "800,1,1"
    assert first_req["decoded"] == {"routine": "MSR_SW_PROJ", "code": 800,
                                    "args": {"Robot_Id": 1, "Job": 1}}  # fmt: skip
    assert first_rep["raw"] == "800,8105\r\n"
    assert first_rep["decoded"]["status"] == 8105 and first_rep["decoded"]["ok"] is True
    assert first_req["conn"] == first_rep["conn"]
    assert first_req["peer"].startswith("127.0.0.1:")
    start_reply = by_dir["reply"][1]
    assert start_reply["decoded"]["outputs"] == {"MSR_Continuous_Mode": 0}
    unknown = by_dir["request"][2]
    assert unknown["decoded"] is None and "unknown command code" in unknown["error"]
    garbage = by_dir["reply"][3]
    assert garbage["raw"].encode("latin-1") == Fault("garbage").data
    assert garbage["decoded"] is None and garbage["error"]
    partial = by_dir["request"][-1]
    assert partial["raw"] == "802,1" and partial.get("partial") is True
    assert len(by_dir["open"]) == len(by_dir["close"]) == 5


def test_log_marks_oversize_and_split_replies(tmp_path: Path) -> None:
    path = tmp_path / "emulator.jsonl"
    with Emulator(host=HOST, log=path) as emulator:
        emulator.inject("MSR_SW_PROJ", "split", count=1, chunk=3, pause=0.0)
        ask(emulator.port, b"800,1,1\r\n")
        emulator.inject("MSR_SW_PROJ", "oversize", count=1)
        ask(emulator.port, b"800,1,1\r\n")
    replies = [r for r in read_trace(path) if r["dir"] == "reply"]
    assert replies[0]["record"] == "800,8105" and replies[0]["decoded"]["ok"]
    assert any(r.get("partial") and "BUFFSIZE" in (r["error"] or "") for r in replies[1:])


def test_log_appends_across_runs(tmp_path: Path) -> None:
    path = tmp_path / "emulator.jsonl"
    for _ in range(2):
        with Emulator(host=HOST, log=str(path)) as emulator:
            ask(emulator.port, b"800,1,1\r\n")
    assert sum(1 for r in read_trace(path) if r["dir"] == "request") == 2


@pytest.mark.slow
def test_cell_delay_and_fault_delay_add_up() -> None:
    data = {"delays": {"MSR_SW_PROJ": 0.15}}
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        emulator.inject("MSR_SW_PROJ", "delay", seconds=0.15)
        start = time.monotonic()
        assert ask(emulator.port, b"800,1,1\r\n") == b"800,8105\r\n"
        assert time.monotonic() - start >= 0.25
