"""``mmkuka send``: raw lines out, replies printed raw and decoded, exit codes.

Every server here is on 127.0.0.1 port 0: a small scripted line server in this file,
or the emulator. ``--xml`` tests write a temporary XML that names 127.0.0.1.
"""

from __future__ import annotations

import io
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from netutil import LineServer

from mmkuka._cli import main
from mmkuka._trace import read_trace
from mmkuka.emulator import Emulator

REPO = Path(__file__).resolve().parents[2]
REPLIES = {
    b"800": b"800,8105\r\n",
    b"802": b"802,8101\r\n",
    b"803": b"803,8102,1,0,2,3\r\n",
    b"804": b"804,8005\r\n",
    b"805": b"805,8104,junk\r\n",  # a success reply with an output the profile lacks
}


def answer(line: bytes) -> bytes | None:
    head = line.split(b",")[0]
    return REPLIES.get(head, head + b",8002\r\n")


@pytest.fixture
def server() -> Iterator[LineServer]:
    srv = LineServer(answer)
    yield srv
    srv.close()


@pytest.fixture
def silent() -> Iterator[LineServer]:
    srv = LineServer(lambda line: None)
    yield srv
    srv.close()


def send(port: int, *lines: str, extra: tuple[str, ...] = ()) -> int:
    return main(["send", "--host", "127.0.0.1", "--port", str(port), "--timeout", "2",
                 *extra, *lines])  # fmt: skip


def stdin(monkeypatch: pytest.MonkeyPatch, data: bytes) -> None:
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(data)))


# -- against the scripted server ------------------------------------------------------


def test_single_line_prints_request_reply_and_meaning(
    server: LineServer, capsys: pytest.CaptureFixture[str]
) -> None:
    assert send(server.port, "803,1") == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "> 803,1\\r\\n"
    assert out[1] == "< 803,8102,1,0,2,3\\r\\n"
    assert out[2] == "  = MSR_End_Measure  status 8102 OK: measurement task ended and judged"
    assert [line.strip() for line in out[3:]] == [
        "Judge = 1", "Failed_Count1 = 0", "Failed_Count2 = 2", "Failed_Count3 = 3",
    ]  # fmt: skip
    assert server.received == [b"803,1\r\n"]


def test_error_status_exits_1(server: LineServer, capsys: pytest.CaptureFixture[str]) -> None:
    assert send(server.port, "800,1,1", "804,1,SN1") == 1
    out = capsys.readouterr().out
    assert "status 8005 ERROR: measurement task not started" in out
    assert "status 8105 OK: project switched" in out


def test_undecodable_reply_is_printed_raw_flagged_and_exits_2(
    server: LineServer, capsys: pytest.CaptureFixture[str]
) -> None:
    assert send(server.port, "805,1,SN1", "999,1", "804,1,SN1") == 2
    out = capsys.readouterr().out
    assert "< 805,8104,junk\\r\\n" in out
    assert "! not decodable: " in out and "carries 1 output field(s)" in out
    assert "< 999,8002\\r\\n" in out and "unknown command code '999'" in out
    assert "(note: the profile would not accept this request: unknown command code" in out
    assert "status 8005 ERROR" in out  # the batch goes on after a bad reply


@pytest.mark.slow
def test_no_reply_exits_2_within_the_timeout(
    silent: LineServer, capsys: pytest.CaptureFixture[str]
) -> None:
    start = time.monotonic()
    code = main(["send", "--port", str(silent.port), "--timeout", "0.4", "802,1,1"])
    elapsed = time.monotonic() - start
    assert code == 2
    assert 0.3 < elapsed < 2.0
    assert "! no reply: no complete reply" in capsys.readouterr().out


@pytest.mark.slow
def test_partial_reply_is_shown_then_reported_missing(
    capsys: pytest.CaptureFixture[str],
) -> None:
    srv = LineServer(lambda line: b"802,81")
    try:
        assert main(["send", "--port", str(srv.port), "--timeout", "0.3", "802,1,1"]) == 2
    finally:
        srv.close()
    out = capsys.readouterr().out
    assert "< 802,81\n" in out and "! no reply:" in out and "6 byte(s)" in out


