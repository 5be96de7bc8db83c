"""``mmkuka profile learn`` and :mod:`mmkuka.protocol.learn` on hand-written traces.

Each trace here is written record by record (the proxy's format), so that what the
learner must conclude, and what it must refuse to conclude, is exact. Emulator-made
traces are in test_learn_roundtrip.py; hostile files in test_learn_hostile.py.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
from tracefiles import Exchange, connection, per_command, write_trace

from mmkuka import ConfigError, InvalidArgument, ProtocolError
from mmkuka._cli import main
from mmkuka._trace import scan_trace
from mmkuka.protocol import DEFAULT_PROFILE, WireCodec, load_profile, profile_from_mapping
from mmkuka.protocol.learn import (
    LearnedProfile,
    OutputMap,
    field_kind,
    learn_profile,
    parse_map,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def learn(path: Path, maps: Sequence[str] = (), **kwargs: Any) -> LearnedProfile:
    items = ((str(path), n, r) for n, r in scan_trace(path))
    return learn_profile(items, maps=[parse_map(m) for m in maps], **kwargs)


def kinds(learned: LearnedProfile, kind: str) -> list[str]:
    return [f"{n.part}: {n.message}" for n in learned.notes if n.kind == kind]


CRLF_CYCLE: list[Exchange] = [
    (b"800,1,1\r\n", b"800,8105\r\n"),
    (b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\r\n", b"801,8100,0\r\n"),
    (b"802,1,1\r\n", b"802,8101\r\n"),
    (b"802,1,2\r\n", b"802,8006\r\n"),
    (b"804,1,SN7\r\n", b"804,8103\r\n"),
    (b"803,1\r\n", b"803,8102,1,0,0,0\r\n"),
    (b"805,1,SN7\r\n", b"805,8104\r\n"),
]


# -- unnamed reply fields in the profile ----------------------------------------------


def test_a_profile_names_reply_fields_no_output_reads_by_kind() -> None:
    profile = profile_from_mapping(
        {"commands": {"MSR_Start_Measure": {"reply": ["_text", "MSR_Continuous_Mode", "_int"]}}}
    )
    codec = WireCodec(profile)
    reply = codec.decode_reply(b"801,8100,OK,1,7")
    assert dict(reply.outputs) == {"MSR_Continuous_Mode": 1}  # the unnamed ones dropped
    with pytest.raises(ProtocolError, match="output _int: 'x' is not a decimal integer"):
        codec.decode_reply(b"801,8100,OK,1,x")
    with pytest.raises(ProtocolError, match="carries 2 output field"):
        codec.decode_reply(b"801,8100,1,7")
    # The emulator writes each unnamed kind's zero.
    assert codec.encode_reply("MSR_Start_Measure", 8100, {"MSR_Continuous_Mode": 1}) == (
        b"801,8100,,1,0\r\n"
    )
    floats = WireCodec(profile_from_mapping({"commands": {"MSR_Measure_Feature": {
        "reply": ["_float", "_float"]}}}))  # fmt: skip
    assert floats.encode_reply("MSR_Measure_Feature", 8101) == b"802,8101,0.000000,0.000000\r\n"
    # The TOML a user edits says they exist, and round-trips them.
    text = profile.to_toml()
    assert "unnamed fields: _int, _float, _text" in text
    assert profile_from_mapping(tomllib.loads(text)) == profile


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        (["_integer"], "unknown field '_integer'; available: MSR_Continuous_Mode, _int, _float"),
        (["MSR_Continuous_Mode", "MSR_Continuous_Mode"], "listed twice"),
        ("_int", "must be a list of reply output names"),
    ],
)
def test_bad_reply_entries_are_refused(reply: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        profile_from_mapping({"commands": {"MSR_Start_Measure": {"reply": reply}}}, source="p")


def test_an_unnamed_kind_may_repeat() -> None:
    profile = profile_from_mapping({"commands": {"MSR_SW_PROJ": {"reply": ["_int", "_int"]}}})
    assert profile["MSR_SW_PROJ"].reply == ("_int", "_int")


@pytest.mark.parametrize(
    ("text", "kind"),
    [("1", "int"), ("-5", "int"), ("+7", "int"), ("1.5", "float"), ("1e3", "float"),
     ("-0.000000", "float"), ("99999999999", "float"), ("abc", "text"), ("", "text"),
     ("1,5", "text"), ("nan", "text")],
)  # fmt: skip
def test_field_kinds(text: str, kind: str) -> None:
    assert field_kind(text) == kind


# -- what is learned --------------------------------------------------------------------


def comments_above(text: str, line: str) -> str:
    """The comment block just above ``line`` in ``text``, unwrapped into one string."""
    lines = text.splitlines()
    at = lines.index(line)
    block: list[str] = []
    for previous in reversed(lines[:at]):
        if not previous.startswith("#"):
            break
        block.insert(0, previous)
    return " ".join(b.removeprefix("#   ").removeprefix("# ") for b in block)


def notes(learned: LearnedProfile, part: str) -> list[str]:
    return [str(n) for n in learned.notes if n.part == part]


def test_a_default_cell_learns_the_default_profile_with_its_evidence(tmp_path: Path) -> None:
    trace = write_trace(tmp_path / "cell.jsonl", per_command(CRLF_CYCLE))
    learned = learn(trace)
    assert learned.fits and learned.records == 14
    assert learned.profile == DEFAULT_PROFILE
    assert load_profile(write_text(tmp_path / "p.toml", learned.text)) == DEFAULT_PROFILE
    text = learned.text
    assert f"#   {trace}: 7 request(s), 7 reply(s) (source proxy)" in text
    # Evidence: how many records, the lines, one example with its exact bytes; the
    # same words in the file (just above the key) and in the notes.
    assert notes(learned, "request_terminator") == [
        f"learned: request_terminator: CR LF ends the requests: CR LF in 7 record(s), lines "
        f'2..26, e.g. {trace}:2 "800,1,1\\r\\n"'
    ]
    assert comments_above(text, 'request_terminator = "\\r\\n"') == (
        f"learned: CR LF ends the requests: CR LF in 7 record(s), lines 2..26, e.g. "
        f'{trace}:2 "800,1,1\\r\\n"'
    )
    assert comments_above(text, 'request = ["Robot_ID"]') == (
        f'learned: 1 field(s): int in 1 record(s), e.g. {trace}:22 "803,1"'
    )
    assert comments_above(text, 'request = ["Robot_Id", "Piece_Sn"]').startswith(
        "learned: 2 field(s): int, text in 1 record(s)"
    )
    end = comments_above(
        text, 'reply = ["Judge", "Failed_Count1", "Failed_Count2", "Failed_Count3"]'
    )
    assert end.startswith(
        "learned: 8102 replies carry 4 field(s): int, int, int, int after the status, in 1 "
        f'record(s), e.g. {trace}:23 "803,8102,1,0,0,0" CONFIRM: a trace cannot tell which '
        "field is which output: kept in the base profile's order: Judge=1, Failed_Count1=2, "
        "Failed_Count2=3, Failed_Count3=4"
    )
    # Statuses seen and error replies.
    feature = comments_above(text, "success = 8101")
    assert feature == (
        "statuses seen: 8006 x1 (Mech-MSR not open or its project for the feature not found), "
        "8101 x1 (feature measured)"
    )
    assert (
        "# status 8006 (Mech-MSR not open or its project for the feature not found): 0 output "
        f'field(s) in 1 record(s), e.g. {trace}:15 "802,8006"'
    ) in text.replace("\n#   ", " ")
    assert len(kinds(learned, "confirm")) == 1
    # 701 was never seen: said, and left to the defaults (commented out).
    [missing] = kinds(learned, "missing")
    assert missing.startswith("[commands.MM_Calib]: no 701 request or reply")
    assert "# NOT SEEN: no 701 request or reply in the trace(s)" in text
    assert "\n# [commands.MM_Calib]\n# code = 701\n" in text


def write_text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_terminators_per_direction_a_split_cr_lf_and_nul_padding(tmp_path: Path) -> None:
    # A persistent connection: LF-only requests; replies end CR LF, one of them split
    # between CR and LF (the LF leads the next record's raw), one padded with NULs.
    rows = connection(1, [
        (b"802,1,1\n", b"802,8101\r"),
        (b"802,1,2\n", b"\n802,8101\r\n"),
        (b"803,1\n", b"\x00\x00803,8102,1,0,0,0\r\n"),
    ])  # fmt: skip
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert learned.profile.request_terminator == b"\n"
    assert learned.profile.reply_terminator == b"\r\n"
    assert learned.fits
    [nul] = [n for n in learned.notes if n.kind == "info" and "NUL" in n.message]
    assert nul.part == "reply_terminator" and "1 record(s)" in nul.message
    assert '"\\x00\\x00803,8102,1,0,0,0\\r\\n"' in nul.message


@pytest.mark.parametrize(
    ("ends", "learned_end"),
    [
        ([b"\r", b"\r", b"\r"], b"\r"),  # CR, each last on its connection
        ([b"\r\n", b"\r", b"\r\n"], b"\r\n"),  # CR last on its connection: its LF unseen
        ([b"\n", b"\n"], b"\n"),
    ],
)
def test_a_cr_last_on_its_connection_agrees_with_cr_and_cr_lf(
    tmp_path: Path, ends: list[bytes], learned_end: bytes
) -> None:
    rows = per_command([(b"802,1,1" + end, b"802,8101" + end) for end in ends])
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert learned.fits, kinds(learned, "conflict")
    assert learned.profile.request_terminator == learned_end
    assert learned.profile.reply_terminator == learned_end


def test_terminators_that_disagree_keep_the_base_and_say_so(tmp_path: Path) -> None:
    rows = per_command([(b"802,1,1\r\n", b"802,8101\r\n"), (b"802,1,1\n", b"802,8101\n"),
                        (b"802,1,1\r", b"802,8101\r")])  # fmt: skip
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert not learned.fits
    assert learned.profile.request_terminator == b"\r\n"  # the base
    conflicts = kinds(learned, "conflict")
    assert len(conflicts) == 2
    assert conflicts[0].startswith("request_terminator: requests end in different ways: CR LF in")
    assert "LF in 1 record(s)" in conflicts[0] and "kept CR LF" in conflicts[0]
    assert "# CONFLICT: requests end in different ways" in learned.text


def test_two_reply_lengths_for_one_status_is_a_conflict_naming_both(tmp_path: Path) -> None:
    rows = per_command([(b"803,1\r\n", b"803,8102,1,0,0,0\r\n")] * 3
                       + [(b"803,1\r\n", b"803,8102,1,0,0,0,9\r\n")] * 2)  # fmt: skip
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert not learned.fits
    assert learned.profile["MSR_End_Measure"] == DEFAULT_PROFILE["MSR_End_Measure"]
    [conflict] = kinds(learned, "conflict")
    assert conflict.startswith("[commands.MSR_End_Measure] reply: 8102 replies carry different")
    assert "4 field(s) in 3 record(s), lines 3..11" in conflict
    assert "5 field(s) in 2 record(s), lines 15..19" in conflict
    assert "learn each on its own" in conflict


def test_an_extra_field_is_learned_by_kind_and_marked(tmp_path: Path) -> None:
    rows = per_command([(b"801,1,a,,1,0,0,0,0,0,0,0,0\r\n", b"801,8100,0,1.5\r\n"),
                        (b"801,1,a,,1,0,0,0,0,0,0,0,0\r\n", b"801,8100,1,2\r\n"),
                        (b"802,1,1\r\n", b"802,8101,OK\r\n")])  # fmt: skip
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert learned.fits
    assert learned.profile["MSR_Start_Measure"].reply == ("MSR_Continuous_Mode", "_float")
    assert learned.profile["MSR_Measure_Feature"].reply == ("_text",)
    [confirm] = kinds(learned, "confirm")  # 802 has no output to confuse it with
    assert confirm.startswith("[commands.MSR_Start_Measure] reply: a trace cannot tell")
    assert "# field 1 (_text) carries no output the base profile names (written by its kind)" in (
        learned.text
    )


def test_fewer_fields_than_outputs_drop_the_last_and_say_so(tmp_path: Path) -> None:
    rows = per_command([(b"803,1\r\n", b"803,8102,1,0\r\n")])
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert learned.profile["MSR_End_Measure"].reply == ("Judge", "Failed_Count1")
    [confirm] = kinds(learned, "confirm")
    assert "Failed_Count2, Failed_Count3 found no field (the KRL routine reads them as 0)" in (
        confirm
    )


def test_a_value_outside_an_outputs_rule_names_a_layout_that_fits(tmp_path: Path) -> None:
    rows = per_command(
        [(b"803,1\r\n", b"803,8102,3,2,2,0\r\n"), (b"803,1\r\n", b"803,8102,0,0,0,1\r\n")]
    )
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert not learned.fits
    assert learned.profile == DEFAULT_PROFILE
    [misfit] = kinds(learned, "misfit")
    assert (
        f"field 1 holds '3' at {tmp_path / 't.jsonl'}:3, outside Judge's rule (0 or 1): "
        "Judge fits field 4;"
    ) in misfit
    assert misfit.endswith(
        "one layout that fits every value: --map Failed_Count1=1 --map Failed_Count2=2 "
        "--map Failed_Count3=3 --map Judge=4"
    )
    fixed = learn(tmp_path / "t.jsonl", ["Judge=4"])
    assert fixed.fits
    assert fixed.profile["MSR_End_Measure"].reply == (
        "Failed_Count1", "Failed_Count2", "Failed_Count3", "Judge")  # fmt: skip
    assert "# set by --map: Judge=4" in fixed.text


def test_no_arrangement_fits_is_said(tmp_path: Path) -> None:
    rows = per_command([(b"803,1\r\n", b"803,8102,3,3,3,3\r\n")])
    [misfit] = kinds(learn(write_trace(tmp_path / "t.jsonl", rows)), "misfit")
    assert misfit.endswith("no arrangement of these outputs fits every value")


def test_requests_that_the_base_cannot_read_do_not_fit(tmp_path: Path) -> None:
    rows = per_command([(b"802,1,1,0\r\n", b"802,8101\r\n"),  # a field too many
                        (b"801,1,zc-l,,1,0,0,0,0,0,0,0,0\r\n", b"801,8100,0\r\n")])  # fmt: skip
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert not learned.fits
    misfits = kinds(learned, "misfit")
    assert any(
        m.startswith("[commands.MSR_Measure_Feature] request: requests carry 3 field(s) after "
                     "the code") and "the base profile 2 (RobotID, Index_Num)" in m
        for m in misfits
    ), misfits  # fmt: skip
    assert any(
        "field 2 (Piece_Name) holds 'zc-l'" in m and "1..20 ASCII letters or digits" in m
        for m in misfits
    ), misfits
    assert learned.profile["MSR_Measure_Feature"].request == ("RobotID", "Index_Num")


def test_unknown_codes_wrong_echoes_and_bad_statuses_do_not_fit(tmp_path: Path) -> None:
    rows = per_command([(b"806,1\r\n", b"806,8101\r\n"), (b"802,1,1\r\n", b"803,8101\r\n"),
                        (b"805,1,A\r\n", b"805,OK\r\n")])  # fmt: skip
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    misfits = kinds(learned, "misfit")
    assert any("command code '806' is in no command of the profile: 2 record(s)" in m
               for m in misfits), misfits  # fmt: skip
    assert any("replies echo '803' to a '802' request: 1 record(s)" in m for m in misfits)
    assert any("records with no integer status, or not ASCII" in m and "805,OK" in m
               for m in misfits)  # fmt: skip


def test_error_replies_of_varying_length_are_noted_not_held_against(tmp_path: Path) -> None:
    rows = per_command([(b"802,1,1\r\n", b"802,8005\r\n"), (b"802,1,1\r\n", b"802,8005,0\r\n"),
                        (b"802,1,1\r\n", b"802,8101\r\n")])  # fmt: skip
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert learned.fits
    [info] = [n for n in learned.notes if n.part == "[commands.MSR_Measure_Feature] status 8005"]
    assert (
        "0 field(s) in 1 record(s)" in info.message and "1 field(s) in 1 record(s)" in info.message
    )


def test_a_success_status_never_seen_is_to_confirm(tmp_path: Path) -> None:
    rows = per_command([(b"802,1,1\r\n", b"802,8006\r\n")])
    learned = learn(write_trace(tmp_path / "t.jsonl", rows))
    assert learned.fits
    confirms = kinds(learned, "confirm")
    assert any("no reply with the success status 8101 seen" in c for c in confirms)
    assert any(m.startswith("[commands.MSR_Measure_Feature] reply: no 802,8101 reply seen")
               for m in kinds(learned, "missing"))  # fmt: skip


def test_a_base_profile_is_kept_where_nothing_is_learned(tmp_path: Path) -> None:
    base = load_profile(
        Path(__file__).resolve().parents[2] / "examples" / "profile_803_layout.toml"
    )
    rows = per_command([(b"802,1,1\r\n", b"802,8101\r\n")])
    learned = learn(write_trace(tmp_path / "t.jsonl", rows), base=base)
    # 803 was not seen: the base's layout, written out (it is not the default).
    assert learned.profile["MSR_End_Measure"] == base["MSR_End_Measure"]
    assert "\n[commands.MSR_End_Measure]\ncode = 803\n" in learned.text
    assert load_profile(write_text(tmp_path / "p.toml", learned.text)) == base
    assert f"# Base profile: {base.source}" in learned.text


# -- --map -----------------------------------------------------------------------------


def test_parse_map_forms() -> None:
    assert parse_map("Judge=4") == OutputMap("MSR_End_Measure", "Judge", 4)
    assert parse_map(" MSR_End_Measure.Judge = 4 ") == OutputMap("MSR_End_Measure", "Judge", 4)
    assert parse_map("Done=1") == OutputMap("MM_Calib", "Done", 1)


@pytest.mark.parametrize(
    ("text", "rule"),
    [
        ("Judge", "must be OUTPUT=POSITION"),
        ("Judge=", "must be OUTPUT=POSITION"),
        ("=4", "must be OUTPUT=POSITION"),
        ("Judge=four", "must be OUTPUT=POSITION"),
        ("Judge=0", "the position must be 1 or more"),
        ("Verdict=1", "'Verdict' is no reply output; outputs: MSR_Continuous_Mode, Judge"),
        ("MSR_Start_Measure.Judge=1", "'Judge' is no reply output"),
    ],
)
def test_parse_map_refuses_bad_forms(text: str, rule: str) -> None:
    with pytest.raises(InvalidArgument) as info:
        parse_map(text)
    assert info.value.parameter == "map" and info.value.value == text
    assert rule in str(info.value)


def test_maps_that_collide_or_do_not_apply(tmp_path: Path) -> None:
    trace = write_trace(
        tmp_path / "t.jsonl", per_command([(b"803,1\r\n", b"803,8102,1,0,0,0\r\n")])
    )
    with pytest.raises(InvalidArgument, match="Judge is mapped twice"):
        learn(trace, ["Judge=4", "Judge=1"])
    with pytest.raises(InvalidArgument, match="position 1 is already Judge"):
        learn(trace, ["Judge=1", "Failed_Count1=1"])
    learned = learn(trace, ["Judge=5", "MSR_Continuous_Mode=1"])
    conflicts = kinds(learned, "conflict")
    assert any("--map Judge=5 not applied: the replies carry 4 output field(s)" in c
               for c in conflicts), conflicts  # fmt: skip
    assert any("[commands.MSR_Start_Measure] reply: --map MSR_Continuous_Mode=1 not applied: no "
               "801 reply seen" in c for c in conflicts), conflicts  # fmt: skip
    assert learned.profile == DEFAULT_PROFILE


# -- the command line -----------------------------------------------------------------


def test_cli_writes_stdout_or_a_file_and_says_the_notes_on_stderr(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = write_trace(tmp_path / "cell.jsonl", per_command(CRLF_CYCLE))
    assert main(["profile", "learn", str(trace)]) == 0
    out, err = capsys.readouterr()
    assert profile_from_mapping(tomllib.loads(out)) == DEFAULT_PROFILE
    assert "mmkuka profile learn: CONFIRM: [commands.MSR_End_Measure] reply: " in err
    assert "mmkuka profile learn: NOT SEEN: [commands.MM_Calib]: " in err
    assert "learned:" not in err
    assert err.endswith(
        "mmkuka profile learn: 14 record(s) from 1 trace(s); written to stdout; the profile "
        "fits every record (1 confirm, 1 missing)\n"
    )
    target = tmp_path / "learned.toml"
    assert main(["profile", "learn", str(trace), "-o", str(target)]) == 0
    out, err = capsys.readouterr()
    assert out == "" and f"wrote {target}" in err
    assert load_profile(target) == DEFAULT_PROFILE


def test_cli_exit_1_when_the_evidence_does_not_fit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = write_trace(
        tmp_path / "t.jsonl", per_command([(b"803,1\r\n", b"803,8102,3,1,1,0\r\n")])
    )
    target = tmp_path / "p.toml"
    assert main(["profile", "learn", str(trace), "-o", str(target)]) == 1
    err = capsys.readouterr().err
    assert "mmkuka profile learn: DOES NOT FIT: [commands.MSR_End_Measure] reply: " in err
    assert "the profile does NOT fit every record (" in err
    assert load_profile(target) == DEFAULT_PROFILE  # written all the same, marked
    assert main(["profile", "learn", str(trace), "--map", "Judge=4", "-o", str(target)]) == 0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--map", "Judge"], "mmkuka profile learn: --map: map='Judge' is invalid: must be"),
        (["--map", "Judge=1", "--map", "Judge=2"], "Judge is mapped twice"),
        (["--profile", "missing.toml"], "cannot read wire profile"),
        (["-o", "no/such/dir/p.toml"], "mmkuka profile learn: cannot write no/such/dir/p.toml"),
    ],
)
def test_cli_usage_problems_exit_2_and_write_nothing(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
    message: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    trace = write_trace(tmp_path / "t.jsonl", per_command(CRLF_CYCLE))
    assert main(["profile", "learn", str(trace), *argv]) == 2
    out, err = capsys.readouterr()
    assert message in err and out == ""
    assert "Traceback" not in err


def test_cli_help_states_what_is_learned_and_the_exit_codes(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        main(["profile", "learn", "--help"])
    out = capsys.readouterr().out
    assert "--map OUTPUT=POSITION" in out
    assert "learn  0 the profile written fits every record; 1 written" in out
