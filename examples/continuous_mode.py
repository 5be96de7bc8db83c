"""Continuous mode: loop back to MSR_Start_Measure while MSR_Continuous_Mode is 1.

Semi-dynamic repeatability testing: Mech-Metrics asks the robot to measure the same
part several times. Each 801 reply carries ``MSR_Continuous_Mode``: 1 = after this
round, start again; 0 = this is the last round. The robot program loops, bounded by
a round limit and a time limit as every robot loop should be, so that a server that
never says 0 cannot keep the cell busy forever::

    python examples/continuous_mode.py                  # in-process emulator
    python examples/continuous_mode.py --max-rounds 2   # the limit cuts the series short
    python examples/continuous_mode.py --host 127.0.0.1 --port 4000

Part 3 of the teaching cell has ``rounds = 3`` (start a running server
with ``mmkuka emulator --cell teaching``).
"""

from __future__ import annotations

import contextlib
import sys
import time

from _common import example_parser, halt_unless, parse_args, server_from_args, show

from mmkuka import (
    MSR_SW_PROJ,
    FailedCount,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Start_Measure,
)

PART = 3
FEATURES = (1, 2)


def main(argv: list[str] | None = None) -> int:
    parser = example_parser(__doc__)
    parser.add_argument("--max-rounds", type=int, default=10, help="round limit (default 10)")
    parser.add_argument("--max-seconds", type=float, default=60, help="time limit (default 60)")
    args = parse_args(parser, argv)

    with contextlib.ExitStack() as stack:
        host, port, emulator = server_from_args(stack, args)

        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 60, host=host, port=port)
        stack.callback(session.close)
        MSR_Status = MSR_SW_PROJ(PART, 1)
        show(session, MSR_Status)
        halt_unless(MSR_Status, 8105)

        # KRL (sketch):
        #   Round = 0
        #   REPEAT
        #     Round = Round + 1
        #     MSR_Start_Measure(3,"pin","REP01",1,0,0,0,0,0,0,0,0,MSR_Continuous_Mode,MSR_Status)
        #     ... MSR_Measure_Feature per feature ...
        #     MSR_End_Measure(3,Judge,Failed_Count[],MSR_Status)
        #   UNTIL (MSR_Continuous_Mode==0) OR (Round>=Max_Rounds)
        rounds: list[tuple[int, int, int, FailedCount, int]] = []
        deadline = time.monotonic() + args.max_seconds
        finished = False
        for Round in range(1, args.max_rounds + 1):
            print(f"--- round {Round}")
            # The same part (same SN) every round: it is the measurement that repeats.
            MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(PART, "pin", "REP01", 1)
            show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
            halt_unless(MSR_Status, 8100)
            for Index_Num in FEATURES:
                MSR_Status = MSR_Measure_Feature(PART, Index_Num)
                show(session, MSR_Status)
                halt_unless(MSR_Status, 8101)
            Judge, Failed_Count, MSR_Status = MSR_End_Measure(PART)
            show(session, MSR_Status, Judge=Judge, Failed_Count=Failed_Count)
            halt_unless(MSR_Status, 8102)
            rounds.append((Round, MSR_Continuous_Mode, Judge, Failed_Count, MSR_Status))
            # The value that decides is the one 801 returned at the start of the round.
            if MSR_Continuous_Mode == 0:
                print("MSR_Continuous_Mode was 0: that was the last round")
                finished = True
                break
            if time.monotonic() > deadline:
                print(f"STOPPED: --max-seconds {args.max_seconds:g} passed; the series is not done")
                break
            print("MSR_Continuous_Mode was 1: back to MSR_Start_Measure")
        else:
            print(
                f"STOPPED: --max-rounds {args.max_rounds} reached; the server still asks "
                "for more rounds"
            )

        # The summary the operator sees: one line per round.
        print()
        print("round  Continuous_Mode  Judge  Failed_Count[1..3]  MSR_Status")
        for Round, mode, judge, counts, status in rounds:
            print(f"{Round:5d}  {mode:15d}  {judge:5d}  {list(counts)!s:<18}  {status:10d}")
        ng = sum(1 for r in rounds if r[2] == 0)
        print(f"{len(rounds)} round(s) measured, {ng} NG")

        if emulator is not None:
            # In-process only: the repeatability itself, item by item across rounds.
            records = [r for r in emulator.history if r.part_id == PART][-len(rounds) :]
            print("repeatability (the emulator's records):")
            names = [(i.feature, i.name) for i in records[0].items]
            for feature, name in names:
                values = [
                    i.value
                    for r in records
                    for i in r.items
                    if (i.feature, i.name) == (feature, name)
                ]
                shown = "  ".join(f"{v:8.4f}" for v in values)
                spread = max(values) - min(values)
                print(f"  feature {feature} {name:<9} {shown}   range {spread:.4f}")
    return 0 if finished else 1


if __name__ == "__main__":
    sys.exit(main())
