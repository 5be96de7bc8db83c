"""``mmkuka calibrate``: run a hand-eye calibration (701) with the simulated robot.

Runs ``MM_Init_Socket`` and then ``MM_Calib(--move-type, --pos-jps, --wait, --ext)``
with a :class:`~mmkuka.SimulatedRobot` at a neutral pose, printing one line per point
and the final TOP_Status. The server is found by the rule every command shares:
127.0.0.1:4000 (an emulator on this machine) unless ``--xml`` or ``--host``/``--port``
name another. Exit status 0 when the calibration finished (7101), 1 otherwise, 2 for a
usage or configuration error (nothing is sent then).

Example, against ``mmkuka emulator`` on this machine::

    mmkuka calibrate --wait 0.1
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from mmkuka._calibration import CalibrationStep, SimulatedRobot, check_calibration_args
from mmkuka._checks import check_seconds
from mmkuka._commands._common import add_server_options, announce, fail, plain, resolve_server
from mmkuka._errors import ConfigError, InvalidArgument
from mmkuka._krl import MM_Init_Socket
from mmkuka._status import Status, describe

__all__ = ["REPORTS_LOGGERS", "register", "run"]

REPORTS_LOGGERS = ("mmkuka.krl", "mmkuka.calibration")
"""This command prints TOP_Status and its reason itself (see :mod:`mmkuka._cli`)."""


def register(subparsers: Any) -> None:
    """Add the ``calibrate`` sub-command to ``subparsers``."""
    parser = subparsers.add_parser(
        "calibrate",
        help="run a hand-eye calibration (701) with the simulated robot",
        description=plain(__doc__.split("\n\n")[1]) if __doc__ else None,
    )
    add_server_options(parser)
    parser.add_argument(
        "--move-type",
        type=int,
        default=2,
        choices=(1, 2),
        help="1 = LIN, 2 = PTP (default: %(default)s)",
    )
    parser.add_argument(
        "--pos-jps",
        type=int,
        default=1,
        choices=(1, 2),
        help="1 = go to the flange pose, 2 = to the joints (default: %(default)s)",
    )
    parser.add_argument(
        "--wait",
        type=float,
        default=2.0,
        metavar="SECONDS",
        help="Wait_time after each move (default: %(default)s)",
    )
    parser.add_argument(
        "--ext", type=float, default=0.0, help="Ext: the E1 value reported (default: %(default)s)"
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="Time_Out for each reply (default: %(default)s)",
    )
    parser.set_defaults(func=run)


def _print_step(step: CalibrationStep) -> None:
    what = "end pose" if step.final else f"point {step.n:3d}"
    result = "reached" if step.reached else "NOT reached"
    print(f"{what}: {step.kind.name} to {step.target} {result}", flush=True)


def run(args: argparse.Namespace) -> int:
    """Run the calibration; returns the exit status."""
    try:
        check_calibration_args(
            args.move_type, args.pos_jps, args.wait, args.ext,
            names=("--move-type", "--pos-jps", "--wait", "--ext"),
        )  # fmt: skip
        check_seconds("--timeout", args.timeout)
        target = resolve_server(args)
        config = target.config
        if config.alive_flag is None or config.recv_flag is None:
            raise ConfigError(f"{config.source}: needs <ALIVE Set_Flag> and a receive Set_Flag")
        session = MM_Init_Socket(
            config.source,
            config.alive_flag,
            config.recv_flag,
            args.timeout,
            host=target.host,
            port=target.port,
        )
    except (ConfigError, InvalidArgument) as exc:
        return fail("calibrate", exc)
    announce("calibrate", target)
    robot = SimulatedRobot()
    print(f"calibrating against {target.host}:{target.port}, robot at {robot.pose}", flush=True)
    with session:
        status = session.MM_Calib(
            args.move_type, args.pos_jps, args.wait, args.ext, robot=robot, progress=_print_step
        )
    print(f"TOP_Status = {status} ({describe(status)})")
    if session.last_error is not None:
        print(f"reason: {session.last_error}", file=sys.stderr)
    return 0 if status == Status.CALIB_POSE_DELIVERED else 1
