"""Hand-eye calibration end to end: the KRL routine against the in-process emulator.

The emulator listens on 127.0.0.1 port 0 only; Wait_time is faked or tiny.
"""

from __future__ import annotations

import importlib
import importlib.util
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import mmkuka
from mmkuka import _krl as krl
from mmkuka._calibration import MoveKind, SimulatedRobot, Workspace
from mmkuka.emulator import Emulator, cell_from_mapping
from mmkuka.emulator._calibration import default_calibration_settings

HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator(host=HOST, port=0) as emu:
        yield emu


def session_for(emu: Emulator, **kwargs: Any) -> krl.KrlSession:
    return krl.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host=HOST, port=emu.port, **kwargs)


def test_seed_call_runs_to_7101_and_the_emulator_holds_the_reached_poses(
    emulator: Emulator,
) -> None:
    robot = SimulatedRobot()
    start = (robot.pose, robot.joints)
    session = session_for(emulator, robot=robot)
    waits: list[float] = []
    session.sleep = waits.append
    assert mmkuka.MM_Calib(2, 1, 2, 0) == 7101  # the seed's call
    assert session.last_error is None
    points = default_calibration_settings().points
    driver = emulator.calibration
    assert driver.finished and driver.failures == ()
    assert driver.reached_points == points
    assert driver.reported_poses == tuple(p.pose for p in points)
    assert all(r.pose == r.target.pose and r.joints == r.target.joints for r in driver.reported)
    assert waits == [2.0] * len(points)
    # The robot went through every point with PTP and ended at the safe end pose.
    assert [m.point for m in robot.trajectory[:-1]] == list(points)
    assert {m.kind for m in robot.trajectory} == {MoveKind.PTP}
    assert (robot.pose, robot.joints) == start


def test_pos_jps_2_lin_with_a_real_short_wait(emulator: Emulator) -> None:
    robot = SimulatedRobot(e1=-30)
    session = session_for(emulator)
    session.sleep = time.sleep
    started = time.monotonic()
    assert session.MM_Calib(1, 2, 0.01, -30, robot=robot) == 7101
    assert time.monotonic() - started >= 0.12  # 12 waits of 10 ms
    points = default_calibration_settings().points
    assert [m.target for m in robot.trajectory[:-1]] == [p.joints for p in points]
    assert {m.e1 for m in robot.trajectory} == {-30.0}  # Ext: held by the robot
    assert {r.e1 for r in emulator.calibration.reported} == {0.0}  # and not on the wire


def test_unreachable_points_state_2_then_7004_from_a_cell_file() -> None:
    cell = cell_from_mapping(
        {"calibration": {"count": 9, "max_failures": 2, "radius": 100}}, source="cell.toml"
    )
    with Emulator(cell, host=HOST, port=0) as emu:
        # A box that only the centre point (X 800, Y 0) fits in.
        robot = SimulatedRobot(workspace=Workspace(x=(799.0, 801.0), y=(-1.0, 1.0)))
        session = session_for(emu, robot=robot)
        session.sleep = lambda s: None
        assert session.MM_Calib(2, 1, 0, 0) == 7004
        assert isinstance(session.last_error, mmkuka.MsrError)
        driver = emu.calibration
        assert driver.aborted and len(driver.failures) == 3
        assert len(driver.reported) >= 1 and driver.reported[0].index == 0
        result = session.last_calibration
        assert result is not None and result.failed == 3 and not result.finished


def _exchange(emu: Emulator, lines: list[bytes]) -> list[bytes]:
    replies = []
    with socket.create_connection((HOST, emu.port), timeout=2) as sock:
        stream = sock.makefile("rb")
        for line in lines:
            sock.sendall(line)
            replies.append(stream.readline())
    return replies


ZEROS = ",".join(["0"] * 12).encode()  # X..C, A1..A6 (the 14-field default)


def test_emulator_answers_7001_to_malformed_or_out_of_order_lines(emulator: Emulator) -> None:
    assert (
        _exchange(
            emulator,
            [
                b"701,1," + ZEROS + b"\r\n",  # state 1 before any state 0
                b"701,0,1,2,3\r\n",  # wrong field count
                b"701,0,x," + ZEROS[2:] + b"\r\n",  # non-numeric
                b"701,5," + ZEROS + b"\r\n",  # no such state
            ],
        )
        == [b"701,7001\r\n"] * 4
    )
    assert not emulator.calibration.active
    first = _exchange(emulator, [b"701,0," + ZEROS + b"\r\n"])[0]
    assert first.startswith(b"701,7101,0,800.000000,0.000000,900.000000,")


def test_emulator_failure_mid_loop_gives_minus_99(emulator: Emulator) -> None:
    class Dropper(SimulatedRobot):
        """Stops the emulator after the third move: the connection drops mid-loop."""

        def move(self, target: Any, kind: MoveKind, point: Any) -> bool:
            reached = super().move(target, kind, point)
            if len(self.trajectory) == 3:
                emulator.stop()
            return reached

    session = session_for(emulator, robot=Dropper())
    session.sleep = lambda s: None
    assert session.MM_Calib(2, 1, 0, 0) == -99
    assert isinstance(session.last_error, mmkuka.CommunicationError)


def test_client_calibrate_against_the_emulator(emulator: Emulator) -> None:
    with mmkuka.Client(host=HOST, port=emulator.port, timeout=5) as client:
        result = client.calibrate(2, 1, 0, 0, robot=SimulatedRobot())
    assert result.ok and result.points == 12 and result.reached == 12


def test_example_runs_against_an_in_process_emulator(capsys: pytest.CaptureFixture[str]) -> None:
    spec = importlib.util.spec_from_file_location(
        "calibration_example", ROOT / "examples" / "calibration.py"
    )
    assert spec is not None and spec.loader is not None
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    assert example.main(["--wait", "0"]) == 0
    out = capsys.readouterr().out
    assert "TOP_Status = 7101" in out and "reported == handed out: True" in out


def _cli_available() -> bool:
    from mmkuka import _cli as cli

    try:
        for name in cli.COMMAND_MODULES:
            importlib.import_module(f"mmkuka._commands.{name}")
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _cli_available(), reason="a sub-command module is not written yet")
def test_cli_calibrate_against_the_emulator(
    emulator: Emulator, capsys: pytest.CaptureFixture[str]
) -> None:
    from mmkuka import _cli as cli

    argv = ["calibrate", "--host", HOST, "--port", str(emulator.port), "--wait", "0"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("reached") == 13 and "TOP_Status = 7101" in out
    assert emulator.calibration.finished
