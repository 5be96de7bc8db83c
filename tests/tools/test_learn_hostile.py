"""Hostile and messy traces given to ``mmkuka profile learn``: clear words, never a traceback.

Truncated last lines, lines that are not records, over-long lines, interleaved
connections, records the writer could not decode, cut-off records, several cells in
one file, files with nothing to learn, and a large file learned in bounded memory.
A 200 MB trace was measured by hand (see the report in the CHANGELOG entry): the peak
RSS was the same as for a 20 MB one.
"""

from __future__ import annotations

import json
import sys
import tracemalloc
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from tracefiles import rec, write_trace

import mmkuka
from mmkuka import ConfigError, MM_Init_Socket
from mmkuka._cli import main
from mmkuka._trace import MAX_TRACE_LINE, scan_trace
from mmkuka.emulator import Emulator, load_replay
from mmkuka.protocol import DEFAULT_PROFILE, profile_from_mapping
from mmkuka.protocol import learn as learn_module
from mmkuka.protocol.learn import Learner, learn_profile

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

CYCLE = [
    (b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\r\n", b"801,8100,0\r\n"),
    (b"802,1,1\r\n", b"802,8101\r\n"),
    (b"803,1\r\n", b"803,8102,1,0,0,0\r\n"),
]


def cycle_lines(first_conn: int = 1) -> list[str]:
    out = []
    for n, (request, reply) in enumerate(CYCLE, start=first_conn):
        for direction, raw in (("open", b""), ("request", request), ("reply", reply),
                               ("close", b"")):  # fmt: skip
            out.append(json.dumps(rec(n, direction, raw)) + "\n")
    return out


def write(path: Path, lines: Sequence[str]) -> Path:
    path.write_text("".join(lines))
    return path


def learn_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(["profile", "learn", *argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return code, out, err


def test_a_truncated_last_line_is_said_and_the_rest_learned(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lines = cycle_lines()
    path = write(tmp_path / "t.jsonl", [*lines, lines[1][:25]])  # kill -9 mid-write
    code, _, err = learn_cli(capsys, str(path))
    assert code == 0  # a crash mid-write is what a capture ends with: not held against it
    assert f"note: trace: {path}:13: last line cut off (25 bytes, no newline" in err
    assert "6 record(s) from 1 trace(s)" in err


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        ("802,1,1\n", "not a JSON trace record"),
        ('{"dir": "request", "conn": [1]}\n', "'conn' must be an integer, not an array"),
        ("[1, 2]\n", "an array, not an object"),
        ('{"dir": "sideways"}\n', "'dir' 'sideways' is none of"),
        ("[" * 50_000 + "]" * 50_000 + "\n", "not a JSON trace record"),
        ('{"dir": "request", "raw": "\u20ac"}\n', "'raw' holds a character over U+00FF"),
    ],
)
def test_lines_that_are_not_records_are_skipped_named_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], bad: str, reason: str
) -> None:
    lines = cycle_lines()
    path = write(tmp_path / "t.jsonl", [*lines[:5], bad, *lines[5:]])
    target = tmp_path / "p.toml"
    code, _, err = learn_cli(capsys, str(path), "-o", str(target))
    assert code == 1
    assert f"SKIPPED: trace: 1 line(s) are not trace records and were skipped: {path}:6: " in err
    assert reason in err
    assert "6 record(s) from 1 trace(s)" in err  # everything else was learned
    assert "# SKIPPED: " in target.read_text()


def test_many_bad_lines_are_counted_and_the_first_ten_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path / "t.jsonl", [*cycle_lines(), *(f"junk {n}\n" for n in range(500))])
    code, _, err = learn_cli(capsys, str(path))
    assert code == 1
    assert "500 line(s) are not trace records" in err and "(and 490 more)" in err
    assert len(err) < 8000


def test_an_over_long_line_is_skipped_and_reading_goes_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lines = cycle_lines()
    huge = json.dumps({**rec(9, "note"), "dir": "open", "note": "x" * (MAX_TRACE_LINE + 5)})
    path = write(tmp_path / "t.jsonl", [*lines[:4], huge + "\n", *lines[4:]])
    code, _, err = learn_cli(capsys, str(path))
    assert code == 1
    assert f"{path}:5: line longer than {MAX_TRACE_LINE} bytes" in err
    assert "6 record(s)" in err


