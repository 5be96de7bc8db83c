"""Hand-eye calibration (701) as a KUKA program runs it: ``MM_Calib(2,1,2,0)``.

By default this starts an emulator in this process (a dozen points on a sphere cap)
and drives a :class:`mmkuka.SimulatedRobot` through them::

    python examples/calibration.py                 # Wait_time 2 s per point, as the seed
    python examples/calibration.py --wait 0.1      # quicker
    python examples/calibration.py --host 127.0.0.1 --port 4000   # a running server

To drive a real robot, implement the four methods of :class:`mmkuka.RobotMotion`
(see ``MyRobot`` at the bottom) and pass ``robot=MyRobot(...)`` to ``MM_Init_Socket``
or to ``MM_Calib``.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import mmkuka
from mmkuka._calibration import CalibrationStep

# `python examples/calibration.py` puts examples/ on sys.path by itself; this line is
# for loading the file by its path instead (tests/test_calibration_emulator.py does).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import example_parser, parse_args, server_from_args


def show(step: CalibrationStep) -> None:
    """Progress: one line per point (the MM_Calib ``progress`` hook)."""
    label = "end pose " if step.final else f"point {step.n:2d}"
    result = "reached" if step.reached else "NOT reached -> state 2"
    print(f"  {label}: {step.kind.name} to {step.target}  {result}")


def main(argv: list[str] | None = None) -> int:
    parser = example_parser(__doc__)
    parser.add_argument("--wait", type=float, default=2.0, help="Wait_time, seconds (default 2)")
    args = parse_args(parser, argv)

    with contextlib.ExitStack() as stack:
        # The emulator's built-in cell has the calibration points (a dozen on a sphere
        # cap); the next line names the server, so no separate announcement.
        host, port, emulator = server_from_args(stack, args, cell=None, announce=False)

        # KRL: MM_Init_Socket("XML_Kuka_MSR", 20, 30, 10)  -- flags as in the XML file.
        # host/port override the XML's <IP>/<PORT> (192.168.174.1:4000 on a real cell).
        robot = mmkuka.SimulatedRobot()  # starts at a neutral pose; moves instantly
        session = mmkuka.MM_Init_Socket(
            "XML_Kuka_MSR", 20, 30, 10, host=host, port=port, robot=robot
        )
        stack.callback(session.close)
        print(f"MM_Calib(2,1,{args.wait:g},0) against {host}:{port}; robot at {robot.pose}")

        # KRL: TOP_Status = MM_Calib(2, 1, 2, 0)
        #   Move_Type 2 = PTP, Pos_Jps 1 = go to the returned flange pose,
        #   Wait_time 2 s to settle before each capture, Ext 0 = E1 value (no 7th axis).
        top_status = mmkuka.MM_Calib(2, 1, args.wait, 0, progress=show)

        print(f"TOP_Status = {top_status} ({mmkuka.describe(top_status)})")
        if session.last_error is not None:
            print(f"reason: {session.last_error}", file=sys.stderr)
        if emulator is not None:
            driver = emulator.calibration
            same = all(r.pose == r.target.pose for r in driver.reported)
            print(f"emulator recorded {len(driver.reported)} reached point(s), "
                  f"{len(driver.failures)} failure(s); reported == handed out: {same}")  # fmt: skip
            # The 701 lines: state 0 + the robot's pose, joints and E1; the reply hands
            # out the first point (done 0). Every exchange used one connection.
            exchanges = emulator.exchanges
            first = exchanges[0]
            print(f"{len(exchanges)} exchange(s) on {len({e.conn for e in exchanges})} "
                  f"connection(s); the first:")  # fmt: skip
            print(f"  -> {first.request.decode('ascii')}")
            print(f"  <- {(first.reply or b'').decode('ascii').strip()}")
    return 0 if top_status == mmkuka.Status.CALIB_POSE_DELIVERED else 1


# A skeleton of a user robot: the four methods of mmkuka.RobotMotion. Replace the
# `controller` calls with your robot's API (RSI, a KUKA.PLC mxAutomation bridge, ROS...).
#
# class MyRobot:
#     def __init__(self, controller):
#         self.controller = controller
#
#     def current_pose(self) -> mmkuka.Pose:
#         return mmkuka.Pose(*self.controller.read_flange())    # X, Y, Z mm; A, B, C deg
#
#     def current_joints(self) -> mmkuka.Joints:
#         return mmkuka.Joints(*self.controller.read_axes())    # A1..A6 deg
#
#     def current_e1(self) -> float:
#         return 0.0                                            # no 7th axis
#
#     def move(self, target, kind, point) -> bool:
#         # target: a Pose (Pos_Jps 1) or Joints (Pos_Jps 2); kind: MoveKind.LIN / PTP.
#         # Block until the robot stands still; return False (or raise mmkuka.MoveError)
#         # if it cannot get there: MM_Calib then reports state 2 and goes on.
#         linear = kind is mmkuka.MoveKind.LIN
#         if isinstance(target, mmkuka.Pose):
#             return self.controller.move_cartesian(*target, linear=linear)
#         return self.controller.move_axes(*target, linear=linear)
#
# status = mmkuka.MM_Calib(2, 1, 2, 0, robot=MyRobot(controller))

if __name__ == "__main__":
    sys.exit(main())
