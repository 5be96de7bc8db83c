"""``mmkuka demo``: its output (key lines) and exit codes, in-process and as a command.

The demo starts its own emulator on a free 127.0.0.1 port; nothing else is contacted.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mmkuka._cli import main

ROOT = Path(__file__).resolve().parents[2]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def test_demo_runs_the_full_cycle_and_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].startswith("mmkuka demo: emulator on 127.0.0.1:")
    expected_in_order = [
        'MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1", port=',
        "MSR_SW_PROJ(1, 1)",
        "-> 800,1,1\\r\\n",
        "<- 800,8105",
        "MSR_Status = 8105 (project switched)",
        'MSR_Start_Measure(1, "demo", "", 1, 10, 20, 30, 40, 50, 60, 70, 80)',
        "-> 801,1,demo,,1,10,20,30,40,50,60,70,80\\r\\n",
        "<- 801,8100,0",
        "MSR_Continuous_Mode = 0, MSR_Status = 8100",
        "MSR_Measure_Feature(1, 1)",
        "-> 802,1,1\\r\\n",
        "<- 802,8101",
        "MSR_Measure_Feature(1, 2)",
        "MSR_Measure_Feature(1, 3)",
        'MSR_Set_Piece_Info(1, "SN0001")',
        "<- 804,8103",
        "MSR_End_Measure(1)",
        "<- 803,8102,1,0,0,0",
        "Judge = 1, Failed_Count[1..3] = [0, 0, 0], MSR_Status = 8102",
        'MSR_View_Piece_Data(1, "SN0001")',
        "<- 805,8104",
        'Judgement: part 1 "demo" SN "SN0001": OK (Judge 1), Failed_Count[1..3] = [0, 0, 0]',
        "demo OK: 8 KRL call(s), every status a success",
    ]
    position = 0
    for text in expected_in_order:
        found = out.find(text, position)
        assert found != -1, f"{text!r} missing (or out of order) in:\n{out}"
        position = found + len(text)
    assert " ms]" in out  # every call is timed
    assert out.count("F1_distance") == 1 and "in tolerance" in out
    assert out.isascii()


def test_demo_failure_exits_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cell = tmp_path / "cell.toml"
    cell.write_text(
        "[parts.1.features.1]\nstatus = 8007\n"
        '[[parts.1.features.1.items]]\nname = "a"\ntol1 = 1\ntol2 = 2\ntol3 = 3\n',
        encoding="utf-8",
    )
    assert main(["demo", "--cell", str(cell)]) == 1
    out = capsys.readouterr().out
    assert "MSR_Status = 8007 (Mech-MSR project run error)" in out
    assert "demo FAILED: 1 call(s) did not succeed: MSR_Measure_Feature: 8007" in out


def test_demo_ng_part_is_still_a_successful_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cell = tmp_path / "cell.toml"
    cell.write_text(
        '[parts.4]\nname = "bracket"\nrounds = 2\n'
        '[[parts.4.features.9.items]]\nname = "w"\nnominal = 8\ntol1 = 0.1\ntol2 = 0.2\n'
        "tol3 = 0.3\ndeviation = 0.25\n",
        encoding="utf-8",
    )
    assert main(["demo", "--cell", str(cell), "--part-id", "4", "--sn", "X1"]) == 0
    out = capsys.readouterr().out
    assert out.count('MSR_Start_Measure(4, "bracket"') == 2  # continuous mode: 2 rounds
    assert "(continuous mode: back to MSR_Start_Measure)" in out
    assert "MSR_Continuous_Mode = 1," in out and "MSR_Continuous_Mode = 0," in out
    assert "<- 803,8102,0,1,1,0" in out
    assert 'Judgement: part 4 "bracket" SN "X1": NG (Judge 0)' in out and "round 2" in out
    assert "beyond tol2" in out


def test_demo_setup_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--part-id", "42"]) == 2
    assert capsys.readouterr().err == (
        "mmkuka demo: --part-id 42: not a part of the cell built-in (parts: [1, 2])\n"
    )
    bad = tmp_path / "bad.toml"
    bad.write_text("nonsense = 1\n", encoding="utf-8")
    assert main(["demo", "--cell", str(bad)]) == 2
    assert "unknown key(s) ['nonsense']" in capsys.readouterr().err
    assert main(["demo", "--max-rounds", "0"]) == 2
    assert capsys.readouterr().err == "mmkuka demo: --max-rounds 0: must be >= 1\n"


@pytest.mark.parametrize(
    ("argv", "error"),
    [
        (["--sn", "bad sn"], "--sn='bad sn' is invalid: 1..30 ASCII letters or digits "
                             "(MSR_Set_Piece_Info Piece_Sn)"),
        (["--sn", ""], "--sn='' is invalid: 1..30 ASCII letters or digits "
                       "(MSR_Set_Piece_Info Piece_Sn)"),
        (["--name", "x y"], "--name='x y' is invalid: 1..20 ASCII letters or digits "
                            "(MSR_Start_Measure Piece_Name)"),
    ],
)  # fmt: skip
def test_bad_arguments_are_refused_before_the_first_byte(
    capsys: pytest.CaptureFixture[str], argv: list[str], error: str
) -> None:
    assert main(["demo", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # no emulator started, no call printed, nothing sent
    assert captured.err == f"mmkuka demo: {error}\n"


@pytest.mark.slow
def test_demo_as_a_command_from_another_directory(tmp_path: Path) -> None:
    # A decoy XML in the working directory must not matter: the demo uses the bundled one.
    (tmp_path / "XML_Kuka_MSR.xml").write_text("<broken", encoding="utf-8")
    log = tmp_path / "demo.jsonl"
    result = subprocess.run(
        [sys.executable, "-m", "mmkuka._cli", "demo", "--log", str(log)],
        cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "demo OK: 8 KRL call(s)" in result.stdout
    assert log.read_text(encoding="utf-8").count('"dir":"request"') == 8
