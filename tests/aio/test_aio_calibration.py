"""``MM_Calib`` / ``AsyncClient.calibrate`` on the event loop: an async robot (its
methods are coroutines) or the sync ``SimulatedRobot``; the same wire lines, moves and
TOP_Status as the sync loop, which runs the same step generator."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from typing import Any

import pytest
from aioutil import async_session, run
from scripted_server import HOST, ReadLine, ScriptedServer, Silence

import mmkuka
from mmkuka import (
    CalibrationFailed,
    CalibrationLimitExceeded,
    CalibrationStep,
    Joints,
    MoveError,
    MoveKind,
    Pose,
    SimulatedRobot,
    Workspace,
)
from mmkuka.aio import AsyncClient, AsyncRobotMotion
from mmkuka.emulator import Emulator, cell_from_mapping
from mmkuka.emulator._calibration import default_calibration_settings


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator(host=HOST, port=0) as emu:
        yield emu


class AsyncRobot:
    """A robot on the event loop: each call takes a loop step, like a real controller."""

    def __init__(self, sim: SimulatedRobot | None = None, fail_at: int = 0) -> None:
        self.sim = sim or SimulatedRobot()
        self.fail_at = fail_at  # raise MoveError on this move (1-based); 0: never
        self.moves = 0

    async def current_pose(self) -> Pose:
        await asyncio.sleep(0)
        return self.sim.current_pose()

    async def current_joints(self) -> Joints:
        await asyncio.sleep(0)
        return self.sim.current_joints()

    async def current_e1(self) -> float:
        return self.sim.current_e1()

    async def move(self, target: Pose | Joints, kind: MoveKind, point: Any) -> bool:
        await asyncio.sleep(0)
        self.moves += 1
        if self.moves == self.fail_at:
            raise MoveError("joint limit")
        return self.sim.move(target, kind, point)


def test_the_async_robot_protocol() -> None:
    assert isinstance(AsyncRobot(), AsyncRobotMotion)
    assert not isinstance(object(), AsyncRobotMotion)


@pytest.mark.parametrize("kind", ["async robot", "SimulatedRobot"])
def test_mm_calib_runs_to_7101_with_the_sync_loops_lines(kind: str) -> None:
    """The same robot and emulator state: sync and async put the same lines on the wire."""
    lines: dict[str, list[bytes]] = {}
    for mode in ("sync", "async"):
        with Emulator(host=HOST, port=0) as emu:
            sim = SimulatedRobot(e1=-30)
            if mode == "sync":
                session = mmkuka.MM_Init_Socket(
                    "XML_Kuka_MSR", 20, 30, 5, host=HOST, port=emu.port, install=False
                )
                session.sleep = lambda s: None
                assert session.MM_Calib(1, 2, 0.5, -30, robot=sim) == 7101
            else:
                robot: Any = AsyncRobot(sim) if kind == "async robot" else sim
                waits: list[float] = []
                aio_session = async_session(emu.port, time_out=5, robot=robot)

                async def fake_sleep(seconds: float, waits: list[float] = waits) -> None:
                    waits.append(seconds)

                aio_session.sleep = fake_sleep
                assert run(aio_session.MM_Calib(1, 2, 0.5, -30)) == 7101
                assert aio_session.last_error is None
                result = aio_session.last_calibration
                assert result is not None and result.points == 12 and result.reached == 12
                assert waits == [0.5] * 12
            points = default_calibration_settings().points
            assert [m.target for m in sim.trajectory[:-1]] == [p.joints for p in points]
            assert {m.kind for m in sim.trajectory} == {MoveKind.LIN}
            assert {m.e1 for m in sim.trajectory} == {-30.0}
            lines[mode] = [e.request for e in emu.exchanges]
    assert len(lines["async"]) == 13
    assert lines["async"] == lines["sync"]


def test_client_calibrate_with_progress(emulator: Emulator) -> None:
    steps: list[CalibrationStep] = []

    async def body() -> None:
        async with AsyncClient(host=HOST, port=emulator.port, timeout=5) as client:
            result = await client.calibrate(2, 1, 0, robot=AsyncRobot(), progress=steps.append)
        assert result.ok and result.points == 12 and result.end_reached

    run(body())
    assert [s.n for s in steps] == list(range(1, 14)) and steps[-1].final


def test_unreachable_points_state_2_then_7004() -> None:
    cell = cell_from_mapping(
        {"calibration": {"count": 9, "max_failures": 2, "radius": 100}}, source="cell.toml"
    )
    with Emulator(cell, host=HOST, port=0) as emu:
        robot = SimulatedRobot(workspace=Workspace(x=(799.0, 801.0), y=(-1.0, 1.0)))
        session = async_session(emu.port, time_out=5, robot=AsyncRobot(robot))

        async def body() -> None:
            assert await session.MM_Calib(2, 1, 0, 0) == 7004
            assert isinstance(session.last_error, mmkuka.MsrError)
            result = session.last_calibration
            assert result is not None and result.failed == 3 and not result.finished
            with pytest.raises(CalibrationFailed) as excinfo:
                await session.client.calibrate(
                    2, 1, 0, 0, robot=SimulatedRobot(workspace=Workspace(x=(0.0, 1.0)))
                )
            assert excinfo.value.status == 7004

        run(body())
        assert emu.calibration.aborted


def test_a_move_error_is_state_2(emulator: Emulator) -> None:
    robot = AsyncRobot(fail_at=2)
    session = async_session(emulator.port, time_out=5, robot=robot)
    assert run(session.MM_Calib(2, 1, 0, 0)) == 7101
    result = session.last_calibration
    assert result is not None and result.failed == 1 and result.reached == 11
    assert emulator.calibration.failures == (1,)  # the second point (index 1) failed


def test_a_robot_returning_wrong_types_is_refused_before_connecting() -> None:
    class BadRobot(AsyncRobot):
        async def current_pose(self) -> Pose:
            return (1, 2, 3, 4, 5, 6)  # type: ignore[return-value]

    with ScriptedServer() as server:
        session = async_session(server.port, time_out=2, robot=BadRobot())
        with pytest.raises(TypeError, match=r"current_pose\(\) returned"):
            run(session.MM_Calib(2, 1, 0, 0))
    assert server.connection_count == 0


def test_a_robot_fault_closes_the_connection_and_propagates(emulator: Emulator) -> None:
    class Crashing(AsyncRobot):
        async def move(self, target: Pose | Joints, kind: MoveKind, point: Any) -> bool:
            raise RuntimeError("controller offline")

    session = async_session(emulator.port, time_out=5, robot=Crashing())
    with pytest.raises(RuntimeError, match="controller offline"):
        run(session.MM_Calib(2, 1, 0, 0))
    assert session.flags[20] is False


def test_too_many_points_is_minus_99(emulator: Emulator) -> None:
    session = async_session(emulator.port, time_out=5)
    assert run(session.MM_Calib(2, 1, 0, 0, max_points=3)) == -99
    assert isinstance(session.last_error, CalibrationLimitExceeded)


def test_a_silent_server_is_minus_99_at_each_replys_deadline() -> None:
    with ScriptedServer([ReadLine(), Silence()]) as server:
        session = async_session(server.port, time_out=0.3)

        async def body() -> float:
            start = time.monotonic()
            assert await session.MM_Calib(2, 1, 0, 0) == -99
            return time.monotonic() - start

        assert run(body()) <= 0.3 + 0.2
    assert isinstance(session.last_error, mmkuka.ReplyTimeout)
    assert "each reply within 0.3 s" in str(session.last_error)


def test_a_routine_waiting_behind_a_calibration_gives_minus_99_at_its_time_out(
    emulator: Emulator,
) -> None:
    robot = AsyncRobot()
    session = async_session(emulator.port, time_out=0.3, robot=robot)

    async def slow_sleep(seconds: float) -> None:
        await asyncio.sleep(0.1)

    session.sleep = slow_sleep

    async def body() -> None:
        calibration = asyncio.create_task(session.MM_Calib(2, 1, 0.1, 0))
        await asyncio.sleep(0.05)
        start = time.monotonic()
        assert await session.MSR_SW_PROJ(1, 1) == -99
        assert time.monotonic() - start <= 0.3 + 0.2
        assert "still running at the deadline" in str(session.last_error)
        assert await calibration == 7101

    run(body())
