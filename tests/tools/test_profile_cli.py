"""``mmkuka profile show|check``, profile file errors, and the 803-layout example.

Traces are recorded here by real clients against the emulator on 127.0.0.1 port 0,
or written by hand for the edge cases.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from mmkuka import Client, MM_Init_Socket, ProtocolError
from mmkuka._cli import main
from mmkuka._trace import make_record, read_trace
from mmkuka.emulator import Emulator, cell_from_mapping
from mmkuka.protocol import DEFAULT_PROFILE, load_profile, profile_from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[2]
PROFILE_803 = REPO / "examples" / "profile_803_layout.toml"


def _item(name: str) -> dict[str, Any]:
    return {"name": name, "nominal": 1.0, "tol1": 0.05, "tol2": 0.1, "tol3": 0.2,
            "deviation": 0.5}  # fmt: skip


# Part 1 has three items far beyond tolerance 3: Judge 0, Failed_Count = (3, 3, 3), so
# the default layout sends 803,8102,0,3,3,3 and the 803 layout 803,8102,3,3,3,0.
NG_CELL = cell_from_mapping(
    {"projects": [1], "active_project": 1,
     "parts": {"1": {"features": {"1": {"items": [_item("a"), _item("b"), _item("c")]}}}}},
    source="ng-cell",
)  # fmt: skip


def run_cycle(port: int, profile: Path | None, trace: Path) -> Any:
    with Client(host="127.0.0.1", port=port, timeout=5, profile=profile, trace=trace) as c:
        c.start_measure(1, "part01", "sn001", 1)
        c.measure_feature(1, 1)
        return c.end_measure(1)


@pytest.fixture(scope="module")
def default_trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A client trace of one NG cycle recorded under the default profile."""
    path = tmp_path_factory.mktemp("traces") / "default.jsonl"
    with Emulator(cell=NG_CELL) as emulator:
        result = run_cycle(emulator.port, None, path)
    assert (result.judge, result.failed_count) == (0, (3, 3, 3))
    return path


# -- show -----------------------------------------------------------------------------


def test_show_prints_the_default_profile_as_toml_that_round_trips(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["profile", "show"]) == 0
    text = capsys.readouterr().out
    assert "[commands.MSR_End_Measure]" in text and 'request_terminator = "\\r\\n"' in text
    assert profile_from_mapping(tomllib.loads(text)) == DEFAULT_PROFILE


def test_show_prints_an_override_and_it_round_trips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["profile", "show", "--profile", str(PROFILE_803)]) == 0
    text = capsys.readouterr().out
    assert 'reply = ["Failed_Count1", "Failed_Count2", "Failed_Count3", "Judge"]' in text
    saved = tmp_path / "saved.toml"
    saved.write_text(text)
    assert load_profile(saved) == load_profile(PROFILE_803)
    assert load_profile(saved) != DEFAULT_PROFILE


@pytest.mark.parametrize(
    "content, message",
    [
        ("[commands.MSR_Finish]\nreply = []\n", "unknown command"),
        ("[commands.803]\nreply = []\n", "code 803 is [commands.MSR_End_Measure]"),
        ("[commands.msr_end_measure]\n", "did you mean [commands.MSR_End_Measure]"),
        ('[commands.MSR_End_Measure]\nreply = ["Judge", "Verdict"]\n', "unknown field 'Verdict'"),
        ('[commands.MSR_End_Measure]\nrequest = ["Judge"]\n', "unknown field 'Judge'"),
        ("[commands.MSR_End_Measure]\nreplies = []\n", "unknown key(s) ['replies']"),
        ('request_terminator = "\\t"\n', "bad terminator"),
        ("request_terminator = '\\r\\n'\n", "single quotes keep backslashes"),
        ('reply_terminator = "CRLF"\n', 'write "\\r\\n"'),
        ('requst_terminator = "\\r"\n', "unknown key(s) ['requst_terminator']"),
        ("[commands.MSR_End_Measure]\ncode = 802\n", "both use code 802"),
        ("[commands.MSR_End_Measure\n", "invalid TOML"),
    ],
)
def test_bad_profile_files_give_clear_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str, message: str
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(content)
    assert main(["profile", "show", "--profile", str(bad)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(bad) in err


def test_missing_profile_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["profile", "check", "x.jsonl", "--profile", str(tmp_path / "no.toml")]) == 2
    assert "cannot read wire profile" in capsys.readouterr().err


# -- check ------------------------------------------------------------------------------


def test_check_passes_a_trace_under_its_own_profile(
    default_trace: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["profile", "check", str(default_trace)]) == 0
    assert capsys.readouterr().out.strip() == "all 6 record(s) decode under profile default"


def test_803_layout_flags_a_trace_recorded_under_the_default_profile(
    default_trace: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["profile", "check", str(default_trace), "--profile", str(PROFILE_803)]) == 1
    out = capsys.readouterr().out.splitlines()
    line = next(n for n, r in enumerate(read_trace(default_trace), 1)
                if r["record"] == "803,8102,0,3,3,3")  # fmt: skip
    assert out[0].startswith(f"{default_trace}:{line}: #")
    assert "reply 803,8102,0,3,3,3\\r\\n: " in out[0] and "output Judge" in out[0]
    assert out[-1] == f"1 of 6 record(s) do not decode under profile {PROFILE_803}"


def test_803_layout_makes_client_and_emulator_agree(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace, emu_log = tmp_path / "803.jsonl", tmp_path / "emu.jsonl"
    with Emulator(cell=NG_CELL, profile=PROFILE_803, log=emu_log) as emulator:
        result = run_cycle(emulator.port, PROFILE_803, trace)
        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1",
                                 port=emulator.port, profile=PROFILE_803)  # fmt: skip
        with session:
            session.MSR_Start_Measure(1, "part01", "sn002", 1)
            session.MSR_Measure_Feature(1, 1)
            out = session.MSR_End_Measure(1)
    assert (result.judge, result.failed_count, result.status) == (0, (3, 3, 3), 8102)
    assert (out.Judge, list(out.Failed_Count), out.MSR_Status) == (0, [3, 3, 3], 8102)
    wire = [r["record"] for r in read_trace(trace) if r["dir"] == "reply"]
    assert wire[-1] == "803,8102,3,3,3,0"  # the 803 layout really is on the wire
    # The trace recorded under the 803 layout checks clean against it, and is flagged
    # against the default profile; the emulator's own log checks clean as well.
    assert main(["profile", "check", str(trace), "--profile", str(PROFILE_803)]) == 0
    assert main(["profile", "check", str(emu_log), "--profile", str(PROFILE_803)]) == 0
    assert main(["profile", "check", str(trace)]) == 1
    assert "803,8102,3,3,3,0" in capsys.readouterr().out


def test_sides_that_disagree_fail_loudly(tmp_path: Path) -> None:
    with Emulator(cell=NG_CELL, profile=PROFILE_803) as emulator:
        with pytest.raises(ProtocolError, match="Judge"):
            run_cycle(emulator.port, None, tmp_path / "x.jsonl")


def write_trace(path: Path, *records: dict[str, Any], tail: str = "") -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + tail)
    return path


