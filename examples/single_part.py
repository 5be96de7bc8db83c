"""One part, single execution: Start -> Measure Feature x3 -> End, with the judgement.

This is the documented single-execution sequence a KUKA program runs for each part
(docs/krl-side-by-side.md shows the KRL beside it)::

    python examples/single_part.py                               # in-process emulator
    python examples/single_part.py --host 127.0.0.1 --port 4000  # a running server

Against a running server, start it with the examples' cell first:
``mmkuka emulator --cell teaching``. Part 1 of that cell has features 1..3 and is
judged NG (Failed_Count[1..3] = [2, 1, 0]).
"""

from __future__ import annotations

import contextlib
import sys

from _common import example_parser, halt_unless, parse_args, server_from_args, show

from mmkuka import (
    MSR_SW_PROJ,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Start_Measure,
)

PART = 1  # the part ID (Robot_Id / RobotID in the KRL routines), 1..99
FEATURES = (1, 2, 3)  # the Index_Num of each feature, in the order the robot visits them


def main(argv: list[str] | None = None) -> int:
    args = parse_args(example_parser(__doc__), argv)

    with contextlib.ExitStack() as stack:
        # The server: --host/--port name a running one; without them, a Mech-Metrics
        # stand-in on 127.0.0.1 (a free port, stopped at the end). See _common.py.
        host, port, emulator = server_from_args(stack, args)

        # KRL: MM_Init_Socket("XML_Kuka_MSR",20,30,60)
        # Loads the EthernetKRL file (flags 20 and 30 must match it; Time_Out 60 s per
        # reply). It opens no connection: every routine below opens its own, sends one
        # line, reads one reply and closes. host/port replace the XML's 192.168.174.1.
        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 60, host=host, port=port)
        stack.callback(session.close)

        # KRL: MSR_SW_PROJ(1,1,MSR_Status) -- make project 1 the active one. A robot
        # program does this once at its start, not per part.
        MSR_Status = MSR_SW_PROJ(PART, 1)
        show(session, MSR_Status)
        halt_unless(MSR_Status, 8105)

        # KRL: MSR_Start_Measure(1,"zcl","ABC",2,10,20,30,40,50,60,70,80,
        #                        MSR_Continuous_Mode,MSR_Status)
        # Opens a measurement task for part 1: Piece_Name "zcl", serial number "ABC",
        # Qc_Mode 2 (partial inspection) and the eight custom integers, all always sent.
        MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(
            PART, "zcl", "ABC", 2, 10, 20, 30, 40, 50, 60, 70, 80
        )
        show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
        halt_unless(MSR_Status, 8100)

        # KRL: PTP XP_Feature1, MSR_Measure_Feature(1,1,MSR_Status), and so on.
        # The robot drives to each feature's measuring pose, stands still, and asks
        # Mech-MSR to measure that feature. It checks the status before moving on.
        for Index_Num in FEATURES:
            print(f"  (robot moves to the measuring pose of feature {Index_Num})")
            MSR_Status = MSR_Measure_Feature(PART, Index_Num)
            show(session, MSR_Status)
            halt_unless(MSR_Status, 8101)

        # KRL: MSR_End_Measure(1,Judge,Failed_Count[],MSR_Status)
        # Closes the task; Mech-Metrics judges the part from every measured item.
        # Judge 1 = OK, 0 = NG; Failed_Count[n] = items beyond tolerance band n.
        Judge, Failed_Count, MSR_Status = MSR_End_Measure(PART)
        show(session, MSR_Status, Judge=Judge, Failed_Count=Failed_Count)
        halt_unless(MSR_Status, 8102)

        if emulator is not None:
            # Not something the robot sees: the emulator's record says *which* items
            # made the counts (an item beyond tol2 is also beyond tol1, so it counts
            # in Failed_Count[1] and [2]).
            for item in emulator.history[-1].items:
                bands = ", ".join(f"tol{n}" for n in range(1, item.beyond + 1))
                band = f"beyond {bands}" if bands else "in tolerance"
                print(
                    f"  feature {item.feature} {item.name:<9} deviation "
                    f"{item.deviation:+.3f}  {band}"
                )

    # What the robot does with the judgement: OK parts go on, NG parts to the reject
    # station. Failed_Count is indexed 1..3 like the KRL array.
    verdict = "OK -> next station" if Judge == 1 else "NG -> reject station"
    print(
        f"Judgement: part {PART} Judge = {Judge} ({verdict}); "
        f"Failed_Count[1] = {Failed_Count[1]}, [2] = {Failed_Count[2]}, "
        f"[3] = {Failed_Count[3]}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
