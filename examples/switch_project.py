"""MSR_SW_PROJ: switch between two Mech-Metrics projects, and what a wrong project costs.

Mech-Metrics has one active project for the whole cell. A part (or a feature) that
the active project does not hold cannot be measured: the server answers 8004 (part
not found) for the part, 8006 (Mech-MSR project for the feature not found) for a
feature. Switching projects also drops every measurement task still open, so the
robot program switches only between parts, never in the middle of one::

    python examples/switch_project.py
    python examples/switch_project.py --host 127.0.0.1 --port 4000

In the teaching cell, part 2 belongs to project 2 only (``projects = [2]``);
part 1 to both. (A running server: ``mmkuka emulator --cell teaching``.)
"""

from __future__ import annotations

import contextlib
import sys

from _common import example_parser, parse_args, server_from_args, show

from mmkuka import (
    MSR_SW_PROJ,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Start_Measure,
)

surprises: list[str] = []


def expect(MSR_Status: int, expected: int, why: str) -> None:
    """Say what the status means here; remember it if it is not the expected one."""
    mark = "as expected" if MSR_Status == expected else f"UNEXPECTED, wanted {expected}"
    print(f"{'':<23}=> {why} ({mark})")
    if MSR_Status != expected:
        surprises.append(f"{MSR_Status} instead of {expected}: {why}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(example_parser(__doc__), argv)

    with contextlib.ExitStack() as stack:
        host, port, emulator = server_from_args(stack, args)
        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 60, host=host, port=port)
        stack.callback(session.close)

        print("--- project 1 active: part 2 does not exist there")
        MSR_Status = MSR_SW_PROJ(1, 1)  # KRL: MSR_SW_PROJ(1,1,MSR_Status)
        show(session, MSR_Status)
        expect(MSR_Status, 8105, "project 1 is active")
        MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(2, "housing", "H0001", 1)
        show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
        expect(MSR_Status, 8004, "part 2 is not in project 1: no task was opened")

        print("--- switch to project 2: now part 2 exists, but not every feature")
        # Robot_Id names the robot/part asking; the switch itself is for the whole cell.
        MSR_Status = MSR_SW_PROJ(2, 2)  # KRL: MSR_SW_PROJ(2,2,MSR_Status)
        show(session, MSR_Status)
        expect(MSR_Status, 8105, "project 2 is active")
        MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(2, "housing", "H0001", 1)
        show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
        expect(MSR_Status, 8100, "part 2's task is open")
        MSR_Status = MSR_Measure_Feature(2, 1)
        show(session, MSR_Status)
        expect(MSR_Status, 8101, "feature 1 belongs to part 2 in project 2")
        MSR_Status = MSR_Measure_Feature(2, 3)
        show(session, MSR_Status)
        expect(MSR_Status, 8006, "part 2 has no feature 3 (no Mech-MSR project for it)")
        Judge, Failed_Count, MSR_Status = MSR_End_Measure(2)
        show(session, MSR_Status, Judge=Judge, Failed_Count=Failed_Count)
        expect(MSR_Status, 8102, "judged on feature 1 alone: the task is still usable")

        print("--- switching projects drops a task that is still open")
        MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(1, "zcl", "Z0001", 1)
        show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
        expect(MSR_Status, 8100, "part 1 is in both projects: its task opens in project 2")
        MSR_Status = MSR_SW_PROJ(1, 1)
        show(session, MSR_Status)
        expect(MSR_Status, 8105, "back to project 1: part 1's open task is aborted")
        Judge, Failed_Count, MSR_Status = MSR_End_Measure(1)
        show(session, MSR_Status, Judge=Judge, Failed_Count=Failed_Count)
        expect(MSR_Status, 8005, "no task to end any more: the switch dropped it")
        if emulator is not None:
            record = emulator.history[-1]
            print(
                f"{'':<23}(emulator: task #{record.number} of part {record.part_id} "
                f"aborted={record.aborted}, reason {record.abort_reason!r})"
            )

        print("--- a project Mech-Metrics does not have")
        MSR_Status = MSR_SW_PROJ(1, 9)
        show(session, MSR_Status)
        expect(MSR_Status, 8003, "there is no project 9; project 1 stays active")
        if emulator is not None:
            print(f"{'':<23}(emulator: active project {emulator.active_project})")

    if surprises:
        print(f"{len(surprises)} unexpected status(es): " + "; ".join(surprises))
        return 1
    print(
        "every status as expected: 8105, 8004, 8105, 8100, 8101, 8006, 8102, 8100, 8105, 8005, 8003"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
