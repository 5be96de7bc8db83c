"""Hostile trace files: ``iter_trace`` refuses them line by line, ``profile check`` exits 2.

A trace is input like any other: a line with ``"conn": [1]`` once crashed
``mmkuka profile check`` with ``TypeError: unhashable type: 'list'``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from mmkuka._cli import main
from mmkuka._trace import (
    MAX_TRACE_LINE,
    ClientTracer,
    TraceFormatError,
    TraceWriter,
    iter_trace,
    make_record,
    read_trace,
)

GOOD: dict[str, Any] = make_record(
    source="client", conn=1, peer="127.0.0.1:4000", direction="request", raw=b"802,1,1\r\n"
)


def good_line() -> str:
    return json.dumps(GOOD) + "\n"


def with_field(**fields: Any) -> str:
    return json.dumps({**GOOD, **fields}) + "\n"


HOSTILE_LINES = [
    pytest.param('{"dir":"request","conn":[1],"raw":"802,1,1\\r\\n"}\n', "'conn'", id="conn-list"),
    pytest.param(
        with_field(conn={"a": 1}), "'conn' must be an integer, not an object", id="conn-obj"
    ),
    pytest.param(with_field(conn="1"), "'conn' must be an integer, not a string", id="conn-str"),
    pytest.param(with_field(conn=True), "'conn' must be an integer, not a boolean", id="conn-bool"),
    pytest.param(with_field(conn=1.5), "'conn' must be an integer, not a number", id="conn-float"),
    pytest.param(with_field(conn=None), "'conn' must be an integer, not null", id="conn-null"),
    pytest.param(with_field(source={"x": 1}), "'source' must be a string", id="source-obj"),
    pytest.param(with_field(source=["client"]), "'source' must be a string", id="source-list"),
    pytest.param(with_field(peer=4000), "'peer' must be a string", id="peer-int"),
    pytest.param(with_field(ts=0), "'ts' must be a string", id="ts-int"),
    pytest.param(with_field(raw=802), "'raw' must be a string", id="raw-int"),
    pytest.param(with_field(raw=None), "'raw' must be a string", id="raw-null"),
    pytest.param(with_field(raw="802€\r\n"), "'raw' holds a character over U+00FF", id="raw-€"),
    pytest.param(with_field(record=["802"]), "'record' must be a string or null", id="rec-list"),
    pytest.param(with_field(record="8\u4e0002"), "'record' holds a character", id="rec-cjk"),
    pytest.param(with_field(decoded=[1]), "'decoded' must be an object or null", id="decoded-list"),
    pytest.param(with_field(decoded="ok"), "'decoded' must be an object or null", id="decoded-str"),
    pytest.param(with_field(error=1), "'error' must be a string or null", id="error-int"),
    pytest.param(with_field(error={"e": 1}), "'error' must be a string or null", id="error-obj"),
    pytest.param(with_field(note=[]), "'note' must be a string or null", id="note-list"),
    pytest.param(with_field(partial="yes"), "'partial' must be true or false", id="partial-str"),
    pytest.param(with_field(partial=1), "'partial' must be true or false", id="partial-int"),
    pytest.param(with_field(dir=["request"]), "'dir' must be a string", id="dir-list"),
    pytest.param(with_field(dir="sideways"), "'dir' 'sideways' is none of", id="dir-unknown"),
    pytest.param('{"conn": 1}\n', "no 'dir' key", id="no-dir"),
    pytest.param("[1, 2]\n", "an array, not an object", id="array"),
    pytest.param('"request"\n', "a string, not an object", id="string"),
    pytest.param("null\n", "null, not an object", id="null"),
    pytest.param("802,1,1\n", "not a JSON trace record", id="not-json"),
    pytest.param('{"dir": "open", \n', "not a JSON trace record", id="cut-json"),
    pytest.param("[" * 100_000 + "]" * 100_000 + "\n", "not a JSON", id="deep"),
    pytest.param('{"dir":"open","conn":' + "9" * 5000 + "}\n", "not a JSON", id="5000-digits"),
]


def write(path: Path, text: str) -> Path:
    path.write_bytes(text.encode("utf-8"))
    return path


@pytest.mark.parametrize(("line", "problem"), HOSTILE_LINES)
def test_iter_trace_refuses_a_hostile_line_naming_file_and_line(
    tmp_path: Path, line: str, problem: str
) -> None:
    path = write(tmp_path / "t.jsonl", good_line() + "\n" + line + good_line())
    with pytest.raises(TraceFormatError) as info:
        list(iter_trace(path))
    message = str(info.value)
    assert message.startswith(f"{path}:3: "), message
    assert problem in message
    assert len(message) < 400
    with pytest.raises(TraceFormatError, match=":3: "):
        list(read_trace(path))


@pytest.mark.parametrize(("line", "problem"), HOSTILE_LINES)
def test_profile_check_reports_a_hostile_line_and_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], line: str, problem: str
) -> None:
    path = write(tmp_path / "t.jsonl", good_line() + line)
    assert main(["profile", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"mmkuka profile check: {path}:2: " in err and problem in err
    assert "Traceback" not in err


def test_an_over_long_line_is_a_format_error_read_only_up_to_the_limit(tmp_path: Path) -> None:
    huge = json.dumps({**GOOD, "note": "x" * (MAX_TRACE_LINE + 10)}) + "\n"
    path = write(tmp_path / "t.jsonl", good_line() + huge + good_line())
    with pytest.raises(TraceFormatError, match=rf":2: line longer than {MAX_TRACE_LINE} bytes"):
        list(iter_trace(path))
    # A smaller limit, and a long line with no newline at all (not taken as cut off).
    write(path, '{"dir": "open"}\n' + "y" * 500)
    with pytest.raises(TraceFormatError, match=":2: line longer than 100 bytes"):
        list(iter_trace(path, max_line=100))
    # At the limit exactly (the newline not counted) is fine.
    line = good_line()
    write(path, line)
    assert len(list(iter_trace(path, max_line=len(line) - 1))) == 1
    with pytest.raises(TraceFormatError, match=":1: line longer"):
        list(iter_trace(path, max_line=len(line) - 2))
    with pytest.raises(ValueError, match="max_line"):
        list(iter_trace(path, max_line=0))


def test_profile_check_of_an_over_long_line_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path / "t.jsonl", good_line() + "{" + " " * (MAX_TRACE_LINE + 1) + "}\n")
    assert main(["profile", "check", str(path)]) == 2
    assert f"{path}:2: line longer than" in capsys.readouterr().err


def test_a_truncated_last_line_is_skipped(tmp_path: Path) -> None:
    path = write(tmp_path / "t.jsonl", good_line() + good_line()[:-10])
    assert [n for n, _ in iter_trace(path)] == [1]
    # Truncated hostile junk is skipped too: it is what a crash mid-write leaves.
    write(path, good_line() + '{"dir": "request", "conn": [')
    assert [n for n, _ in iter_trace(path)] == [1]


def test_profile_check_of_a_truncated_last_line_checks_the_rest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path / "t.jsonl", good_line() + good_line()[:-10])
    assert main(["profile", "check", str(path)]) == 0
    assert "all 1 record(s) decode" in capsys.readouterr().out


def test_bytes_that_are_not_utf8_do_not_crash(tmp_path: Path) -> None:
    path = tmp_path / "t.jsonl"
    path.write_bytes(good_line().encode() + b'{"dir": "open", "note": "\xff\xfe"}\n')
    records = [r for _, r in iter_trace(path)]
    assert records[1]["note"] == "\ufffd\ufffd"
    path.write_bytes(b"\xff\xfe\n")
    with pytest.raises(TraceFormatError, match=":1: not a JSON"):
        list(iter_trace(path))


def test_what_the_writers_write_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "t.jsonl"
    tracer = ClientTracer(TraceWriter(path))
    tracer("open", 7, "127.0.0.1:4000", b"")
    tracer("tx", 7, "127.0.0.1:4000", bytes(range(256)) + b"\r\n")
    tracer("rx", 7, "127.0.0.1:4000", b"802,8101\r\n")
    tracer("close", 7, "127.0.0.1:4000", b"")
    assert tracer.writer is not None
    tracer.writer.close()
    records = [r for _, r in iter_trace(path)]
    assert records[0]["dir"] == "open" and records[-1]["dir"] == "close"
    assert all(r["conn"] == 7 for r in records)
