"""``mmkuka calibrate``: run a hand-eye calibration (701) with the simulated robot.

Runs ``MM_Init_Socket`` for ``--xml`` and then ``MM_Calib(--move-type, --pos-jps,
--wait, --ext)`` with a :class:`~mmkuka._calibration.SimulatedRobot` at a neutral pose,
printing one line per point and the final TOP_Status. Exit status 0 when the
calibration finished (7101), 1 otherwise, 2 for a usage or configuration error.

Example, against an emulator on this machine::

    mmkuka calibrate --host 127.0.0.1 --port 7000 --wait 0.1
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from mmkuka._calibration import CalibrationStep, SimulatedRobot
from mmkuka._config import DEFAULT_CONFIG_NAME, load_config
from mmkuka._errors import ConfigError, InvalidArgument
from mmkuka._krl import MM_Init_Socket
from mmkuka._status import Status, describe

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    """Add the ``calibrate`` sub-command to ``subparsers``."""
    parser = subparsers.add_parser(
        "calibrate",
        help="run a hand-eye calibration (701) with the simulated robot",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    parser.add_argument(
        "--xml",
        default=DEFAULT_CONFIG_NAME,
        metavar="FILE",
        help="EthernetKRL XML name or path (default: %(default)s)",
    )
    parser.add_argument("--host", help="server address (default: the XML's <IP>)")
    parser.add_argument("--port", type=int, help="server port (default: the XML's <PORT>)")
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
        config = load_config(args.xml)
        if config.alive_flag is None or config.recv_flag is None:
            raise ConfigError(f"{config.source}: needs <ALIVE Set_Flag> and a receive Set_Flag")
        session = MM_Init_Socket(
            args.xml,
            config.alive_flag,
            config.recv_flag,
            args.timeout,
            host=args.host,
            port=args.port,
        )
    except (ConfigError, InvalidArgument) as exc:
        print(f"mmkuka calibrate: {exc}", file=sys.stderr)
        return 2
    robot = SimulatedRobot()
    print(f"calibrating against {session.client.transport.peer}, robot at {robot.pose}")
    try:
        with session:
            status = session.MM_Calib(
                args.move_type,
                args.pos_jps,
                args.wait,
                args.ext,
                robot=robot,
                progress=_print_step,
            )
    except (ConfigError, InvalidArgument) as exc:
        print(f"mmkuka calibrate: {exc}", file=sys.stderr)
        return 2
    print(f"TOP_Status = {status} ({describe(status)})")
    if session.last_error is not None:
        print(f"reason: {session.last_error}", file=sys.stderr)
    return 0 if status == Status.CALIB_POSE_DELIVERED else 1
