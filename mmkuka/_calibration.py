"""Hand-eye calibration, robot side: poses, joints, the robot interface and the 701 loop.

Mech-MSR's calibration tool hands out calibration points one by one over a single
connection and the robot drives to each (the 701 loop). This module holds:

* :class:`Pose` and :class:`Joints`: immutable, validated KUKA values with wire
  formatting (6 decimals, never ``-0.000000``);
* :class:`RobotMotion`: the :class:`typing.Protocol` a user implements to drive a real
  robot (four methods), and :class:`SimulatedRobot`, which moves instantly;
* :func:`run_calibration`: the point loop on one open link (the client's connection),
  used by :meth:`mmkuka.Client.calibrate` and ``MM_Calib``.

The loop is bounded: at most ``max_points`` points (default :data:`DEFAULT_MAX_POINTS`)
are driven to, and every reply has its own ``timeout``. A server that keeps handing out
points past the limit ends the loop with :class:`~mmkuka.CalibrationLimitExceeded`, a
:class:`~mmkuka.RemoteProtocolError` (so ``MM_Calib`` answers -99).

The 701 request carries 14 fields by default (state, X..C, A1..A6), the layout the
sibling Mech-Vision interface documents and Mech-Mind's own robot code sends. ``Ext``
(``MM_Calib``'s 4th argument) is the external-axis value the robot holds during its
calibration moves: it is handed to the robot with every point
(:attr:`CalibrationPoint.e1`) and recorded on every :class:`Move`; a profile whose
``[commands.MM_Calib] request`` lists ``"E1"`` also sends it as a 15th field.

Implementing a real robot takes a dozen lines::

    class MyRobot:
        def current_pose(self) -> Pose:
            return Pose(*controller.read_flange())         # X, Y, Z, A, B, C
        def current_joints(self) -> Joints:
            return Joints(*controller.read_axes())         # A1..A6
        def current_e1(self) -> float:
            return 0.0                                     # no 7th axis
        def move(self, target, kind, point) -> bool:
            # target is a Pose (Pos_Jps 1) or Joints (Pos_Jps 2); kind LIN or PTP;
            # point.e1 is the external axis value to hold (MM_Calib's Ext).
            # Return False (or raise MoveError) if the target cannot be reached.
            linear = kind is MoveKind.LIN
            if isinstance(target, Pose):
                return controller.move_cartesian(*target, linear=linear)
            return controller.move_axes(*target, linear=linear)
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable, Generator, Iterator, Mapping
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, runtime_checkable

import attrs

from mmkuka._checks import MAX_SECONDS, check_choice, check_int, check_real, check_seconds
from mmkuka._errors import (
    CalibrationFailed,
    CalibrationLimitExceeded,
    ConfigError,
    InvalidArgument,
    MoveError,
)
from mmkuka._status import Status, describe
from mmkuka.protocol._fields import FieldValue, format_float

if TYPE_CHECKING:
    from mmkuka._transport import Link
    from mmkuka.protocol.codec import Reply, Request, WireCodec

__all__ = [
    "DEFAULT_MAX_POINTS",
    "JOINT_FIELDS",
    "NEUTRAL_JOINTS",
    "NEUTRAL_POSE",
    "POSE_FIELDS",
    "CalibrationFailed",
    "CalibrationLimitExceeded",
    "CalibrationOp",
    "CalibrationPlan",
    "CalibrationPoint",
    "CalibrationResult",
    "CalibrationStep",
    "Drive",
    "ExchangeRequest",
    "Joints",
    "Move",
    "MoveError",
    "MoveKind",
    "Pose",
    "ReadE1",
    "ReadPosition",
    "RobotMotion",
    "Settle",
    "SimulatedRobot",
    "TargetKind",
    "Workspace",
    "calibration_steps",
    "check_calibration_args",
    "check_calibration_profile",
    "checked_position",
    "drive_calibration",
    "next_step",
    "plan_calibration",
    "robot_position",
    "run_calibration",
]

log = logging.getLogger("mmkuka.calibration")

POSE_FIELDS: tuple[str, ...] = ("X", "Y", "Z", "A", "B", "C")
"""The flange pose fields in wire order: X, Y, Z in mm; A, B, C KUKA Euler angles in °."""

JOINT_FIELDS: tuple[str, ...] = tuple(f"A{i}" for i in range(1, 7))
"""The six joint angles in wire order, degrees."""

DEFAULT_MAX_POINTS = 1000
"""Most calibration points one run drives to (real calibrations use 10..100)."""

MAX_WAIT_TIME_S = MAX_SECONDS
"""Longest accepted ``Wait_time``, seconds: keeps the whole loop bounded."""

_ROUTINE = "MM_Calib"
_FINISHED = int(Status.CALIB_POSE_DELIVERED)  # 7101


# -- values -------------------------------------------------------------------------


def _real(value: Any) -> Any:
    # Ints become floats so that Pose(1, ...) and Pose(1.0, ...) are the same value, and
    # -0.0 becomes 0.0; anything else is left for the validator to refuse clearly.
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value) + 0.0
    return value


def _finite(instance: object, attribute: attrs.Attribute[float], value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, float) or not math.isfinite(value):
        raise InvalidArgument(
            f"{type(instance).__name__}.{attribute.name}", value, "must be a finite number"
        )


def _coordinate() -> Any:
    return attrs.field(converter=_real, validator=_finite)


_V = TypeVar("_V", bound="_Values")


class _Values:
    """Shared behaviour of :class:`Pose` and :class:`Joints` (fields in wire order)."""

    FIELDS: tuple[str, ...] = ()

    @classmethod
    def from_mapping(cls: type[_V], values: Mapping[str, FieldValue]) -> _V:
        """Build from a mapping holding every field by name (e.g. decoded 701 outputs)."""
        return cls(*(values[n] for n in cls.FIELDS))

    def as_tuple(self) -> tuple[float, ...]:
        """The values in wire order."""
        return tuple(getattr(self, n) for n in self.FIELDS)

    def as_dict(self) -> dict[str, float]:
        """The values by wire field name (the shape the codec takes)."""
        return {n: getattr(self, n) for n in self.FIELDS}

    def wire(self) -> str:
        """The values as they go on the wire: ``"800.000000,0.000000,..."``."""
        return ",".join(format_float(v) for v in self.as_tuple())

    def __iter__(self) -> Iterator[float]:
        return iter(self.as_tuple())

    def __str__(self) -> str:
        # KRL's look: {X 800.000, Y 0.000, ...}
        inner = ", ".join(
            f"{n} {format_float(v, 3)}" for n, v in zip(self.FIELDS, self, strict=True)
        )
        return "{" + inner + "}"


@attrs.frozen(str=False)
class Pose(_Values):
    """A KUKA flange pose: X, Y, Z in mm; A, B, C Euler angles (Z, Y', X'') in degrees.

    Every value must be a finite number (ints are stored as floats). ``str(pose)``
    is KRL-like, ``wire()`` gives the wire text (6 decimals, never ``-0.000000``).

    Raises:
        InvalidArgument: a value is not a finite number.
    """

    FIELDS = POSE_FIELDS

    X: float = _coordinate()
    Y: float = _coordinate()
    Z: float = _coordinate()
    A: float = _coordinate()
    B: float = _coordinate()
    C: float = _coordinate()


@attrs.frozen(str=False)
class Joints(_Values):
    """The six joint angles A1..A6 of a KUKA arm, in degrees.

    Raises:
        InvalidArgument: a value is not a finite number.
    """

    FIELDS = JOINT_FIELDS

    A1: float = _coordinate()
    A2: float = _coordinate()
    A3: float = _coordinate()
    A4: float = _coordinate()
    A5: float = _coordinate()
    A6: float = _coordinate()


NEUTRAL_POSE = Pose(800.0, 0.0, 1000.0, 180.0, 0.0, 180.0)
"""Where the default :class:`SimulatedRobot` starts: in front of the robot, tool down."""

NEUTRAL_JOINTS = Joints(0.0, -90.0, 90.0, 0.0, 90.0, 0.0)
"""The joints of the default :class:`SimulatedRobot` (a plausible, not exact, match)."""


@attrs.frozen
class CalibrationPoint:
    """One point as the server hands it out, and the external axis to hold there.

    Attributes:
        pose: the flange pose.
        joints: the matching joint angles.
        e1: the external axis value (E1, mm) the robot holds during the move:
            ``MM_Calib``'s ``Ext`` (0 without a 7th axis).
    """

    pose: Pose
    joints: Joints
    e1: float = 0.0


class MoveKind(enum.IntEnum):
    """How the robot moves to a target (``Move_Type``)."""

    LIN = 1
    """Linear (Cartesian straight line)."""
    PTP = 2
    """Point to point (joint interpolated)."""


class TargetKind(enum.IntEnum):
    """Which part of the server's point the robot drives to (``Pos_Jps``)."""

    POSE = 1
    """The returned flange pose (X..C)."""
    JOINTS = 2
    """The returned joint angles (A1..A6)."""


# -- the robot interface ------------------------------------------------------------


@runtime_checkable
class RobotMotion(Protocol):
    """What the calibration loop needs from a robot (real or simulated).

    Every method is called from the thread running the calibration, one at a time.
    """

    def current_pose(self) -> Pose:
        """The current flange pose (reported in every 701 request)."""
        ...

    def current_joints(self) -> Joints:
        """The current joint angles A1..A6 (reported in every 701 request)."""
        ...

    def current_e1(self) -> float:
        """The external axis E1 value; 0.0 without a 7th axis (used when Ext is None)."""
        ...

    def move(self, target: Pose | Joints, kind: MoveKind, point: CalibrationPoint) -> bool:
        """Move to ``target`` with ``kind`` and wait until the robot stands still.

        Args:
            target: ``point.pose`` (Pos_Jps 1) or ``point.joints`` (Pos_Jps 2).
            kind: :attr:`MoveKind.LIN` or :attr:`MoveKind.PTP` (Move_Type 1 or 2).
            point: the server's whole point (pose and joints), for robots that use
                both; most implementations ignore it.

        Returns:
            True if the target was reached, False if not (the loop reports state 2).

        Raises:
            MoveError: same as returning False. Any other exception aborts the
                calibration (the connection is closed, the exception propagates).
        """
        ...


@attrs.frozen
class Workspace:
    """An axis-aligned box the simulated flange must stay in (mm); bounds inclusive."""

    x: tuple[float, float] = (-math.inf, math.inf)
    y: tuple[float, float] = (-math.inf, math.inf)
    z: tuple[float, float] = (-math.inf, math.inf)

    def contains(self, pose: Pose) -> bool:
        """True if ``pose``'s X, Y, Z lie inside the box."""
        return all(
            lo <= v <= hi for v, (lo, hi) in ((pose.X, self.x), (pose.Y, self.y), (pose.Z, self.z))
        )


@attrs.frozen
class Move:
    """One entry of :attr:`SimulatedRobot.trajectory`.

    Attributes:
        target: what the robot was told to go to (a Pose or Joints).
        kind: LIN or PTP.
        reached: whether it got there.
        point: the server's whole point the move belonged to.
        e1: the external axis value held during the move (``point.e1``).
    """

    target: Pose | Joints
    kind: MoveKind
    reached: bool
    point: CalibrationPoint
    e1: float = 0.0


class SimulatedRobot:
    """A robot that moves instantly: a :class:`RobotMotion` for tests and demos.

    On a successful move it adopts both the pose and the joints of the server's
    point (it does no kinematics). A move whose destination pose lies outside
    ``workspace`` fails and leaves the robot where it was.

    Args:
        pose: the start flange pose (default :data:`NEUTRAL_POSE`).
        joints: the start joints (default :data:`NEUTRAL_JOINTS`).
        e1: the external axis value it reports.
        workspace: limits that make a move fail, or None for none.

    Attributes:
        pose: the flange pose the robot is at now.
        joints: its joints now.
        e1: its external axis value.
        trajectory: every move, in order (:class:`Move`).
    """

    def __init__(
        self,
        pose: Pose = NEUTRAL_POSE,
        joints: Joints = NEUTRAL_JOINTS,
        e1: float = 0.0,
        workspace: Workspace | None = None,
    ) -> None:
        if not isinstance(pose, Pose):
            raise InvalidArgument("pose", pose, "must be a mmkuka.Pose")
        if not isinstance(joints, Joints):
            raise InvalidArgument("joints", joints, "must be a mmkuka.Joints")
        check_real("e1", e1)
        self.pose = pose
        self.joints = joints
        self.e1 = float(e1)
        self.workspace = workspace
        self.trajectory: list[Move] = []

    def __repr__(self) -> str:
        return f"SimulatedRobot(pose={self.pose}, joints={self.joints}, e1={self.e1})"

    def current_pose(self) -> Pose:
        """The current flange pose."""
        return self.pose

    def current_joints(self) -> Joints:
        """The current joint angles."""
        return self.joints

    def current_e1(self) -> float:
        """The external axis value."""
        return self.e1

    def move(self, target: Pose | Joints, kind: MoveKind, point: CalibrationPoint) -> bool:
        """Jump to ``point`` unless its pose lies outside the workspace."""
        reached = self.workspace is None or self.workspace.contains(point.pose)
        if reached:
            self.pose, self.joints = point.pose, point.joints
        self.trajectory.append(Move(target, MoveKind(kind), reached, point, point.e1))
        return reached


# -- the loop -----------------------------------------------------------------------


@attrs.frozen
class CalibrationStep:
    """Progress of one point, given to the ``progress`` callback after the move.

    Attributes:
        n: the point number, 1-based; the final move to the end pose has
            ``n = points + 1`` and ``final = True``.
        point: the server's point.
        target: what the robot was told to go to (``point.pose`` or ``point.joints``).
        kind: LIN or PTP.
        reached: whether the robot got there.
        final: True for the move to the safe end pose (done = 1).
    """

    n: int
    point: CalibrationPoint
    target: Pose | Joints
    kind: MoveKind
    reached: bool
    final: bool = False


@attrs.frozen
class CalibrationResult:
    """The outcome of a calibration run.

    Attributes:
        status: TOP_Status: 7101 when finished, else the server's status code.
        steps: every move, in order (the last one is the end move when finished).
    """

    status: int
    steps: tuple[CalibrationStep, ...]

    @property
    def ok(self) -> bool:
        """True when the server finished the calibration (7101 with done 1)."""
        return self.status == _FINISHED and self.finished

    @property
    def finished(self) -> bool:
        """True when the server sent done 1 and the robot moved to the end pose."""
        return bool(self.steps) and self.steps[-1].final

    @property
    def points(self) -> int:
        """Calibration points handed out (the end pose not counted)."""
        return sum(1 for s in self.steps if not s.final)

    @property
    def reached(self) -> int:
        """Calibration points reached (state 1 sent, or to be sent)."""
        return sum(1 for s in self.steps if not s.final and s.reached)

    @property
    def failed(self) -> int:
        """Calibration points not reached (state 2)."""
        return sum(1 for s in self.steps if not s.final and not s.reached)

    @property
    def end_reached(self) -> bool:
        """True when the robot reached the end pose."""
        return self.finished and self.steps[-1].reached


def check_calibration_args(
    move_type: object,
    pos_jps: object,
    wait_time: object,
    ext: object,
    max_points: object = DEFAULT_MAX_POINTS,
    *,
    names: tuple[str, str, str, str] = ("Move_Type", "Pos_Jps", "Wait_time", "Ext"),
) -> tuple[MoveKind, TargetKind, float, float | None, int]:
    """Check the calibration arguments before anything is sent.

    Args:
        move_type: 1 = LIN, 2 = PTP.
        pos_jps: 1 = drive to the returned flange pose, 2 = to the returned joints.
        wait_time: seconds to settle after each move, 0 <= wait_time <= 3600.
        ext: the E1 value reported, a finite number, or None (ask the robot).
        max_points: most points to drive to, an integer >= 1.
        names: the parameter names used in error messages.

    Raises:
        InvalidArgument: naming the parameter and its rule.
    """
    kind = MoveKind(check_choice(names[0], move_type))
    target = TargetKind(check_choice(names[1], pos_jps))
    wait_s = check_seconds(names[2], wait_time, allow_zero=True)
    e1 = None if ext is None else check_real(names[3], ext)
    limit = check_int("max_points", max_points, 1, 2**31 - 1, "must be an integer >= 1")
    return kind, target, wait_s, e1, limit


def check_calibration_profile(codec: WireCodec, target: TargetKind) -> None:
    """Refuse a profile whose 701 reply lacks ``Done`` or the chosen target's fields.

    Such a profile would make the robot drive to zeros; callers check it before
    connecting.

    Args:
        codec: the wire codec whose profile is checked.
        target: which half of each point the robot drives to (Pos_Jps).

    Raises:
        ConfigError: naming the profile, the command and the missing fields.
    """
    reply = set(codec.profile[_ROUTINE].reply)
    needed = ("Done", *(POSE_FIELDS if target is TargetKind.POSE else JOINT_FIELDS))
    missing = [n for n in needed if n not in reply]
    if missing:
        raise ConfigError(
            f"{codec.profile.source}: [commands.{_ROUTINE}] reply lacks {missing}, "
            f"needed for Pos_Jps={int(target)}"
        )


def _report(progress: Callable[[CalibrationStep], None] | None, step: CalibrationStep) -> None:
    if progress is None:
        return
    try:
        progress(step)
    except Exception:  # a broken display must not leave the robot mid-calibration
        log.exception("calibration progress callback failed on point %d", step.n)


def checked_position(pose: object, joints: object) -> tuple[Pose, Joints]:
    """``(pose, joints)`` as a robot reported them, checked to be a Pose and Joints.

    A user robot returning a tuple would otherwise fail deep in the codec.

    Raises:
        TypeError: ``pose`` is not a :class:`Pose` or ``joints`` not a :class:`Joints`
            (a fault of the robot class, not of the exchange).
    """
    if not isinstance(pose, Pose):
        raise TypeError(f"robot.current_pose() returned {pose!r}; it must return a mmkuka.Pose")
    if not isinstance(joints, Joints):
        raise TypeError(
            f"robot.current_joints() returned {joints!r}; it must return a mmkuka.Joints"
        )
    return pose, joints


def robot_position(robot: RobotMotion) -> tuple[Pose, Joints]:
    """Read the robot's flange pose and joints, checking the robot returns the right types.

    Args:
        robot: the robot to ask.

    Returns:
        ``(pose, joints)``.

    Raises:
        TypeError: see :func:`checked_position`.
    """
    return checked_position(robot.current_pose(), robot.current_joints())


def move_failed(target: Pose | Joints, exc: MoveError) -> bool:
    """A :class:`MoveError` from ``move`` is a point not reached (state 2): log it."""
    log.warning("move to %s failed: %s", target, exc)
    return False


def _move(
    robot: RobotMotion, target: Pose | Joints, kind: MoveKind, point: CalibrationPoint
) -> bool:
    try:
        return bool(robot.move(target, kind, point))
    except MoveError as exc:
        return move_failed(target, exc)


# -- the loop, sans-IO ----------------------------------------------------------------
#
# The point loop of protocol.md §5 is written once, as a generator that yields what it
# needs done (read the robot, exchange a request, move, settle) and is sent the answer.
# A driver does the I/O: run_calibration() with a sync link and robot, and the asyncio
# driver of mmkuka.aio with an async link and a robot whose methods may be coroutines.


@attrs.frozen
class ReadPosition:
    """Ask the robot for its pose and joints; answer ``(Pose, Joints)``."""


@attrs.frozen
class ReadE1:
    """Ask the robot for its external axis value; answer a float."""


@attrs.frozen
class ExchangeRequest:
    """Send ``request`` on the loop's connection; answer its :class:`Reply`.

    Attributes:
        request: the 701 request event.
    """

    request: Request


@attrs.frozen
class Drive:
    """Move the robot (``robot.move(target, kind, point)``); answer reached (bool)."""

    target: Pose | Joints
    kind: MoveKind
    point: CalibrationPoint


@attrs.frozen
class Settle:
    """Wait ``seconds`` for vibration to settle; answer None."""

    seconds: float


CalibrationOp = ReadPosition | ReadE1 | ExchangeRequest | Drive | Settle
"""What :func:`calibration_steps` asks its driver to do."""


@attrs.frozen
class CalibrationPlan:
    """The checked arguments of one calibration run (see :func:`plan_calibration`)."""

    kind: MoveKind
    target: TargetKind
    wait_s: float
    ext: float | None
    max_points: int
    timeout_s: float


def plan_calibration(
    codec: WireCodec,
    *,
    move_type: object,
    pos_jps: object,
    wait_time: object,
    ext: object,
    timeout: object,
    max_points: object = DEFAULT_MAX_POINTS,
) -> CalibrationPlan:
    """Check a run's arguments and the profile, before anything is sent.

    Raises:
        InvalidArgument: an argument breaks its rule.
        ConfigError: the wire profile's 701 reply lacks a needed field.
    """
    kind, target, wait_s, e1, limit = check_calibration_args(
        move_type, pos_jps, wait_time, ext, max_points
    )
    seconds = check_seconds("timeout", timeout)
    check_calibration_profile(codec, target)
    return CalibrationPlan(kind, target, wait_s, e1, limit, seconds)


def calibration_steps(
    codec: WireCodec,
    plan: CalibrationPlan,
    *,
    peer: str,
    progress: Callable[[CalibrationStep], None] | None = None,
) -> Generator[CalibrationOp, Any, CalibrationResult]:
    """The 701 point loop of protocol.md §5, sans-IO: yields ops, returns the result.

    Sends state 0 with the robot's pose, joints and E1; then for each reply: check
    ``701`` and ``7101``, move to the returned pose (Pos_Jps 1) or joints (2) with LIN
    (Move_Type 1) or PTP (2), stop after moving if done = 1, else settle and send state
    1 (reached) or 2 (failed) with the robot's new pose.

    Args:
        codec: the wire codec (its profile decides the field order).
        plan: the checked arguments.
        peer: the server, for the log.
        progress: called after every move; an exception in it is logged and ignored.

    Raises:
        CalibrationLimitExceeded: more than ``plan.max_points`` points handed out.
        InvalidArgument: the robot's E1 is not a finite number.
    """
    kind, target_kind, wait_s = plan.kind, plan.target, plan.wait_s
    e1_value = plan.ext
    if e1_value is None:
        e1_value = check_real("robot.current_e1()", (yield ReadE1()))
    steps: list[CalibrationStep] = []
    state = 0
    log.info(
        "%s: start (Move_Type %s, Pos_Jps %s, Wait_time %g s, E1 %s) on %s",
        _ROUTINE, kind.name, target_kind.name, wait_s, format_float(e1_value), peer,
    )  # fmt: skip
    while True:
        pose, joints = yield ReadPosition()
        args: dict[str, object] = {
            "State": state,
            **pose.as_dict(),
            **joints.as_dict(),
            "E1": e1_value,
        }
        reply: Reply = yield ExchangeRequest(codec.request(_ROUTINE, args))
        if not reply.ok:
            log.warning(
                "%s: server answered %s (%s) after %d point(s)",
                _ROUTINE, reply.status, describe(reply.status), len(steps),
            )  # fmt: skip
            return CalibrationResult(reply.status, tuple(steps))
        point = CalibrationPoint(
            Pose.from_mapping(reply.outputs), Joints.from_mapping(reply.outputs), e1_value
        )
        final = reply.outputs["Done"] == 1
        n = len(steps) + 1
        if not final and n > plan.max_points:
            raise CalibrationLimitExceeded(
                plan.max_points, CalibrationResult(reply.status, tuple(steps))
            )
        target = point.pose if target_kind is TargetKind.POSE else point.joints
        reached: bool = yield Drive(target, kind, point)
        step = CalibrationStep(n, point, target, kind, reached, final)
        steps.append(step)
        if final:
            log_level = logging.INFO if reached else logging.WARNING
            log.log(log_level, "%s: finished after %d point(s); end pose %s %s",
                    _ROUTINE, n - 1, target, "reached" if reached else "NOT reached")  # fmt: skip
            _report(progress, step)
            return CalibrationResult(reply.status, tuple(steps))
        log.info("%s: point %d: %s %s %s", _ROUTINE, n, kind.name, target,
                 "reached" if reached else "not reached")  # fmt: skip
        _report(progress, step)
        if wait_s > 0:
            yield Settle(wait_s)  # let vibration settle before the camera captures
        state = 1 if reached else 2


def run_calibration(
    link: Link,
    codec: WireCodec,
    robot: RobotMotion,
    *,
    move_type: int,
    pos_jps: int,
    wait_time: float,
    ext: float | None,
    timeout: float,
    max_points: int = DEFAULT_MAX_POINTS,
    progress: Callable[[CalibrationStep], None] | None = None,
    sleep: Callable[[float], None] | None = None,
) -> CalibrationResult:
    """Run the 701 point loop (:func:`calibration_steps`) on one open ``link``.

    Args:
        link: an open link holding the client's lock; the caller closes it.
        codec: the wire codec (its profile decides the field order).
        robot: the robot to drive.
        move_type, pos_jps, wait_time: as for ``MM_Calib``.
        ext: the external axis value held during the moves (given to the robot on
            every point, and sent as E1 when the profile's 701 request has it); None
            takes ``robot.current_e1()`` (read once, at the start).
        timeout: seconds for each reply (from its request's send).
        max_points: most points driven to; one more raises.
        progress: called after every move with a :class:`CalibrationStep`; an
            exception in it is logged and ignored.
        sleep: the wait used for ``wait_time`` (tests inject a fake).

    Returns:
        The result: status 7101 when finished, else the server's error status.

    Raises:
        InvalidArgument: an argument breaks its rule (nothing was sent).
        ConfigError: the wire profile's 701 reply lacks a needed field.
        CalibrationLimitExceeded: more than ``max_points`` points handed out.
        CommunicationError: send/receive failed, or a reply missed its deadline.
        RemoteProtocolError: a reply breaks the protocol.
    """
    plan = plan_calibration(
        codec, move_type=move_type, pos_jps=pos_jps, wait_time=wait_time, ext=ext,
        timeout=timeout, max_points=max_points,
    )  # fmt: skip
    return drive_calibration(link, codec, robot, plan, progress=progress, sleep=sleep)


def drive_calibration(
    link: Link,
    codec: WireCodec,
    robot: RobotMotion,
    plan: CalibrationPlan,
    *,
    progress: Callable[[CalibrationStep], None] | None = None,
    sleep: Callable[[float], None] | None = None,
) -> CalibrationResult:
    """Drive :func:`calibration_steps` on ``link`` with a checked ``plan``.

    Raises as :func:`run_calibration`.
    """
    do_sleep = sleep if sleep is not None else time.sleep
    perform: dict[type[CalibrationOp], Callable[[Any], object]] = {
        ExchangeRequest: lambda op: link.exchange(op.request, time.monotonic() + plan.timeout_s),
        ReadPosition: lambda op: robot_position(robot),
        Drive: lambda op: _move(robot, op.target, op.kind, op.point),
        ReadE1: lambda op: robot.current_e1(),
        Settle: lambda op: do_sleep(op.seconds),
    }
    steps = calibration_steps(codec, plan, peer=link.peer, progress=progress)
    op = next_step(steps, None)
    while not isinstance(op, CalibrationResult):
        op = next_step(steps, perform[type(op)](op))
    return op


def next_step(
    steps: Generator[CalibrationOp, Any, CalibrationResult], answer: object
) -> CalibrationOp | CalibrationResult:
    """Give :func:`calibration_steps` the answer to its last op; its next op, or the result."""
    try:
        return steps.send(answer)
    except StopIteration as done:
        result: CalibrationResult = done.value
        return result