@pytest.mark.slow
def test_connection_refused_exits_2_promptly(capsys: pytest.CaptureFixture[str]) -> None:
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))  # bound, never listening: connects are refused
    try:
        start = time.monotonic()
        code = main(["send", "--port", str(holder.getsockname()[1]), "--timeout", "1",
                     "800,1,1", "802,1,1"])  # fmt: skip
        assert time.monotonic() - start < 3.0
    finally:
        holder.close()
    assert code == 2
    out = capsys.readouterr().out
    assert "! connection failed:" in out and "stopping" in out
    assert "802,1,1" not in out  # the batch stops at a dead server


def test_stdin_batch(
    server: LineServer, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    stdin(monkeypatch, b"800,1,1\r\n\n   \n802,1,1\n803,1")
    assert send(server.port, "-") == 0
    out = capsys.readouterr().out
    assert out.count("> ") == 3 and out.count(" OK: ") == 3
    assert b"".join(server.received) == b"800,1,1\r\n802,1,1\r\n803,1\r\n"
    assert server.connections == 3  # per-command, like the KUKA routines


def test_stdin_line_with_cr_inside_is_refused_and_the_rest_sent(
    server: LineServer, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    stdin(monkeypatch, b"800,1\r,1\n802,1,1\n")
    assert send(server.port, "-") == 2
    out = capsys.readouterr().out
    assert "! refused b'800,1\\r,1': the line holds CR at offset 5" in out
    assert b"".join(server.received) == b"802,1,1\r\n"


def test_persistent_uses_one_connection(
    server: LineServer, capsys: pytest.CaptureFixture[str]
) -> None:
    assert send(server.port, "800,1,1", "802,1,1", "803,1", extra=("--persistent",)) == 0
    assert server.connections == 1
    assert server.received == [b"800,1,1\r\n802,1,1\r\n803,1\r\n"]


def test_argument_with_newline_refuses_the_whole_batch(
    server: LineServer, capsys: pytest.CaptureFixture[str]
) -> None:
    assert send(server.port, "800,1,1", "802,1\n,1") == 2
    err = capsys.readouterr().err
    assert "line 2" in err and "LF at offset 5" in err
    assert server.connections == 0  # nothing was sent


@pytest.mark.parametrize("name, sent", [("cr", b"800,1,1\r"), ("lf", b"800,1,1\n")])
def test_terminator_option(
    server: LineServer, capsys: pytest.CaptureFixture[str], name: str, sent: bytes
) -> None:
    assert send(server.port, "800,1,1", extra=("--terminator", name)) == 0
    assert server.received == [sent]


def test_terminator_from_profile(
    server: LineServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = tmp_path / "p.toml"
    profile.write_text('request_terminator = "\\r"\n')
    assert send(server.port, "800,1,1", extra=("--profile", str(profile))) == 0
    assert server.received == [b"800,1,1\r"]


def loopback_xml(tmp_path: Path, port: int, receive_ms: int = 5000) -> Path:
    text = (REPO / "XML_Kuka_MSR.xml").read_text()
    text = text.replace("192.168.174.1", "127.0.0.1").replace("<PORT>4000<", f"<PORT>{port}<")
    text = text.replace('Receive="5000"', f'Receive="{receive_ms}"')
    assert "127.0.0.1" in text and str(port) in text
    path = tmp_path / "XML_Loopback.xml"
    path.write_text(text)
    return path


@pytest.mark.slow
def test_xml_names_the_server_and_the_default_timeout(
    server: LineServer, silent: LineServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["send", "--xml", str(loopback_xml(tmp_path, server.port)), "802,1,1"]) == 0
    assert server.received == [b"802,1,1\r\n"]
    xml = loopback_xml(tmp_path, silent.port, receive_ms=300)
    start = time.monotonic()
    assert main(["send", "--xml", str(xml), "802,1,1"]) == 2  # the XML's 300 ms Receive
    assert time.monotonic() - start < 2.0


def test_host_port_override_the_xml(
    server: LineServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    xml = loopback_xml(tmp_path, 9)  # port 9 is never used: --port wins
    assert main(["send", "--xml", str(xml), "--port", str(server.port), "800,1,1"]) == 0


def test_trace_option_records_the_exchange(
    server: LineServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = tmp_path / "send.jsonl"
    assert send(server.port, "800,1,1", "804,1,X", extra=("--trace", str(trace))) == 1
    records = [r for r in read_trace(trace) if r["dir"] in ("request", "reply")]
    assert [r["record"] for r in records] == ["800,1,1", "800,8105", "804,1,X", "804,8005"]
    assert {r["source"] for r in records} == {"client"}


def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["send", "--port", "70000", "800,1,1"]) == 2
    assert capsys.readouterr().err == "mmkuka send: --port 70000: must be a port number 1..65534\n"
    assert main(["send", "--host", "a b", "800,1,1"]) == 2
    assert capsys.readouterr().err.startswith("mmkuka send: --host: 'a b' is not an IP address")
    assert main(["send", "--port", "1", "800,1,1", "-"]) == 2
    assert main(["send", "--port", "1", "--timeout", "0", "800,1,1"]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[commands.NoSuch]\n")
    assert main(["send", "--port", "1", "--profile", str(bad), "800,1,1"]) == 2
    assert "unknown command" in capsys.readouterr().err
    assert main(["send", "--xml", str(tmp_path / "missing.xml"), "800,1,1"]) == 2


def test_help_states_the_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["send", "--help"])
    out = capsys.readouterr().out
    assert "exit status:" in out
    assert "0  every line got a reply with a success status" in out
    assert "1  some reply had an error status" in out
    assert "2  some reply was missing or not decodable" in out


@pytest.mark.slow
def test_send_as_a_real_subprocess(server: LineServer) -> None:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    }
    done = subprocess.run(
        [sys.executable, "-m", "mmkuka._cli", "send", "--port", str(server.port),
         "--timeout", "2", "-"],
        input=b"800,1,1\n804,1,SN1\n", capture_output=True, env=env, timeout=30, cwd=REPO,
    )  # fmt: skip
    assert done.returncode == 1, done.stderr
    out = done.stdout.decode()
    assert "< 800,8105\\r\\n" in out and "status 8005 ERROR" in out


# -- against the emulator ---------------------------------------------------------------


@pytest.fixture(scope="module")
def emulator() -> Iterator[Emulator]:
    with Emulator() as emu:
        yield emu


def test_emulator_single_line(emulator: Emulator, capsys: pytest.CaptureFixture[str]) -> None:
    assert send(emulator.port, "800,1,1") == 0
    assert "= MSR_SW_PROJ  status 8105 OK: project switched" in capsys.readouterr().out


def test_emulator_stdin_batch_full_cycle(
    emulator: Emulator, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # The seed's call: MSR_Start_Measure(1,"zcl","ABC",2,10,20,...,80).
    stdin(monkeypatch, b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\n802,1,1\n803,1\n")
    emulator.reset()
    before = len(emulator.exchanges)
    code = send(emulator.port, "-")
    out = capsys.readouterr().out
    assert code == 0, out
    exchanges = emulator.exchanges[before:]
    assert [e.request for e in exchanges] == [
        b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80", b"802,1,1", b"803,1",
    ]  # fmt: skip
    assert len({e.conn for e in exchanges}) == 3  # one connection per line, KUKA style
    assert "MSR_Continuous_Mode = 0" in out and "Judge = 1" in out


def test_emulator_persistent(emulator: Emulator, capsys: pytest.CaptureFixture[str]) -> None:
    emulator.reset()
    before = len(emulator.exchanges)
    lines = ("801,1,part01,sn001,1,0,0,0,0,0,0,0,0", "802,1,1", "802,1,2", "803,1")
    assert send(emulator.port, *lines, extra=("--persistent",)) == 0
    out = capsys.readouterr().out
    assert out.count(" OK: ") == 4
    exchanges = emulator.exchanges[before:]
    assert len(exchanges) == 4 and len({e.conn for e in exchanges}) == 1


def test_emulator_error_status(emulator: Emulator, capsys: pytest.CaptureFixture[str]) -> None:
    emulator.reset()
    assert send(emulator.port, "802,1,1") == 1  # no task started
    assert "status 8005 ERROR: measurement task not started" in capsys.readouterr().out
    assert send(emulator.port, "802,1,abc") == 1  # the server's own 8002
    assert "status 8002 ERROR: invalid parameter" in capsys.readouterr().out


@pytest.mark.slow
def test_emulator_no_reply_exits_2_within_the_timeout(
    emulator: Emulator, capsys: pytest.CaptureFixture[str]
) -> None:
    emulator.inject("MSR_SW_PROJ", "no_reply", count=1)
    try:
        start = time.monotonic()
        code = main(["send", "--port", str(emulator.port), "--timeout", "0.4", "800,1,1"])
        assert time.monotonic() - start < 2.0
    finally:
        emulator.clear_faults()
    assert code == 2
    assert "! no reply:" in capsys.readouterr().out