def test_interleaved_connections_pair_and_frame_each_on_its_own(tmp_path: Path) -> None:
    # Two persistent connections, records interleaved; on conn 1 a CR LF reply is split
    # between CR and LF (the LF leads its next reply), conn 2 ends its records CR only.
    rows = [
        rec(1, "open"), rec(2, "open"),
        rec(1, "request", b"802,1,1\r\n"), rec(2, "request", b"802,2,1\r"),
        rec(2, "reply", b"802,8101\r"), rec(1, "reply", b"802,8101\r"),
        rec(2, "request", b"803,2\r"), rec(1, "request", b"803,1\r\n"),
        rec(1, "reply", b"\n803,8102,1,0,0,0\r\n"), rec(2, "reply", b"803,8102,1,0,0,0\r"),
        rec(2, "close"), rec(1, "close"),
    ]  # fmt: skip
    path = write_trace(tmp_path / "t.jsonl", rows)
    learned = learn_profile((str(path), n, r) for n, r in scan_trace(path))
    conflicts = [str(n) for n in learned.notes if n.kind == "conflict"]
    # Conn 1 says CR LF, conn 2 CR, both ways: that is a conflict, and it is said.
    assert [c.split(":")[0] for c in conflicts] == ["CONFLICT", "CONFLICT"]
    assert "CR LF in 2 record(s)" in conflicts[1] and "CR in 1 record(s)" in conflicts[1]
    assert not any("echo" in str(n) for n in learned.notes)  # replies paired per connection


def test_records_the_writer_could_not_decode_are_learned_from_their_bytes(
    tmp_path: Path,
) -> None:
    # What a proxy under the default profile writes for a cell with an extra 801 field:
    # decoded null, error set. The learner reads the wire text, not "decoded".
    rows = [
        rec(1, "open"),
        rec(1, "request", b"801,1,a,,1,0,0,0,0,0,0,0,0\r\n"),
        rec(1, "reply", b"801,8100,0,7\r\n", decoded=None,
            error="success reply carries 2 output field(s), the profile expects 1"),
        rec(1, "close"),
        # A writer that kept no record text and no terminator: raw only.
        {"dir": "request", "conn": 2, "raw": "802,1,1"},
        {"dir": "reply", "conn": 2, "raw": "802,8101"},
    ]  # fmt: skip
    path = write_trace(tmp_path / "t.jsonl", rows)
    learned = learn_profile((str(path), n, r) for n, r in scan_trace(path))
    assert learned.profile["MSR_Start_Measure"].reply == ("MSR_Continuous_Mode", "_int")
    assert learned.profile["MSR_Measure_Feature"].reply == ()
    assert learned.records == 4


def test_cut_off_records_are_not_evidence_and_are_said(tmp_path: Path) -> None:
    rows = [
        rec(1, "open"), rec(1, "request", b"803,1\r\n"),
        rec(1, "reply", b"803,8102,1,0", partial=True, error="connection closed"),
        rec(1, "close"),
    ]  # fmt: skip
    path = write_trace(tmp_path / "t.jsonl", rows)
    learned = learn_profile((str(path), n, r) for n, r in scan_trace(path))
    info = [n.message for n in learned.notes if n.kind == "info"]
    assert any(m.startswith("records cut off when recorded (no record end) are not evidence: "
                            "1 record(s)") for m in info), info  # fmt: skip
    assert learned.profile["MSR_End_Measure"] == DEFAULT_PROFILE["MSR_End_Measure"]


def run_cell(log: Path, profile: Any) -> None:
    with Emulator(profile=profile, log=log) as emulator:
        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1",
                                 port=emulator.port, profile=profile)  # fmt: skip
        try:
            assert (
                mmkuka.MSR_Start_Measure(1, "a", "", 1, 0, 0, 0, 0, 0, 0, 0, 0).MSR_Status == 8100
            )
            assert mmkuka.MSR_End_Measure(1).MSR_Status == 8102
        finally:
            session.close()


