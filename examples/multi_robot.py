"""Several robots at once: one part ID each, one thread each, one session each.

In a cell with several robots (or stations), each measures its own part ID and the
measurements run side by side: Mech-Metrics keeps one task per part ID, whoever
sends the command. In Python, each robot is a thread with its own session::

    session = MM_Init_Socket(..., install=False)   # in the robot's thread
    session.MSR_Start_Measure(...)         # the session's methods, same names

A session serialises its own calls, so sharing one would make the robots wait for
each other; the module-level functions (``MSR_Start_Measure(...)``) use the session
made *last*, by any thread, so threads must not use them::

    python examples/multi_robot.py
    python examples/multi_robot.py --host 127.0.0.1 --port 4000

Parts 4, 5 and 6 of the teaching cell; each 802 takes 50 ms there, so the
robots visibly overlap. (A running server: ``mmkuka emulator --cell teaching``.)
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

from _common import example_parser, failure_reason, parse_args, server_from_args

from mmkuka import KrlSession, MM_Init_Socket, describe

# One robot per part: (part ID, Piece_Name, Piece_SN, features in visiting order).
ROBOTS = (
    (4, "door", "D0001", (1, 2)),
    (5, "hood", "H0001", (1, 2)),
    (6, "fender", "F0001", (1, 2, 3)),
)
_print_lock = threading.Lock()


class Outcome(NamedTuple):
    """What one robot's cycle ended with."""

    part: int
    name: str
    sn: str
    judge: int
    failed_count: list[int]
    status: int  # the last status: 8102 when the cycle went through
    seconds: float


def say(part: int, text: str, session: KrlSession | None = None, MSR_Status: int = 0) -> None:
    """One line per event, whole lines only (threads print at the same time).

    With the call's ``session`` and ``MSR_Status``, a -99 also prints its reason.
    """
    reason = None if session is None else failure_reason(session, MSR_Status)
    with _print_lock:
        print(f"[robot {part}] {text}")
        if reason is not None:
            print(f"[robot {part}]     {reason}")


def robot_program(
    part: int, name: str, sn: str, features: tuple[int, ...], host: str, port: int
) -> Outcome:
    """One robot's measurement cycle, run in its own thread."""
    start = time.monotonic()
    # This robot's own session (KRL: each controller runs its own MM_Init_Socket).
    # install=False: it is not made the module-wide default, which belongs to no robot.
    session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 60, host=host, port=port, install=False)
    with session:
        MSR_Continuous_Mode, MSR_Status = session.MSR_Start_Measure(part, name, sn, 1)
        say(
            part,
            f"MSR_Start_Measure({part}, {name!r}, {sn!r}, 1) -> MSR_Continuous_Mode "
            f"{MSR_Continuous_Mode}, MSR_Status {MSR_Status}",
            session,
            MSR_Status,
        )
        if MSR_Status != 8100:
            return Outcome(part, name, sn, 0, [0, 0, 0], MSR_Status, time.monotonic() - start)
        for Index_Num in features:
            # (the robot drives to the feature's measuring pose here)
            MSR_Status = session.MSR_Measure_Feature(part, Index_Num)
            say(
                part,
                f"MSR_Measure_Feature({part}, {Index_Num}) -> MSR_Status {MSR_Status}",
                session,
                MSR_Status,
            )
            if MSR_Status != 8101:
                return Outcome(part, name, sn, 0, [0, 0, 0], MSR_Status, time.monotonic() - start)
        Judge, Failed_Count, MSR_Status = session.MSR_End_Measure(part)
        say(
            part,
            f"MSR_End_Measure({part}) -> Judge {Judge}, "
            f"Failed_Count[1..3] {list(Failed_Count)}, MSR_Status {MSR_Status}",
            session,
            MSR_Status,
        )
        return Outcome(
            part, name, sn, Judge, list(Failed_Count), MSR_Status, time.monotonic() - start
        )


def main(argv: list[str] | None = None) -> int:
    # -v: each log line names its thread, since the robots' exchanges interleave.
    log_format = "%(threadName)s %(name)s %(message)s"
    args = parse_args(example_parser(__doc__), argv, log_format=log_format)

    with contextlib.ExitStack() as stack:
        host, port, emulator = server_from_args(stack, args)

        # The project is one for the whole cell, and switching it drops every open
        # task (switch_project.py). So it is chosen once, before the robots start,
        # by one program (here: the cell's main program), never by each robot.
        with MM_Init_Socket("XML_Kuka_MSR", 20, 30, 60, host=host, port=port) as cell:
            MSR_Status = cell.MSR_SW_PROJ(ROBOTS[0][0], 1)
            print(
                f"MSR_SW_PROJ({ROBOTS[0][0]}, 1) -> MSR_Status {MSR_Status} "
                f"({describe(MSR_Status)})"
            )
            reason = failure_reason(cell, MSR_Status)
            if reason is not None:
                print(f"    {reason}")
            if MSR_Status != 8105:
                return 1

        started = time.monotonic()
        with ThreadPoolExecutor(max_workers=len(ROBOTS), thread_name_prefix="robot") as pool:
            futures = [
                pool.submit(robot_program, part, name, sn, features, host, port)
                for part, name, sn, features in ROBOTS
            ]
            # Bounded: every call has its Time_Out, and we wait at most 120 s in all.
            # .result() re-raises here whatever a robot thread raised.
            outcomes = [future.result(timeout=120) for future in futures]
        wall = time.monotonic() - started

    print()
    print("part  Piece_Name  Piece_SN  Judge  Failed_Count[1..3]  MSR_Status  seconds")
    for o in sorted(outcomes):
        print(
            f"{o.part:4d}  {o.name:<10}  {o.sn:<8}  {o.judge:5d}  {o.failed_count!s:<18}  "
            f"{o.status:10d}  {o.seconds:7.2f}"
        )
    busy = sum(o.seconds for o in outcomes)
    print(
        f"{len(outcomes)} robots in parallel: {wall:.2f} s of wall time for "
        f"{busy:.2f} s of robot cycles"
    )
    if emulator is not None:
        judged = sorted(r.part_id for r in emulator.history if not r.aborted)
        connections = len({e.conn for e in emulator.exchanges})
        print(
            f"emulator: parts {judged} judged; {len(emulator.exchanges)} requests on "
            f"{connections} connections (one per command, the KUKA way)"
        )
    return 0 if all(o.status == 8102 for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
