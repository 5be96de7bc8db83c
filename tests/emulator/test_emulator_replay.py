"""Replaying a captured trace: ``Emulator(replay=...)`` and ``mmkuka emulator --replay``.

Recorded requests get the recorded reply bytes exactly (checked on a raw socket),
matched by command and arguments per part ID in recorded order; the rest fall back to
the state machine, which sees every request either way. Loopback only, port 0.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from tracefiles import per_command, rec
from tracefiles import write_trace as trace

import mmkuka
from mmkuka import ConfigError, MM_Init_Socket
from mmkuka.emulator import Emulator, ReplayBook, load_replay
from mmkuka.emulator._replay import RecordedAnswer
from mmkuka.protocol import DEFAULT_PROFILE, profile_from_mapping

ROOT = Path(__file__).resolve().parents[2]


def answer(where: int, request: bytes, reply: bytes) -> RecordedAnswer:
    return RecordedAnswer("cap.jsonl", where, request, reply)


def exchange(port: int, request: bytes, expect: int, timeout: float = 5.0) -> bytes:
    """Send one request on a fresh connection; read ``expect`` bytes (bounded)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        sock.sendall(request)
        data = b""
        deadline = time.monotonic() + timeout
        while len(data) < expect and time.monotonic() < deadline:
            chunk = sock.recv(4096)
            if not chunk:
                break
            data += chunk
        return data


# -- the book (sans-IO) ---------------------------------------------------------------


def test_matching_is_by_value_per_part_in_recorded_order() -> None:
    book = ReplayBook(
        [
            answer(2, b"801,1,a,,1,0,0,0,0,0,0,0,0", b"801,8100,1\r\n"),
            answer(6, b"801,2,a,,1,0,0,0,0,0,0,0,0", b"801,8100,0\r\n"),
            answer(10, b"801,1,a,,1,0,0,0,0,0,0,0,0", b"801,8100,0\r\n"),
            answer(14, b"805,1,SN", b"805,8004\r\n"),
        ],
        DEFAULT_PROFILE,
    )
    fallback = (b"STATE MACHINE\r\n", 1)
    # Part 1's two recorded 801s, in order; "01" is 1. Part 2's is its own.
    assert book.answer(b"801,01,a,,1,0,0,0,0,0,0,0,0", *fallback) == (b"801,8100,1\r\n", 8100)
    assert book.answer(b"801,2,a,,1,0,0,0,0,0,0,0,0", *fallback) == (b"801,8100,0\r\n", 8100)
    assert book.answer(b"801,1,a,,1,0,0,0,0,0,0,0,0", *fallback) == (b"801,8100,0\r\n", 8100)
    # Used up; other arguments; unknown: the state machine's answer.
    assert book.answer(b"801,1,a,,1,0,0,0,0,0,0,0,0", *fallback) == fallback
    assert book.answer(b"801,1,b,,1,0,0,0,0,0,0,0,0", *fallback) == fallback
    assert book.answer(b"999,1", *fallback) == fallback
    report = book.report()
    assert (report.replayed_count, report.fell_back_count, report.never_came_count) == (3, 3, 1)
    assert [e.answer.line for e in report.replayed if e.answer] == [2, 6, 10]
    assert [e.reason for e in report.fell_back] == [
        "the 2 recorded request(s) like it (part 1) are used up",
        "not recorded (part 1)",
        "not recorded (no part ID)",
    ]
    assert [a.where for a in report.never_came] == ["cap.jsonl:14"]
    assert report.summary() == "replay: 3 replayed, 3 fell back, 1 recorded request(s) never came"
    lines = report.lines()
    assert "  replayed   #1 801,01,a,,1,0,0,0,0,0,0,0,0 <- cap.jsonl:2" in lines
    assert "  fell back  #4 801,1,a,,1,0,0,0,0,0,0,0,0: the 2 recorded request(s) like it " \
           "(part 1) are used up" in lines  # fmt: skip
    assert "  never came cap.jsonl:14 805,1,SN" in lines
    book.rewind()
    assert book.report().never_came_count == 4
    assert book.answer(b"801,1,a,,1,0,0,0,0,0,0,0,0", *fallback)[0] == b"801,8100,1\r\n"


def test_numbers_match_by_value_and_the_part_id_is_where_the_profile_puts_it() -> None:
    profile = profile_from_mapping({"commands": {"MSR_Measure_Feature": {
        "request": ["Index_Num", "RobotID"]}}})  # fmt: skip
    book = ReplayBook(
        [answer(1, b"802,7,1", b"802,8101\r\n"), answer(3, b"701,0,1.5,2", b"701,7001\r\n")],
        profile,
    )
    assert book.key(b"802,7,1") == (1, (802, 7, 1))  # part 1, feature 7
    assert book.answer(b"701,0,1.500000,2.0", b"x", None) == (b"701,7001\r\n", 7001)
    # A recorded reply without an integer status keeps the state machine's status.
    odd = ReplayBook([answer(1, b"802,1,1", b"garbage\r\n")], DEFAULT_PROFILE)
    assert odd.answer(b"802,1,1", b"802,8101\r\n", 8101) == (b"garbage\r\n", 8101)


