"""``mmkuka run``: what the user sees, the exit codes, and every option.

Every run talks to an emulator on 127.0.0.1 (``--emulator``, ``--host 127.0.0.1`` or
an XML whose ``<IP>`` is 127.0.0.1); none goes to the bundled XML's 192.168.174.1.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from krl_testing import KRL_EXAMPLES, ROOT, TEACHING_CELL, body, write

from mmkuka._cli import main
from mmkuka.emulator import Emulator

BUNDLED_XML = ROOT / "XML_Kuka_MSR.xml"


def mmkuka(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    status = main(["run", *args])
    out, err = capsys.readouterr()
    return status, out, err


def in_order(text: str, expected: list[str]) -> None:
    """Each of ``expected`` occurs in ``text``, in this order."""
    pattern = ".*?".join(re.escape(item) for item in expected)
    assert re.search(pattern, text, re.DOTALL), f"not all of {expected} in order in:\n{text}"


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator(cell=TEACHING_CELL) as server:
        yield server


def loopback_xml(path: Path, port: int) -> Path:
    """The bundled XML with its server moved to 127.0.0.1:port."""
    text = BUNDLED_XML.read_text(encoding="utf-8")
    text = text.replace("<IP>192.168.174.1</IP>", "<IP>127.0.0.1</IP>")
    text = text.replace("<PORT>4000</PORT>", f"<PORT>{port}</PORT>")
    assert "127.0.0.1" in text and str(port) in text
    path.write_text(text, encoding="utf-8")
    return path


def test_the_step_view_the_wire_and_the_summary(capsys: pytest.CaptureFixture[str]) -> None:
    program = str(KRL_EXAMPLES / "single_part.src")
    status, out, err = mmkuka(capsys, program, "--emulator", "--cell", str(TEACHING_CELL))
    assert (status, err) == (0, "")
    in_order(out, [
        f"mmkuka run: {program} (+ single_part.dat): Single_Part, 1 routine(s)",
        "in-process emulator on 127.0.0.1:",
        '   15  MM_Init_Socket("XML_Kuka_MSR",20,30,60)',
        f"        loaded {BUNDLED_XML}; Time_Out 60 s",
        "        connecting to 127.0.0.1:",
        " (in-process emulator) for each routine",
        "   17  MSR_SW_PROJ(1,1,MSR_Status)",
        "        -> 800,1,1\\r\\n",
        "        <- 800,8105",
        "        MSR_Status = 8105 (project switched)",
        "   18  IF MSR_Status<>8105 THEN",
        "   23  PTP XHOME",
        "        robot: PTP to {X 800.000, Y 0.000, Z 1000.000, A 180.000, B 0.000, C 180.000}",
        "        -> 801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\\r\\n",
        "        MSR_Continuous_Mode = 0, MSR_Status = 8100 (measurement task started)",
        "   31  FOR Index_Num = 1 TO 3",
        "   32  PTP XP_Feature[Index_Num] C_PTP",
        "        robot: PTP to {X 650.000, Y -120.000, Z 450.000, A 180.000, B 0.000, "
        "C 180.000} C_PTP",
        "        -> 802,1,3\\r\\n",
        "        <- 803,8102,0,2,1,0",
        "        Judge = 0, Failed_Count[1..3] = [2, 1, 0], MSR_Status = 8102",
        "        [MsgNotify] (Single_Part #2) NG part: to the reject station",
        "--- END of Single_Part (exit 0): 25 step(s) in ",
        "routines: 7 call(s)",
        "  MM_Init_Socket         1\n",
        "  MSR_SW_PROJ            1  8105 x1",
        "  MSR_Measure_Feature    3  8101 x3",
        "motions: 6 (PTP 6)",
        "messages: 1",
    ])  # fmt: skip


@pytest.mark.parametrize(
    ("statements", "extra", "status", "summary"),
    [
        ("x = 1\nHALT", (), 1, "--- HALT at line 4 (exit 1): 2 step(s)"),
        ("x = 1\nx = x / 0", (), 3, "--- division by zero (1 / 0) (exit 3): 2 step(s)"),
        (
            "LOOP\nENDLOOP",
            ("--max-steps", "10"),
            4,
            "--- --max-steps 10 reached (exit 4): 10 step(s)",
        ),
        ("WAIT FOR $IN[2]", ("--wait-timeout", "0"), 3, "--- WAIT FOR still FALSE after 0 s"),
        ("WAIT FOR $IN[2]\nx = 2", ("--set", "$IN[2]=TRUE"), 0, "--- END of prog (exit 0)"),
    ],
)
def test_exit_codes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], statements: str, extra: tuple[str, ...],
    status: int, summary: str,
) -> None:  # fmt: skip
    program = write(tmp_path, body(statements, "DECL INT x"))
    got, out, err = mmkuka(capsys, str(program), *extra)
    assert got == status
    assert summary in out
    if status == 3:
        assert err.startswith(f"mmkuka run: {program}:") and err.count("\n") == 1


def test_refused_programs_exit_2_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    program = write(tmp_path, body("CIRC {X 1}, {X 2}"))
    status, out, err = mmkuka(capsys, str(program), "--emulator")
    assert (status, out) == (2, "")
    assert err == (
        f"mmkuka run: {program}:3:3: not supported by mmkuka run: CIRC (circular motion); "
        "use PTP or LIN\n      CIRC {X 1}, {X 2}\n      ^\n"
    )
    huge = tmp_path / "huge.src"
    huge.write_text("DEF huge()\n" + "  ; padding\n" * 1_000_000 + "END\n", encoding="ascii")
    status, out, err = mmkuka(capsys, str(huge))
    assert (status, out) == (2, "")
    size = huge.stat().st_size
    assert err == (
        f"mmkuka run: {huge}: the file is {size} bytes; mmkuka run reads KRL files up to "
        "1000000 bytes\n"
    )
    status, _, err = mmkuka(capsys, str(program), "--cell", str(TEACHING_CELL))
    assert (status, err) == (2, "mmkuka run: --cell needs --emulator\n")
    status, _, err = mmkuka(capsys, str(program), "--set", "$IN[1] = ")
    assert status == 2
    with pytest.raises(SystemExit) as usage:
        main(["run", str(program), "--emulator", "--host", "127.0.0.1"])
    assert usage.value.code == 2
    capsys.readouterr()


def test_settings_quiet_and_warnings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    program = write(
        tmp_path,
        body("WAIT FOR $IN[3]\n$OUT[2] = Flag\nIF FALSE THEN\n  y = Nowhere\nENDIF"),
        "DEFDAT prog\n  DECL BOOL Flag=FALSE\nENDDAT\n",
    )
    status, out, err = mmkuka(
        capsys, str(program), "--set", "$IN[3]=TRUE", "--set", "flag=TRUE", "--quiet"
    )
    assert status == 0
    assert "WAIT FOR" not in out and "--- END of prog (exit 0): 3 step(s)" in out
    assert err == (
        f"{program}:6:5: warning: y is not declared in prog or in the .dat file; the run stops "
        f"if a line using it runs\n{program}:6:9: warning: Nowhere is not declared in prog or in "
        "the .dat file; the run stops if a line using it runs\n"
    )


def test_against_a_running_server_and_the_trace(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], emulator: Emulator
) -> None:
    trace = tmp_path / "wire.jsonl"
    program = str(KRL_EXAMPLES / "late_serial_number.src")
    status, out, _ = mmkuka(
        capsys, program, "--host", "127.0.0.1", "--port", str(emulator.port), "--trace", str(trace)
    )
    assert status == 0
    assert f"connecting to 127.0.0.1:{emulator.port} (--host/--port) for each routine" in out
    records = [json.loads(line) for line in trace.read_text(encoding="utf-8").splitlines()]
    requests = [r["record"] for r in records if r["dir"] == "request"]
    assert requests == [e.request.decode() for e in emulator.exchanges]
    assert requests[0] == "800,1,1" and "804,1,ert" in requests


def test_the_xml_s_address_is_announced(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], emulator: Emulator
) -> None:
    # No --host: the routines go where the XML says; here an XML beside the program
    # that names this test's emulator, so nothing leaves the machine.
    xml = loopback_xml(tmp_path / "XML_Kuka_MSR.xml", emulator.port)
    program = write(
        tmp_path, body('MM_Init_Socket("XML_Kuka_MSR",20,30,5)\nMSR_SW_PROJ(1,1,s)', "INT s")
    )
    status, out, _ = mmkuka(capsys, str(program))
    assert status == 0
    in_order(out, [
        f"        loaded {xml}; Time_Out 5 s",
        f"        connecting to 127.0.0.1:{emulator.port} (from XML_Kuka_MSR.xml) for each routine",
        "        MSR_Status = 8105",
    ])  # fmt: skip
    other = loopback_xml(tmp_path / "cell_b.xml", emulator.port)
    status, out, _ = mmkuka(capsys, str(program), "--xml", str(other))
    assert status == 0 and "(from cell_b.xml) for each routine" in out


def test_step_mode_asks_before_each_routine_and_motion(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    answers = iter(["", "", "q"])
    prompts: list[str] = []

    def fake_input(prompt: str = "") -> str:
        prompts.append(prompt)
        return next(answers)

    monkeypatch.setattr("builtins.input", fake_input)
    program = write(tmp_path, body("PTP {A1 1}\nx = 1\nPTP {A1 2}\nPTP {A1 3}", "INT x"))
    status, out, _ = mmkuka(capsys, str(program), "--step")
    assert status == 130
    assert prompts == [
        "  step: line 3 (motion): PTP {A1 1}  [Enter = run, q = stop] ",
        "  step: line 5 (motion): PTP {A1 2}  [Enter = run, q = stop] ",
        "  step: line 6 (motion): PTP {A1 3}  [Enter = run, q = stop] ",
    ]
    assert "--- stopped at the step prompt (exit 130)" in out and "motions: 2 (PTP 2)" in out


def test_calibration_with_no_wait(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, _ = mmkuka(
        capsys, str(KRL_EXAMPLES / "calibration.src"), "--emulator", "--no-wait"
    )
    assert status == 0
    in_order(out, [
        "(built-in cell)",
        "   13  MM_Calib(2,1,2,0,TOP_Status)",
        "        point  1: PTP to {X 800.000, Y 0.000, Z 900.000, A 180.000, B 0.000, "
        "C 180.000} reached",
        "        end pose : PTP to",
        "        TOP_Status = 7101 (calibration pose delivered / calibration finished)",
        "  MM_Calib               1  7101 x1",
        "motions: 2 (PTP 2); MM_Calib moves 13",
    ])  # fmt: skip


def test_ctrl_c_stops_between_statements(tmp_path: Path) -> None:
    program = write(tmp_path, body("LOOP\n  WAIT SEC 0.01\nENDLOOP"))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    process = subprocess.Popen(
        [sys.executable, "-m", "mmkuka", "run", str(program), "--max-steps", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        assert process.stdout is not None
        for _ in range(50):  # the program is running once it shows its lines
            if "WAIT SEC" in process.stdout.readline():
                break
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=30)
    finally:
        process.kill()
        process.wait(timeout=30)
    assert process.returncode == 130
    assert "--- stopped by Ctrl-C (exit 130)" in out
    assert "stopping before the next statement" in err and "Traceback" not in err
