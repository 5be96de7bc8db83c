"""The trace format: framing chunks into records, decoding, display, client traces.

Sans-IO tests feed :class:`WireTracer` chunks directly; the client tests run a tiny
scripted server on 127.0.0.1 port 0 (never any other address).
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from netutil import LineServer

from mmkuka import Client, MM_Init_Socket
from mmkuka._errors import ReplyTimeout
from mmkuka._trace import (
    ClientTracer,
    TraceFormatError,
    TraceWriter,
    WireTracer,
    format_record,
    iter_trace,
    make_record,
    read_trace,
    show_bytes,
)
from mmkuka.protocol import default_codec, load_profile

REPLIES = {
    b"800": b"800,8105\r\n",
    b"802": b"802,8101\r\n",
    b"803": b"803,8102,1,0,0,0\r\n",
    b"804": b"804,8005\r\n",
}


def answer(line: bytes) -> bytes | None:
    return REPLIES.get(line.split(b",")[0], line.split(b",")[0] + b",8002\r\n")


@pytest.fixture
def server() -> Iterator[LineServer]:
    srv = LineServer(answer)
    yield srv
    srv.close()


def collect() -> tuple[list[dict[str, Any]], WireTracer]:
    out: list[dict[str, Any]] = []
    return out, WireTracer(None, source="proxy", on_record=out.append)


# -- framing -------------------------------------------------------------------------


def test_split_chunks_frame_into_one_record_with_exact_raw() -> None:
    records, tracer = collect()
    tracer.open(1, "127.0.0.1:5")
    for chunk in (b"80", b"2,1", b",1", b"\r\n"):
        tracer.feed(1, "127.0.0.1:5", "request", chunk)
    lines = [r for r in records if r["dir"] == "request"]
    assert len(lines) == 1
    assert lines[0]["raw"] == "802,1,1\r\n"
    assert lines[0]["record"] == "802,1,1"
    assert lines[0]["decoded"] == {
        "routine": "MSR_Measure_Feature",
        "code": 802,
        "args": {"RobotID": 1, "Index_Num": 1},
    }
    assert lines[0]["error"] is None


def test_cr_only_records_and_raw_concatenation_is_the_stream() -> None:
    records, tracer = collect()
    stream = b"802,8101\r803,8102,1,0,0,0\r\n\n800,8105\n"
    tracer.feed(1, "p", "request", b"802,1,1\r\n")  # so the first reply is matched to 802
    for i in range(0, len(stream), 3):
        tracer.feed(1, "p", "reply", stream[i : i + 3])
    replies = [r for r in records if r["dir"] == "reply"]
    assert [r["record"] for r in replies] == ["802,8101", "803,8102,1,0,0,0", "800,8105"]
    assert "".join(r["raw"] for r in replies).encode("latin-1") == stream
    assert replies[0]["raw"] == "802,8101\r"
    assert replies[0]["decoded"]["status"] == 8101
    # the only request was answered: later replies are decoded by their own code
    assert replies[1]["decoded"]["routine"] == "MSR_End_Measure"


def test_pipelined_replies_answer_the_oldest_open_request() -> None:
    records, tracer = collect()
    tracer.feed(1, "p", "request", b"800,1,1\r\n803,1\r\n")
    tracer.feed(1, "p", "reply", b"800,8105\r\n803,8102,1,0,0,0\r\n800,8105\r\n")
    replies = [r for r in records if r["dir"] == "reply"]
    assert [r["decoded"]["routine"] for r in replies] == [
        "MSR_SW_PROJ", "MSR_End_Measure", "MSR_SW_PROJ",
    ]  # fmt: skip


def test_reply_is_matched_to_the_request_before_it_on_its_connection() -> None:
    records, tracer = collect()
    tracer.feed(1, "p", "request", b"803,1\r\n")
    tracer.feed(2, "p", "request", b"802,1,1\r\n")
    tracer.feed(1, "p", "reply", b"803,8102,0,2,1,0\r\n")
    tracer.feed(2, "p", "reply", b"803,8102,0,2,1,0\r\n")
    one, two = [r for r in records if r["dir"] == "reply"]
    assert one["decoded"]["outputs"] == {
        "Judge": 0, "Failed_Count1": 2, "Failed_Count2": 1, "Failed_Count3": 0,
    }  # fmt: skip
    assert one["decoded"]["description"] == "measurement task ended and judged"
    assert two["decoded"] is None and "echoes command '803'" in two["error"]


def test_undecodable_records_are_marked_never_raised() -> None:
    records, tracer = collect()
    tracer.feed(1, "p", "request", b"999,1\r\nabc\xff\r\n801,1\r\n")
    tracer.feed(2, "p", "reply", b"803,8102,7\r\n803,xx\r\n")  # no request: by code
    assert all(r["decoded"] is None and r["error"] for r in records)
    assert "unknown command code '999'" in records[0]["error"]
    assert records[1]["raw"] == "abc\xff\r\n"  # any byte survives (Latin-1)
    assert "takes 12" in records[2]["error"]
    assert "carries 1 output field(s)" in records[3]["error"]
    assert "status" in records[4]["error"]


def test_error_status_reply_decodes_with_zero_outputs() -> None:
    records, tracer = collect()
    tracer.feed(1, "p", "request", b"803,1\r\n")
    tracer.feed(1, "p", "reply", b"803,8005\r\n")
    decoded = records[-1]["decoded"]
    assert decoded["ok"] is False and decoded["status"] == 8005
    assert decoded["description"] == "measurement task not started"
    assert decoded["outputs"] == {}


def test_partial_record_at_close_is_reported_as_partial() -> None:
    records, tracer = collect()
    tracer.open(4, "p")
    tracer.feed(4, "p", "reply", b"803,81")
    tracer.close(4, "p")
    partial = records[1]
    assert partial["dir"] == "reply" and partial["partial"] is True
    assert partial["raw"] == "803,81" and "middle of a record" in partial["error"]
    assert records[-1]["dir"] == "close"
    assert "partial" not in records[0]  # optional key: only on cut-off records


def test_blank_leftover_at_eof_is_not_a_record() -> None:
    records, tracer = collect()
    tracer.feed(1, "p", "reply", b"800,8105\r")
    tracer.feed(1, "p", "reply", b"\n")
    tracer.feed(1, "p", "reply", b"")  # EOF
    tracer.close(1, "p")
    assert [r["dir"] for r in records] == ["reply", "close"]


def test_overflow_without_record_end_gives_an_error_record_and_recovers() -> None:
    records: list[dict[str, Any]] = []
    tracer = WireTracer(None, source="proxy", limit=16, on_record=records.append)
    tracer.feed(1, "p", "request", b"x" * 40)
    tracer.feed(1, "p", "request", b"800,1,1\r\n")
    assert records[0]["partial"] is True and "BUFFSIZE" in records[0]["error"]
    assert records[1]["record"] == "800,1,1" and records[1]["error"] is None


def test_profile_decides_what_decodes() -> None:
    profile = load_profile(Path(__file__).parents[2] / "examples" / "profile_803_layout.toml")
    records: list[dict[str, Any]] = []
    tracer = WireTracer(None, source="client", profile=profile, on_record=records.append)
    tracer.feed(1, "p", "request", b"803,1\r\n")
    tracer.feed(1, "p", "reply", b"803,8102,2,1,0,0\r\n803,8102,0,2,1,3\r\n")
    assert records[1]["decoded"]["outputs"]["Failed_Count1"] == 2
    assert records[1]["decoded"]["outputs"]["Judge"] == 0
    assert "Judge" in records[2]["error"]


def test_bad_direction_is_a_programming_error() -> None:
    _, tracer = collect()
    with pytest.raises(ValueError, match="direction"):
        tracer.feed(1, "p", "sideways", b"x")


# -- the file format -----------------------------------------------------------------


def test_make_record_has_every_key_and_writer_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "t.jsonl"
    record = make_record(source="proxy", conn=3, peer="127.0.0.1:9", direction="request",
                         raw=b"802,1,1\r\n")  # fmt: skip
    assert set(record) == {"ts", "source", "conn", "peer", "dir", "raw", "record", "decoded",
                           "error"}  # fmt: skip
    assert record["record"] == "802,1,1"
    with TraceWriter(path) as writer:
        writer.write(record)
        writer.write(make_record(source="proxy", conn=3, peer="p", direction="close", note="n"))
    assert list(read_trace(path)) == [record, json.loads(path.read_text().splitlines()[1])]
    assert [n for n, _ in iter_trace(path)] == [1, 2]


def test_iter_trace_names_the_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text('{"dir":"open","conn":1}\nnot json\n')
    with pytest.raises(TraceFormatError, match=r"bad.jsonl:2"):
        list(iter_trace(path))
    path.write_text('[1, 2]\n{"dir": "open"}\n{"dir": "cut off')  # last line truncated
    with pytest.raises(TraceFormatError, match=r":1: not a trace record"):
        list(iter_trace(path))
    path.write_text('{"dir": "open"}\n{"dir": "cut off')
    assert len(list(iter_trace(path))) == 1


def test_format_record_is_one_readable_line() -> None:
    records, tracer = collect()
    tracer.open(3, "127.0.0.1:5555", note="robot -> target")
    tracer.feed(3, "127.0.0.1:5555", "request", b"802,1,1\r\n")
    tracer.feed(3, "127.0.0.1:5555", "reply", b"802,8101\r\n803,x\r")
    lines = [format_record(r) for r in records]
    assert all("\n" not in line for line in lines)
    assert lines[0].endswith("#3 open 127.0.0.1:5555 (robot -> target)")
    assert "#3 robot>server 802,1,1\\r\\n  MSR_Measure_Feature RobotID=1 Index_Num=1" in lines[1]
    assert "server>robot 802,8101\\r\\n  MSR_Measure_Feature status 8101 OK" in lines[2]
    assert "[UNDECODED: " in lines[3]
    assert lines[1][2] == ":" and lines[1][8] == "."  # HH:MM:SS.mmm


def test_show_bytes_escapes_everything_unprintable() -> None:
    assert show_bytes(b"a,\r\n\t\x00\\\xff") == "a,\\r\\n\\t\\x00\\\\\\xff"


def test_client_trace_records_its_exchange(tmp_path: Path, server: LineServer) -> None:
    path = tmp_path / "client.jsonl"
    client = Client(host="127.0.0.1", port=server.port, timeout=2, trace=path)
    client.switch_project(1, 1)
    client.end_measure(1)
    client.close()
    records = list(read_trace(path))
    assert {r["source"] for r in records} == {"client"}
    assert [r["dir"] for r in records] == ["open", "request", "reply", "close"] * 2
    assert records[1]["raw"] == "800,1,1\r\n"
    assert records[5]["raw"] == "803,1\r\n"
    assert records[6]["decoded"]["outputs"]["Judge"] == 1
    assert records[0]["peer"] == f"127.0.0.1:{server.port}"
    assert records[0]["conn"] != records[4]["conn"]
    assert client.tracer is not None and client.tracer.writer is not None
    assert client.tracer.writer._stream.closed  # close() closed the file it opened


@pytest.mark.slow
def test_client_trace_persistent_and_failed_reply(tmp_path: Path) -> None:
    srv = LineServer(lambda line: b"802,81" if line.startswith(b"802") else answer(line))
    path = tmp_path / "p.jsonl"
    try:
        with Client(host="127.0.0.1", port=srv.port, timeout=0.5, persistent=True,
                    trace=str(path)) as client:  # fmt: skip
            client.switch_project(1, 1)
            with pytest.raises(ReplyTimeout):
                client.measure_feature(1, 1)
    finally:
        srv.close()
    records = list(read_trace(path))
    dirs = [r["dir"] for r in records]
    assert dirs == ["open", "request", "reply", "request", "reply", "close"]
    assert records[4]["partial"] is True and records[4]["raw"] == "802,81"


def test_client_leaves_a_given_writer_open_and_tees_the_observer(
    tmp_path: Path, server: LineServer
) -> None:
    events: list[str] = []
    stream = io.StringIO()
    writer = TraceWriter(stream)
    with Client(host="127.0.0.1", port=server.port, timeout=2, trace=writer,
                observer=lambda e, c, p, d: events.append(e)) as client:  # fmt: skip
        client.switch_project(1, 1)
    assert events == ["open", "tx", "rx", "close"]
    writer.write(make_record(source="client", conn=0, peer="p", direction="open"))
    assert len(stream.getvalue().splitlines()) == 5


def test_client_tracer_records_connection_events() -> None:
    records: list[dict[str, Any]] = []
    tracer = ClientTracer(None, on_record=records.append)
    codec = default_codec()
    tracer("open", 1, "p", None)
    tracer("request", 1, "p", codec.request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1}))
    tracer("reply", 1, "p", codec.decode_reply(b"800,8105", "MSR_SW_PROJ", b"800,8105\r\n"))
    tracer("eof", 1, "p", None)  # implied by what follows: nothing written
    tracer("close", 1, "p", None)
    assert [r["dir"] for r in records] == ["open", "request", "reply", "close"]
    assert records[1]["raw"] == "800,1,1\r\n" and records[2]["raw"] == "800,8105\r\n"
    assert records[2]["decoded"]["ok"] is True


def test_mm_init_socket_trace(tmp_path: Path, server: LineServer) -> None:
    path = tmp_path / "krl.jsonl"
    session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 2, host="127.0.0.1", port=server.port,
                             trace=path)  # fmt: skip
    assert session.MSR_SW_PROJ(1, 1) == 8105
    assert session.MSR_Set_Piece_Info(1, "SN1") == 8005
    session.close()
    records = [r for r in read_trace(path) if r["dir"] == "reply"]
    assert [r["decoded"]["status"] for r in records] == [8105, 8005]
    assert records[1]["decoded"]["ok"] is False