def test_two_cells_in_one_file_conflict_with_the_lines_of_each(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Two cells logged into one file (the emulator log appends): one with an extra 803
    # field and LF replies.
    log = tmp_path / "mixed.jsonl"
    run_cell(log, DEFAULT_PROFILE)
    extra = ["Judge", "Failed_Count1", "Failed_Count2", "Failed_Count3", "_int"]
    other = profile_from_mapping(
        {"reply_terminator": "\n", "commands": {"MSR_End_Measure": {"reply": extra}}}
    )
    run_cell(log, other)
    target = tmp_path / "p.toml"
    code, _, err = learn_cli(capsys, str(log), "-o", str(target))
    assert code == 1
    assert (
        "CONFLICT: reply_terminator: replies end in different ways: CR LF in 2 record(s), " in err
    )
    assert "LF in 2 record(s), lines 13..18" in err
    assert (
        "CONFLICT: [commands.MSR_End_Measure] reply: 8102 replies carry different output "
        "counts: 4 field(s) in 1 record(s), e.g. " in err
    )
    assert "5 field(s) in 1 record(s), e.g." in err and "learn each on its own" in err
    text = target.read_text()
    assert 'reply_terminator = "\\r\\n"' in text  # the base kept
    assert 'reply = ["Judge", "Failed_Count1", "Failed_Count2", "Failed_Count3"]' in text


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "no request or reply records in"),
        (b'{"dir": "open", "conn": 1}\n{"dir": "close", "conn": 1}\n', "no request or reply"),
        (b"\x00\xff\xfe garbage \x89PNG\r\n\x1a\n" * 3, "no request or reply records"),
    ],
)
def test_a_file_with_nothing_to_learn_exits_2_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes, message: str
) -> None:
    path = tmp_path / "t.jsonl"
    path.write_bytes(content)
    target = tmp_path / "p.toml"
    code, out, err = learn_cli(capsys, str(path), "-o", str(target))
    assert code == 2 and message in err
    assert not target.exists() and out == ""
    assert "NOT SEEN" not in err  # nothing seen is said once, not per command


@pytest.mark.parametrize("kind", ["missing", "directory"])
def test_an_unreadable_trace_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    path = tmp_path / "t.jsonl"
    if kind == "directory":
        path.mkdir()
    good = write(tmp_path / "good.jsonl", cycle_lines())
    code, _, err = learn_cli(capsys, str(good), str(path))
    assert code == 2
    assert f"mmkuka profile learn: cannot read {path}: " in err


def test_a_record_of_thousands_of_fields_and_of_many_lengths_stays_bounded(
    tmp_path: Path,
) -> None:
    rows = [
        rec(1, "open"),
        rec(1, "request", b"803,1\r\n"),
        rec(1, "reply", b"803,8102," + b",".join(b"1" for _ in range(20_000)) + b"\r\n"),
    ]
    for n in range(2, 60):  # 58 more distinct reply lengths
        rows += [rec(n, "request", b"803,1\r\n"),
                 rec(n, "reply", b"803,8102" + b",0" * n + b"\r\n")]  # fmt: skip
    path = write_trace(tmp_path / "t.jsonl", rows)
    learned = learn_profile((str(path), n, r) for n, r in scan_trace(path))
    [conflict] = [n.message for n in learned.notes if n.kind == "conflict" and "reply" in n.part]
    assert "20000 field(s) in 1 record(s)" in conflict
    assert "other field counts in 43 record(s)" in conflict  # beyond MAX_LAYOUTS
    assert len(conflict) < 4000


def test_a_terminator_no_profile_can_hold_is_refused_not_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows = [rec(1, "open"), rec(1, "request", b"802,1,1\r\r\r\r\n"),
            rec(1, "reply", b"802,8101\r\n"), rec(1, "close")]  # fmt: skip
    path = write_trace(tmp_path / "t.jsonl", rows)
    code, out, err = learn_cli(capsys, str(path))
    assert code == 1
    assert (
        "DOES NOT FIT: request_terminator: requests end with CR CR CR CR LF (1 record(s), e.g."
        in err
    )
    assert "longer than a profile's 4 characters: kept CR LF" in err
    assert 'request_terminator = "\\r\\n"' in out


