"""Several robots from one asyncio event loop: no thread per robot.

The cell software of many integrators is already asyncio (OPC UA, PLC gateways, web
back-ends). ``mmkuka.aio`` has the same KRL routines as coroutines, with the same
return values, so each robot is a task with its own session::

    session = await mmkuka.aio.MM_Init_Socket(..., install=False)
    MSR_Continuous_Mode, MSR_Status = await session.MSR_Start_Measure(...)

Here robots 4, 5 and 6 measure their parts while a fourth robot runs the hand-eye
calibration (``MM_Calib``) with a robot class whose moves are coroutines; all four
on one event loop, at the same time::

    python examples/async_cell.py
    python examples/async_cell.py --host 127.0.0.1 --port 4000

Parts 4, 5 and 6 of examples/teaching_cell.toml (each 802 takes 50 ms there). (A
running server: ``mmkuka emulator --cell examples/teaching_cell.toml --port 4000``.)
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
import time
from typing import NamedTuple

from _common import example_parser, parse_args, server_from_args

import mmkuka.aio
from mmkuka import CalibrationPoint, Joints, MoveKind, Pose, SimulatedRobot, describe

# One robot per part: (part ID, Piece_Name, Piece_SN, features in visiting order).
ROBOTS = (
    (4, "door", "D0001", (1, 2)),
    (5, "hood", "H0001", (1, 2)),
    (6, "fender", "F0001", (1, 2, 3)),
)


class Outcome(NamedTuple):
    """What one robot's cycle ended with."""

    part: int
    name: str
    sn: str
    judge: int
    failed_count: list[int]
    status: int  # the last status: 8102 when the cycle went through
    seconds: float


class AsyncArm:
    """A robot on the event loop (an ``mmkuka.aio.AsyncRobotMotion``).

    A real one would await its controller here (an OPC UA write, a gateway call);
    this one simulates a 10 ms move, so that the other robots' tasks run meanwhile.
    """

    def __init__(self) -> None:
        self.sim = SimulatedRobot()
        self.moves = 0

    async def current_pose(self) -> Pose:
        return self.sim.current_pose()

    async def current_joints(self) -> Joints:
        return self.sim.current_joints()

    async def current_e1(self) -> float:
        return self.sim.current_e1()

    async def move(self, target: Pose | Joints, kind: MoveKind, point: CalibrationPoint) -> bool:
        await asyncio.sleep(0.01)  # the robot drives; the loop serves the others
        self.moves += 1
        return self.sim.move(target, kind, point)


async def robot_program(
    part: int, name: str, sn: str, features: tuple[int, ...], host: str, port: int
) -> Outcome:
    """One robot's measurement cycle, a task on the event loop."""
    start = time.monotonic()
    # This robot's own session; install=False: not the module-wide default.
    session = await mmkuka.aio.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 60, host=host, port=port, install=False
    )
    async with session:
        MSR_Continuous_Mode, MSR_Status = await session.MSR_Start_Measure(part, name, sn, 1)
        print(
            f"[robot {part}] MSR_Start_Measure({part}, {name!r}, {sn!r}, 1) -> "
            f"MSR_Continuous_Mode {MSR_Continuous_Mode}, MSR_Status {MSR_Status}"
        )
        if MSR_Status != 8100:  # a -99 carries its reason in session.last_error
            return Outcome(part, name, sn, 0, [0, 0, 0], MSR_Status, time.monotonic() - start)
        for Index_Num in features:
            MSR_Status = await session.MSR_Measure_Feature(part, Index_Num)
            print(f"[robot {part}] MSR_Measure_Feature({part}, {Index_Num}) -> {MSR_Status}")
            if MSR_Status != 8101:
                return Outcome(part, name, sn, 0, [0, 0, 0], MSR_Status, time.monotonic() - start)
        Judge, Failed_Count, MSR_Status = await session.MSR_End_Measure(part)
        print(
            f"[robot {part}] MSR_End_Measure({part}) -> Judge {Judge}, "
            f"Failed_Count[1..3] {list(Failed_Count)}, MSR_Status {MSR_Status}"
        )
        return Outcome(
            part, name, sn, Judge, list(Failed_Count), MSR_Status, time.monotonic() - start
        )


async def calibrating_robot(host: str, port: int) -> tuple[int, int, AsyncArm]:
    """The camera robot's hand-eye calibration, at the same time as the measurements."""
    arm = AsyncArm()
    session = await mmkuka.aio.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 60, host=host, port=port, robot=arm, install=False
    )
    async with session:
        TOP_Status = await session.MM_Calib(2, 1, 0, 0)  # PTP, to the flange poses
        result = session.last_calibration
        return TOP_Status, result.points if result is not None else 0, arm


async def cell(host: str, port: int) -> tuple[list[Outcome], tuple[int, int, AsyncArm]] | None:
    """The cell's main program, then the four robots at once; None if the project failed."""
    # The project is one for the whole cell: chosen once, before the robots start.
    async with await mmkuka.aio.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 60, host=host, port=port, install=False
    ) as main_program:
        MSR_Status = await main_program.MSR_SW_PROJ(ROBOTS[0][0], 1)
        print(f"MSR_SW_PROJ({ROBOTS[0][0]}, 1) -> MSR_Status {MSR_Status} ({describe(MSR_Status)})")
        if MSR_Status != 8105:
            return None
    # Each routine is bounded by its Time_Out; asyncio.timeout() could bound the cell too.
    measuring = asyncio.gather(
        *(robot_program(part, name, sn, features, host, port)
          for part, name, sn, features in ROBOTS)
    )  # fmt: skip
    outcomes, calibration = await asyncio.gather(measuring, calibrating_robot(host, port))
    return list(outcomes), calibration


def main(argv: list[str] | None = None) -> int:
    args = parse_args(example_parser(__doc__), argv)
    with contextlib.ExitStack() as stack:
        host, port, emulator = server_from_args(stack, args)
        started = time.monotonic()
        done = asyncio.run(cell(host, port))
        wall = time.monotonic() - started
    if done is None:
        return 1
    outcomes, (top_status, points, arm) = done

    print()
    print("part  Piece_Name  Piece_SN  Judge  Failed_Count[1..3]  MSR_Status  seconds")
    for o in sorted(outcomes):
        print(
            f"{o.part:4d}  {o.name:<10}  {o.sn:<8}  {o.judge:5d}  {o.failed_count!s:<18}  "
            f"{o.status:10d}  {o.seconds:7.2f}"
        )
    print(
        f"calibration: TOP_Status {top_status} ({describe(top_status)}) after {points} "
        f"point(s), {arm.moves} move(s) of the async robot"
    )
    busy = sum(o.seconds for o in outcomes)
    print(
        f"{len(outcomes) + 1} robots on one event loop: {wall:.2f} s of wall time for "
        f"{busy:.2f} s of measurement cycles, and the calibration"
    )
    if emulator is not None:  # stopped, still readable
        judged = sorted(r.part_id for r in emulator.history if not r.aborted)
        connections = len({e.conn for e in emulator.exchanges})
        print(
            f"emulator: parts {judged} judged; {len(emulator.exchanges)} requests on "
            f"{connections} connections"
        )
    ok = all(o.status == 8102 for o in outcomes) and top_status == 7101
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