def rec(direction: str, raw: bytes, conn: int = 1, **extra: Any) -> dict[str, Any]:
    return make_record(source="proxy", conn=conn, peer="127.0.0.1:1", direction=direction,
                       raw=raw, **extra)  # fmt: skip


def test_check_flags_terminators_that_differ_from_the_profile(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = write_trace(
        tmp_path / "t.jsonl",
        rec("open", b""),
        rec("request", b"800,1,1\r"),
        rec("reply", b"800,8105\r"),  # CR, then its LF in the next segment: CR LF
        rec("request", b"802,1,1\r"),
        rec("reply", b"\n802,8101\r\n"),
        rec("close", b""),
    )
    assert main(["profile", "check", str(trace)]) == 1
    out = capsys.readouterr().out
    assert out.count("request_terminator is CR LF") == 2
    assert "reply_terminator" not in out
    assert main(["profile", "check", str(trace), "--ignore-terminators"]) == 0
    cr = tmp_path / "cr.toml"
    cr.write_text('request_terminator = "\\r"\n')
    assert main(["profile", "check", str(trace), "--profile", str(cr)]) == 0


def test_check_matches_replies_to_requests_per_connection(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = write_trace(
        tmp_path / "m.jsonl",
        rec("request", b"802,1,1\r\n", conn=1),
        rec("request", b"803,1\r\n", conn=2),
        rec("reply", b"803,8102,1,0,0,0\r\n", conn=2),
        rec("reply", b"803,8102,1,0,0,0\r\n", conn=1),  # answers 802 with 803: wrong echo
    )
    assert main(["profile", "check", str(trace)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and out[0].startswith(f"{trace}:4: #1 reply")
    assert "expected 802" in out[0]


def test_check_flags_partial_and_undecodable_records(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = write_trace(
        tmp_path / "p.jsonl",
        rec("request", b"999,1\r\n"),
        rec("reply", b"999,8002\r\n"),
        rec("request", b"802,1,1\r\n"),
        rec("reply", b"802,81", error="connection closed in the middle", partial=True),
        tail='{"dir": "request", "raw": "cut off by a cra',  # a truncated last line
    )
    assert main(["profile", "check", str(trace)]) == 1
    out = capsys.readouterr().out
    assert ":1: #1 request 999,1\\r\\n: unknown command code '999'" in out
    assert ":2: #1 reply 999,8002\\r\\n: " in out
    assert ":4: #1 reply 802,81: no record end: connection closed in the middle" in out
    assert "3 of 4 record(s)" in out


def test_check_unreadable_traces_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["profile", "check", str(tmp_path / "missing.jsonl")]) == 2
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"dir": "open"}\nnot json\n')
    assert main(["profile", "check", str(bad)]) == 2
    assert f"{bad}:2" in capsys.readouterr().err


def test_check_of_an_empty_trace_warns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = write_trace(tmp_path / "e.jsonl", rec("open", b""), rec("close", b""))
    assert main(["profile", "check", str(empty)]) == 0
    assert "no request or reply records" in capsys.readouterr().err


def test_help_states_the_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["profile", "check", "--help"])
    out = capsys.readouterr().out
    assert "0 every record decodes, 1 some record does not, 2 unreadable" in out