def test_connections_that_never_close_do_not_grow_the_state(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(learn_module, "MAX_STREAMS", 8)
    learner = Learner()
    for n in range(500):
        learner.feed("t.jsonl", 2 * n + 1, rec(n, "request", b"802,1,1\r\n"))
        assert len(learner._asked) <= 8
    learned = learner.result()
    assert learned.records == 500
    assert learned.profile.request_terminator == b"\r\n"


def write_big_trace(path: Path, size: int) -> int:
    """A proxy capture of ``size`` bytes or a little more; returns its connections."""
    conn = 0
    with path.open("w") as out:
        while out.tell() < size:
            chunk = []
            for _ in range(100):
                for request, reply in CYCLE:
                    conn += 1
                    for direction, raw in (("open", b""), ("request", request),
                                           ("reply", reply), ("close", b"")):  # fmt: skip
                        chunk.append(json.dumps(rec(conn, direction, raw)))
            out.write("\n".join(chunk) + "\n")
    return conn


def test_a_large_trace_is_learned_in_bounded_memory(tmp_path: Path) -> None:
    # 4 MB here (a few seconds under tracemalloc on a shared CI machine); the peak is
    # a fixed few hundred KB, whatever the size: a 200 MB capture measured by hand
    # peaked at the same RSS as a 20 MB one.
    path = tmp_path / "big.jsonl"
    connections = write_big_trace(path, 4_000_000)
    size = path.stat().st_size
    tracemalloc.start()
    try:
        learned = learn_profile((str(path), n, r) for n, r in scan_trace(path))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert learned.records == 2 * connections and learned.fits
    assert peak < size / 4, (peak, size)


_WIRE = st.binary(max_size=40).map(lambda b: b.decode("latin-1"))
_TEXT = st.sampled_from(["802,1,1", "803,8102,1,0,0,0", "801,8100,0,0", "701,7101", "8,", ","])
_RAW = st.one_of(
    _WIRE,
    st.tuples(_TEXT, st.sampled_from(["\r\n", "\r", "\n", "\r\r\r\r\r", "", "\x00"])).map("".join),
)
_RECORD = st.fixed_dictionaries(
    {
        "dir": st.sampled_from(["request", "reply", "open", "close", "eof", "error"]),
        "conn": st.integers(1, 3),
        "raw": _RAW,
    },
    optional={
        "record": st.one_of(st.none(), _TEXT, _WIRE),
        "partial": st.booleans(),
        "source": st.sampled_from(["proxy", "client"]),
    },
)


def test_control_characters_in_names_stay_inside_comments(tmp_path: Path) -> None:
    name = "cell\nrequest_terminator = 'x'\x7f\x01.jsonl"
    rows = [rec(1, "request", b"802,1,1\r\n", source="pro\nxy"), rec(1, "reply", b"802,8101\r\n")]
    learned = learn_profile((name, n, r) for n, r in enumerate(rows, start=1))
    assert profile_from_mapping(tomllib.loads(learned.text)) == learned.profile == DEFAULT_PROFILE
    assert "cell\\x0arequest_terminator = 'x'\\x7f\\x01.jsonl" in learned.text


@given(rows=st.lists(_RECORD, max_size=30))
def test_any_records_learn_into_a_loadable_profile_and_never_raise(
    rows: list[dict[str, Any]],
) -> None:
    learned = learn_profile(("t.jsonl", n, r) for n, r in enumerate(rows, start=1))
    loaded = profile_from_mapping(tomllib.loads(learned.text), source="text")
    assert loaded == learned.profile


@given(rows=st.lists(_RECORD, max_size=30), requests=st.lists(_RAW, max_size=10))
def test_any_records_replay_without_raising(
    tmp_path_factory: pytest.TempPathFactory, rows: list[dict[str, Any]], requests: list[str]
) -> None:
    path = tmp_path_factory.mktemp("replay") / "t.jsonl"
    write_trace(path, rows)
    try:
        book = load_replay(path, DEFAULT_PROFILE)
    except ConfigError as exc:
        assert "no recorded request with a reply" in str(exc)
        return
    for request in requests:
        reply, _ = book.answer(request.encode("latin-1"), b"fallback\r\n", 8101)
        assert isinstance(reply, bytes)
    assert book.report().replayed_count + book.report().fell_back_count == len(requests)