# -- loading a trace ------------------------------------------------------------------


def test_loading_pairs_per_connection_and_keeps_the_exact_bytes(tmp_path: Path) -> None:
    rows = [
        rec(1, "open"), rec(2, "open"),
        rec(1, "request", b"802,1,1\r\n"), rec(2, "request", b"802,2,1\r\n"),
        rec(2, "reply", b"802,8101,\x00\x00\r\n"),  # NUL padding, as recorded
        rec(1, "reply", b"802,8006\r"),  # CR LF split: the LF leads the next raw
        rec(1, "request", b"803,1\r\n"), rec(1, "reply", b"\n803,8102,1,0,0,0\r\n"),
        rec(2, "request", b"803,2\r\n"),  # never answered
        rec(1, "request", b"805,1,A\r\n"),
        rec(1, "reply", b"805,81", partial=True, error="connection closed"),  # cut off
        rec(2, "reply", b"804,8103\r\n", source="client"),  # another writer, no request
        rec(1, "close"), rec(2, "close"),
    ]  # fmt: skip
    path = trace(tmp_path / "cap.jsonl", rows)
    book = load_replay(path, DEFAULT_PROFILE)
    assert [(a.line, a.request, a.reply) for a in book.answers] == [
        (3, b"802,1,1", b"802,8006\r\n"),
        (4, b"802,2,1", b"802,8101,\x00\x00\r\n"),
        (7, b"803,1", b"803,8102,1,0,0,0\r\n"),
    ]
    assert book.notes == (
        "2 recorded request(s) got no complete reply; the state machine answers them",
        "1 recorded reply(s) answer no request before them; not replayed",
        "records of several writers (client, proxy): a run recorded by two of them is "
        "replayed twice over",
    )


def test_loading_skips_bad_lines_and_refuses_what_cannot_be_replayed(tmp_path: Path) -> None:
    rows: list[dict[str, Any] | str] = [*per_command([(b"802,1,1\r\n", b"802,8101\r\n")]),
                                        "not json", '{"dir": 5}']  # fmt: skip
    book = load_replay(trace(tmp_path / "t.jsonl", rows), DEFAULT_PROFILE)
    assert len(book.answers) == 1
    assert book.notes[0].startswith(f"skipped {tmp_path / 't.jsonl'}:5: not a JSON trace record")
    assert book.notes[1].startswith(f"skipped {tmp_path / 't.jsonl'}:6: 'dir' must be a string")
    with pytest.raises(ConfigError, match="cannot read the trace to replay"):
        load_replay(tmp_path / "missing.jsonl", DEFAULT_PROFILE)
    empty = trace(tmp_path / "e.jsonl", [rec(1, "open"), rec(1, "request", b"802,1,1\r\n")])
    with pytest.raises(ConfigError, match="no recorded request with a reply to replay"):
        load_replay(empty, DEFAULT_PROFILE)
    many = trace(tmp_path / "m.jsonl", per_command([(b"802,1,1\r\n", b"802,8101\r\n")] * 5))
    with pytest.raises(ConfigError, match="more than 3 recorded answers; replay a shorter"):
        load_replay(many, DEFAULT_PROFILE, max_answers=3)


# -- the emulator -----------------------------------------------------------------------


