"""The robot program of the worked example in docs/real-cell-workflow.md.

Two parts through the KRL sequence: part 1 ("bracket", features 1..3, its serial
number given late by 804 and shown by 805), then part 2 ("cover") in continuous mode:
801 again while it answers Continuous_Mode 1. The same program ran on the cell (its
capture is capture.jsonl) and runs on the bench::

    python examples/real_cell/robot_program.py              # the bench, in one process
    python examples/real_cell/robot_program.py --port 4000  # a server on 127.0.0.1:4000

Without ``--port`` it starts the emulator in this process, replaying capture.jsonl
under learned.toml (what ``mmkuka emulator --replay`` does), and prints the replay
report at the end. ``--profile`` is the wire profile the robot side speaks (default:
learned.toml beside this file). ``--also-measure N`` measures feature N of part 1
as well: a request the capture does not hold, to see a replay fall back.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from mmkuka import (
    MSR_SW_PROJ,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Set_Piece_Info,
    MSR_Start_Measure,
    MSR_View_Piece_Data,
)
from mmkuka.emulator import Emulator

HERE = Path(os.path.relpath(Path(__file__).resolve().parent))  # short paths in messages
CUSTOMS = (0, 0, 0, 0, 0, 0, 0, 0)  # Custom_int1..8, always sent


def cycle(also_measure: int | None = None) -> None:
    """The KRL sequence, one line printed per routine."""
    print(f"MSR_SW_PROJ(1, 1) = {MSR_SW_PROJ(1, 1)}")

    # Part 1: no serial number at the start; 804 gives it before 803 judges the part.
    mode, status = MSR_Start_Measure(1, "bracket", "", 1, *CUSTOMS)
    print(f"MSR_Start_Measure(1, bracket) = Continuous_Mode {mode}, status {status}")
    for feature in (1, 2, 3) if also_measure is None else (1, 2, 3, also_measure):
        print(f"MSR_Measure_Feature(1, {feature}) = {MSR_Measure_Feature(1, feature)}")
    print(f"MSR_Set_Piece_Info(1, B0001) = {MSR_Set_Piece_Info(1, 'B0001')}")
    judge, failed, status = MSR_End_Measure(1)
    print(f"MSR_End_Measure(1) = Judge {judge}, Failed_Count {list(failed)}, status {status}")
    print(f"MSR_View_Piece_Data(1, B0001) = {MSR_View_Piece_Data(1, 'B0001')}")

    # Part 2, continuous mode: measure again while 801 answers Continuous_Mode 1.
    for _ in range(5):  # bounded: a server that always says 1 cannot loop us forever
        mode, status = MSR_Start_Measure(2, "cover", "C0001", 1, *CUSTOMS)
        print(f"MSR_Start_Measure(2, cover) = Continuous_Mode {mode}, status {status}")
        print(f"MSR_Measure_Feature(2, 1) = {MSR_Measure_Feature(2, 1)}")
        judge, failed, status = MSR_End_Measure(2)
        print(f"MSR_End_Measure(2) = Judge {judge}, Failed_Count {list(failed)}, status {status}")
        if mode != 1:
            break


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--host", default="127.0.0.1", help="the server (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="the server's port; none: replay in-process")
    parser.add_argument("--profile", default=str(HERE / "learned.toml"), help="wire profile")
    parser.add_argument("--also-measure", type=int, metavar="N", help="measure feature N too")
    args = parser.parse_args(argv)
    with contextlib.ExitStack() as stack:
        emulator = None
        host, port = args.host, args.port
        if port is None:
            emulator = stack.enter_context(
                Emulator(profile=args.profile, replay=HERE / "capture.jsonl")
            )
            host, port = emulator.host, emulator.port
        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host=host, port=port,
                                 profile=args.profile)  # fmt: skip
        stack.callback(session.close)
        cycle(args.also_measure)
    if emulator is not None and emulator.replay is not None:
        print("\n".join(emulator.replay.report().lines()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
