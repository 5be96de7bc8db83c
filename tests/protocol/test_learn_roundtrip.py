"""Round trip: a cell under a non-default profile, captured, learned back.

The emulator plays the cell (127.0.0.1, port 0) under a profile the learner is not
told; the KRL routines run whole cycles against it with the same profile and a trace;
``mmkuka profile learn`` must give that profile back in everything the cycles
exercise (here: every command, 701 included), and ``mmkuka profile check`` must pass
with the learned profile and fail, naming the records, with the default one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import mmkuka
from mmkuka import MM_Init_Socket
from mmkuka._cli import main
from mmkuka._trace import scan_trace
from mmkuka.emulator import Emulator, cell_from_mapping
from mmkuka.protocol import DEFAULT_PROFILE, WireProfile, load_profile, profile_from_mapping
from mmkuka.protocol.learn import learn_profile, parse_map


def _item(name: str, deviation: float) -> dict[str, Any]:
    return {"name": name, "nominal": 1.0, "tol1": 0.05, "tol2": 0.1, "tol3": 0.2,
            "deviation": deviation}  # fmt: skip


# Part 1 is judged NG with Failed_Count (2, 2, 2): a 2 where the default layout reads
# Judge (0 or 1) tells the layouts apart. Part 2 is judged OK.
CELL = cell_from_mapping(
    {
        "projects": [1, 2], "active_project": 1,
        "parts": {
            "1": {"features": {"1": {"items": [_item("a", 0.5), _item("b", 0.5)]},
                               "2": {"items": [_item("c", 0.0)]}}},
            "2": {"features": {"1": {"items": [_item("d", 0.0)]}}},
        },
    },
    source="roundtrip-cell",
)  # fmt: skip

LAYOUT_803 = {"MSR_End_Measure": {"reply": ["Failed_Count1", "Failed_Count2",
                                            "Failed_Count3", "Judge"]}}  # fmt: skip
EXTRA_801 = {"MSR_Start_Measure": {"reply": ["MSR_Continuous_Mode", "_int"]}}
CR_ONLY = {"request_terminator": "\r", "reply_terminator": "\r"}

SOURCES: dict[str, dict[str, Any]] = {
    "803-layout": {"commands": LAYOUT_803},
    "cr-only": CR_ONLY,
    "801-extra-field": {"commands": EXTRA_801},
    "all-three": {**CR_ONLY, "commands": {**LAYOUT_803, **EXTRA_801}},
    "lf-and-text-field": {
        "request_terminator": "\n",
        "reply_terminator": "\n",
        "commands": {"MSR_Measure_Feature": {"reply": ["_text"]}},
    },
}
# What the engineer tells the learner: which field is Judge (a trace cannot say).
MAPS = {"803-layout": ["Judge=4"], "all-three": ["Judge=4"]}


def krl_cycles(port: int, profile: WireProfile, trace: Path) -> None:
    """Two parts through the full KRL sequence, an error, and a calibration."""
    session = MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1", port=port, profile=profile, trace=trace
    )
    try:
        assert mmkuka.MSR_SW_PROJ(1, 1) == 8105
        out = mmkuka.MSR_Start_Measure(1, "zcl", "", 2, 10, 20, 30, 40, 50, 60, 70, 80)
        assert out.MSR_Status == 8100
        assert mmkuka.MSR_Measure_Feature(1, 1) == 8101
        assert mmkuka.MSR_Measure_Feature(1, 2) == 8101
        assert mmkuka.MSR_Measure_Feature(1, 9) == 8006  # no such feature
        assert mmkuka.MSR_Set_Piece_Info(1, "ABC") == 8103
        end = mmkuka.MSR_End_Measure(1)
        assert (end.Judge, list(end.Failed_Count), end.MSR_Status) == (0, [2, 2, 2], 8102)
        assert mmkuka.MSR_End_Measure(1).MSR_Status == 8005  # no open task
        assert mmkuka.MSR_View_Piece_Data(1, "ABC") == 8104
        assert mmkuka.MSR_Start_Measure(2, "p2", "S2", 1, 0, 0, 0, 0, 0, 0, 0, 0).MSR_Status == 8100
        assert mmkuka.MSR_Measure_Feature(2, 1) == 8101
        assert mmkuka.MSR_End_Measure(2).Judge == 1
        assert mmkuka.MM_Calib(1, 1, 0, 0) == 7101
    finally:
        session.close()


def capture(tmp_path: Path, source: WireProfile) -> tuple[Path, Path]:
    client, emulator_log = tmp_path / "client.jsonl", tmp_path / "emulator.jsonl"
    with Emulator(cell=CELL, profile=source, log=emulator_log) as emulator:
        krl_cycles(emulator.port, source, client)
    return client, emulator_log


def learn(path: Path, maps: list[str]) -> Any:
    items = ((str(path), n, r) for n, r in scan_trace(path))
    return learn_profile(items, maps=[parse_map(m) for m in maps])


@pytest.mark.parametrize("name", list(SOURCES))
def test_a_capture_learns_back_into_the_profile_it_was_made_with(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    source = profile_from_mapping(SOURCES[name], source=name)
    assert source != DEFAULT_PROFILE
    maps = MAPS.get(name, [])
    client, emulator_log = capture(tmp_path, source)
    for trace in (client, emulator_log):  # the robot's side and the server's
        learned = learn(trace, maps)
        assert learned.profile == source, learned.text
        assert learned.fits, [str(n) for n in learned.notes if n.problem]
        assert not [n for n in learned.notes if n.kind == "missing"]  # every command seen
        # The CLI writes the same profile, and it loads back equal.
        written = tmp_path / f"learned-{trace.stem}.toml"
        argv = ["profile", "learn", str(trace), "-o", str(written)]
        assert main([*argv, *(f"--map={m}" for m in maps)]) == 0
        assert written.read_text() == learned.text
        assert load_profile(written) == source
    capsys.readouterr()
    # check: the learned profile passes on its traces; the default one fails them.
    for trace in (client, emulator_log):
        assert main(["profile", "check", str(trace), "--profile", str(written)]) == 0
        assert "decode under profile" in capsys.readouterr().out
        assert main(["profile", "check", str(trace)]) == 1
        out = capsys.readouterr().out
        for line in differing_lines(trace, source):
            assert f"{trace}:{line}: " in out, (line, out)


def differing_lines(trace: Path, source: WireProfile) -> list[int]:
    """Lines of the records the default profile must flag.

    Every record of a direction whose terminator differs; every success reply of a
    command whose reply length differs; and, for a reordered reply, the ones holding
    a value the default layout cannot read (a reorder is otherwise invisible).
    """
    ends = {
        "request": source.request_terminator != DEFAULT_PROFILE.request_terminator,
        "reply": source.reply_terminator != DEFAULT_PROFILE.reply_terminator,
    }
    lines = []
    for number, record in scan_trace(trace):
        assert isinstance(record, dict)
        direction = record["dir"]
        if direction not in ends:
            continue
        fields = record["record"].split(",")
        flagged = ends[direction]
        command = DEFAULT_PROFILE.by_code[int(fields[0])]
        if direction == "reply" and int(fields[1]) == command.success:
            theirs = source[command.routine].reply
            if len(theirs) != len(command.reply):
                flagged = True
            elif theirs != command.reply:
                rules = [command.spec.outputs[name] for name in command.reply]
                flagged |= not all(
                    rule.minimum <= int(text) <= rule.maximum  # type: ignore[attr-defined]
                    for rule, text in zip(rules, fields[2:], strict=True)
                )
        if flagged:
            lines.append(number)
    assert lines
    return lines


def test_the_803_layout_is_caught_and_the_fitting_map_named_without_a_map(
    tmp_path: Path,
) -> None:
    source = profile_from_mapping(SOURCES["803-layout"], source="803")
    client, _ = capture(tmp_path, source)
    learned = learn(client, [])
    # The default order is kept (never a silent guess), marked, and said not to fit.
    assert learned.profile == DEFAULT_PROFILE
    assert not learned.fits
    [misfit] = [n for n in learned.notes if n.kind == "misfit"]
    assert misfit.part == "[commands.MSR_End_Measure] reply"
    assert "outside Judge's rule (0 or 1): Judge fits field 4;" in misfit.message
    assert (
        "--map Failed_Count1=1 --map Failed_Count2=2 --map Failed_Count3=3 --map Judge=4"
        in misfit.message
    )
    assert "# DOES NOT FIT: " in learned.text and "# CONFIRM: " in learned.text


def test_the_learned_file_comments_every_value_with_its_evidence(tmp_path: Path) -> None:
    source = profile_from_mapping(SOURCES["all-three"], source="all")
    client, _ = capture(tmp_path, source)
    text = learn(client, ["Judge=4"]).text
    lines = text.splitlines()
    for number, line in enumerate(lines):
        if not line or line.startswith(("#", "[")):
            continue
        key = line.split(" = ")[0]
        # The comments just above each key name how many records and an example.
        above = []
        for previous in reversed(lines[:number]):
            if not previous.startswith("#"):
                break
            above.append(previous)
        if key in ("code", "success"):
            assert above, key
            continue
        evidence = " ".join(above)
        assert "record(s)" in evidence and f"{client}:" in evidence, (key, above)
    # The unnamed 801 field, the map, and what a trace cannot tell.
    assert 'reply = ["MSR_Continuous_Mode", "_int"]' in text
    assert "# set by --map: Judge=4" in text
    assert "# CONFIRM: a trace cannot tell which field is which output:" in text
    assert 'request_terminator = "\\r"' in text
    json.dumps(text)  # plain text, nothing binary