CAPTURE = [  # an NG part as a real cell answered it, with bytes the emulator never sends
    (b"800,1,1\r\n", b"800,8105\r\n"),
    (b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\r\n", b"801,8100,0\r\n\x00\x00"),
    (b"802,1,1\r\n", b"802,8101\r\n"),
    (b"803,1\r\n", b"803,8102,0,5,4,3\r\n"),
]


def test_recorded_requests_get_the_recorded_bytes_and_the_rest_the_state_machine(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = trace(tmp_path / "cap.jsonl", per_command(CAPTURE))
    caplog.set_level(logging.INFO, logger="mmkuka.emulator.replay")
    with Emulator(replay=path) as emulator:
        assert emulator.replay is not None
        port = emulator.port
        for request, reply in CAPTURE[:3]:
            assert exchange(port, request, len(reply)) == reply
        # Not recorded: the state machine, which saw the replayed 801 open the task.
        assert exchange(port, b"802,1,2\r\n", 10) == b"802,8101\r\n"
        assert 1 in emulator.open_tasks
        assert exchange(port, CAPTURE[3][0], len(CAPTURE[3][1])) == CAPTURE[3][1]
        # The emulator judged the part itself (its built-in cell: OK); the robot got NG.
        assert emulator.history[-1].judge == 1
        assert exchange(port, b"803,1\r\n", 10) == b"803,8005\r\n"  # used up: no task open
        statuses = [(e.request, e.status) for e in emulator.exchanges]
        assert statuses[1] == (b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80", 8100)
        report = emulator.replay.report()
        assert (report.replayed_count, report.fell_back_count, report.never_came_count) == (
            4, 2, 0)  # fmt: skip
    messages = [r.getMessage() for r in caplog.records]
    assert "#1 800,1,1: replayed " + f"{path}:2" in messages
    assert "#4 802,1,2: fell back: not recorded (part 1)" in messages
    assert messages[-1].startswith("replay: 4 replayed, 2 fell back, 0 recorded request(s)")


def test_a_krl_bench_gets_what_the_real_cell_said(tmp_path: Path) -> None:
    path = trace(tmp_path / "cap.jsonl", per_command(CAPTURE))
    with Emulator(replay=[str(path)]) as emulator:
        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1",
                                 port=emulator.port)  # fmt: skip
        try:
            assert mmkuka.MSR_SW_PROJ(1, 1) == 8105
            assert mmkuka.MSR_Start_Measure(1, "zcl", "ABC", 2, 10, 20, 30, 40, 50, 60, 70, 80
                                            ).MSR_Status == 8100  # fmt: skip
            assert mmkuka.MSR_Measure_Feature(1, 1) == 8101
            end = mmkuka.MSR_End_Measure(1)
        finally:
            session.close()
        assert (end.Judge, list(end.Failed_Count), end.MSR_Status) == (0, [5, 4, 3], 8102)
        assert emulator.replay is not None and emulator.replay.report().replayed_count == 4


def test_faults_and_reset_apply_to_a_replay(tmp_path: Path) -> None:
    path = trace(tmp_path / "cap.jsonl", per_command(CAPTURE))
    with Emulator(replay=path) as emulator:
        emulator.inject("MSR_SW_PROJ", "split", chunk=3, pause=0.01, count=1)
        assert exchange(emulator.port, b"800,1,1\r\n", 10) == b"800,8105\r\n"
        emulator.reset()  # the book starts over with the state
        assert emulator.replay is not None and emulator.replay.report().never_came_count == 4
        assert exchange(emulator.port, b"800,1,1\r\n", 10) == b"800,8105\r\n"


def test_a_book_made_for_another_profile_is_remade(tmp_path: Path) -> None:
    profile = profile_from_mapping({"commands": {"MSR_Measure_Feature": {
        "request": ["Index_Num", "RobotID"]}}})  # fmt: skip
    book = ReplayBook([answer(1, b"802,7,1", b"802,8101\r\n")], DEFAULT_PROFILE)
    with Emulator(replay=book, profile=profile) as emulator:
        assert emulator.replay is not None and emulator.replay is not book
        assert emulator.replay.key(b"802,7,1")[0] == 1


def test_a_replay_that_cannot_be_loaded_refuses_to_start(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read the trace to replay"):
        Emulator(replay=tmp_path / "missing.jsonl")


# -- the command line -----------------------------------------------------------------

LISTENING = re.compile(r"^mmkuka emulator listening on 127\.0\.0\.1:(\d+)$")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_cli_replays_and_reports_at_the_end(tmp_path: Path) -> None:
    path = trace(tmp_path / "cap.jsonl", per_command(CAPTURE))
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmkuka._cli", "emulator", "--port", "0", "--replay", str(path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
    )  # fmt: skip
    lines: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line.rstrip("\n"))
        lines.put(None)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        first = lines.get(timeout=30)
        match = LISTENING.match(first or "")
        assert match, first
        port = int(match.group(1))
        assert lines.get(timeout=10) is not None  # cell/profile line
        assert lines.get(timeout=10) == f"replaying 4 recorded answer(s) from {path}"
        assert exchange(port, CAPTURE[3][0], len(CAPTURE[3][1])) == CAPTURE[3][1]
        assert exchange(port, b"802,1,9\r\n", 10) == b"802,8005\r\n"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    reader.join(timeout=10)
    rest = []
    while not lines.empty():
        line = lines.get_nowait()
        if line is not None:
            rest.append(line)
    assert rest[1:] == [
        "replay: 1 replayed, 1 fell back, 3 recorded request(s) never came",
        f"  replayed   #1 803,1 <- {path}:14",
        "  fell back  #2 802,1,9: not recorded (part 1)",
        f"  never came {path}:2 800,1,1",
        f"  never came {path}:6 801,1,zcl,ABC,2,10,20,30,40,50,60,70,80",
        f"  never came {path}:10 802,1,1",
    ], rest
    assert proc.stderr is not None and "Traceback" not in proc.stderr.read()


def test_cli_refuses_a_trace_it_cannot_replay(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mmkuka._cli import main

    assert main(["emulator", "--port", "0", "--replay", str(tmp_path / "none.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "mmkuka emulator: " in err and "cannot read the trace to replay" in err
