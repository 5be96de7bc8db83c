"""Emulator side of hand-eye calibration (701): the point list and its driver.

The emulator keeps one :class:`CalibrationDriver` and, under its own lock, passes it
every decoded 701 request (``driver.handle(request.args)``); it encodes the answer with
``codec.encode_reply("MM_Calib", status, outputs)``. A 701 line that fails to decode
(wrong field count, non-numeric field) is answered ``701,7001`` by the emulator itself.

Driver rules (the calibration loop of the wire protocol):

* state 0 (start / restart): forget any previous run, remember the reported pose as
  the start pose, reply 7101 with done 0 and the first point;
* state 1 (reached): record the reported pose for the point handed out last, reply
  the next point;
* state 2 (failed to reach): record the failure and skip to the next point; once more
  than :attr:`CalibrationSettings.max_failures` points failed, reply 7004 and end the
  run (a new state 0 restarts);
* after the last point: reply done 1 with the safe end pose (the configured ``end``
  point, else the start pose and joints reported with state 0) and finish;
* state 1 or 2 with no run in progress (before any state 0, after done 1 or after
  7004): reply 7001 (calibration parameter error) and change nothing. *Decision*: the
  server cannot know which point the robot means, and Mech-MSR's tool likewise needs
  its start request first.

Outputs of an error reply are not sent (the codec writes ``701,<status>`` only).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import attrs

from mmkuka._calibration import JOINT_FIELDS, POSE_FIELDS, CalibrationPoint, Joints, Pose
from mmkuka._checks import check_real, in_file
from mmkuka._errors import ConfigError, InvalidArgument
from mmkuka._status import Status
from mmkuka.protocol._fields import FieldValue, format_float

__all__ = [
    "DEFAULT_NOMINAL_JOINTS",
    "DEFAULT_NOMINAL_POSE",
    "CalibrationDriver",
    "CalibrationPoint",
    "CalibrationSettings",
    "ReportedPose",
    "calibration_settings_from_toml",
    "default_calibration_settings",
    "sphere_cap_points",
]

_OK = int(Status.CALIB_POSE_DELIVERED)  # 7101
_PARAMETER_ERROR = int(Status.CALIB_PARAMETER_ERROR)  # 7001
_FAILED_TO_REACH = int(Status.CALIB_ROBOT_FAILED_TO_REACH)  # 7004

DEFAULT_NOMINAL_POSE = Pose(800.0, 0.0, 900.0, 180.0, 0.0, 180.0)
"""Nominal flange pose of the default point list: above the board, tool pointing down."""

DEFAULT_NOMINAL_JOINTS = Joints(0.0, -90.0, 90.0, 0.0, 90.0, 0.0)
"""Joint angles that go with :data:`DEFAULT_NOMINAL_POSE` (plausible, not exact IK)."""

_MAX_POINTS = 10_000  # more than any real calibration; keeps a hostile cell file bounded


def _wire_round(value: float) -> float:
    # Points are kept at the wire's 6 decimals, so that what a robot reports back after
    # reaching a point compares equal to the point handed out.
    return float(format_float(value))


def _wrap_degrees(angle: float) -> float:
    """Wrap into (-180, 180], the range KUKA reports A/B/C in."""
    wrapped = math.remainder(angle, 360.0)
    return 180.0 if wrapped == -180.0 else wrapped


def _outputs(point: CalibrationPoint, done: int) -> dict[str, FieldValue]:
    """The 701 reply outputs (Done, X..C, A1..A6) for ``point``."""
    return {"Done": done, **point.pose.as_dict(), **point.joints.as_dict()}


@attrs.frozen
class ReportedPose:
    """What the robot said it reached (state 1) for one handed-out point.

    Attributes:
        index: the point's index in :attr:`CalibrationSettings.points` (0-based).
        target: the point that was handed out.
        pose: the robot's pose in its state-1 request.
        joints: its joints in that request.
        e1: its E1 in that request.
    """

    index: int
    target: CalibrationPoint
    pose: Pose
    joints: Joints
    e1: float


def _point_tuple(points: Iterable[CalibrationPoint]) -> tuple[CalibrationPoint, ...]:
    result = tuple(points)
    for i, point in enumerate(result):
        if not isinstance(point, CalibrationPoint):
            raise InvalidArgument(f"points[{i}]", point, "must be a CalibrationPoint")
    return result


@attrs.frozen
class CalibrationSettings:
    """The emulator's calibration configuration (the cell file's ``[calibration]``).

    Attributes:
        points: the points handed out, in order.
        max_failures: how many points may fail (state 2); one more ends the run with
            7004.
        end: the safe end point sent with done 1; ``None`` means the start pose and
            joints the robot reported with state 0.
        source: where the settings came from, for messages.
    """

    points: tuple[CalibrationPoint, ...] = attrs.field(converter=_point_tuple)
    max_failures: int = attrs.field(default=3)
    end: CalibrationPoint | None = None
    source: str = attrs.field(default="default", eq=False)

    @max_failures.validator
    def _check_max_failures(self, attribute: attrs.Attribute[int], value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise InvalidArgument("max_failures", value, "must be an integer >= 0")


def sphere_cap_points(
    nominal_pose: Pose = DEFAULT_NOMINAL_POSE,
    nominal_joints: Joints = DEFAULT_NOMINAL_JOINTS,
    *,
    count: int = 12,
    radius: float = 150.0,
    tilt: float = 25.0,
) -> tuple[CalibrationPoint, ...]:
    """Points on a sphere cap around ``nominal_pose``, all looking at the same spot.

    The spot is ``radius`` mm below the nominal flange position (the calibration
    board). The first point is the nominal pose; the others lie on two rings at
    ``tilt / 2`` and ``tilt`` degrees from the vertical, with B and C tilted by the
    same angles so the tool keeps pointing at the board. The joints are the nominal
    joints shifted in proportion (plausible values for a simulator, not inverse
    kinematics). Values are rounded to 3 decimals.

    Args:
        nominal_pose: the centre of the cap (flange pose).
        nominal_joints: the joints at the centre of the cap.
        count: number of points, >= 1.
        radius: distance from the board, mm, > 0.
        tilt: largest angle from the vertical, degrees, 0 <= tilt < 90.
    """
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= _MAX_POINTS:
        raise InvalidArgument("count", count, f"must be an integer 1..{_MAX_POINTS}")
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise InvalidArgument("radius", radius, "must be a finite number > 0 (mm)")
    if not (isinstance(tilt, (int, float)) and math.isfinite(tilt) and 0 <= tilt < 90):
        raise InvalidArgument("tilt", tilt, "must be a number 0 <= tilt < 90 (degrees)")
    x0, y0, z0, a0, b0, c0 = nominal_pose.as_tuple()
    board_z = z0 - radius
    # One point at the top, then the rest split between an inner and an outer ring.
    rings: list[tuple[float, int]] = [(0.0, 1)]
    rest = count - 1
    inner = rest // 3
    if inner:
        rings.append((tilt / 2.0, inner))
    if rest - inner:
        rings.append((tilt, rest - inner))
    points = []
    for theta_deg, n in rings:
        theta = math.radians(theta_deg)
        for k in range(n):
            phi = 2.0 * math.pi * k / n + (math.pi / n if theta_deg < tilt else 0.0)
            dx = radius * math.sin(theta) * math.cos(phi)
            dy = radius * math.sin(theta) * math.sin(phi)
            dz = radius * math.cos(theta)
            tilt_b = theta_deg * math.cos(phi)  # tilt about Y' follows the X offset
            tilt_c = theta_deg * math.sin(phi)  # tilt about X'' follows the Y offset
            pose = Pose(
                *(
                    round(v, 3)
                    for v in (
                        x0 + dx,
                        y0 + dy,
                        board_z + dz,
                        _wrap_degrees(a0),
                        _wrap_degrees(b0 - tilt_b),
                        _wrap_degrees(c0 + tilt_c),
                    )
                )
            )
            j = nominal_joints.as_tuple()
            joints = Joints(
                *(
                    round(v, 3)
                    for v in (
                        j[0] + math.degrees(math.atan2(y0 + dy, x0 + dx) - math.atan2(y0, x0)),
                        j[1] + 0.05 * dx,
                        j[2] - 0.04 * dx + 0.02 * (dz - radius),
                        j[3] + 0.5 * tilt_c,
                        j[4] - tilt_b,
                        j[5] - 0.5 * tilt_c,
                    )
                )
            )
            points.append(CalibrationPoint(pose, joints))
    return tuple(points)


def default_calibration_settings() -> CalibrationSettings:
    """Twelve points on a sphere cap around :data:`DEFAULT_NOMINAL_POSE`, 3 failures allowed."""
    return CalibrationSettings(sphere_cap_points())


# -- the [calibration] table of a cell file ------------------------------------------

_KEYS = frozenset(
    {"max_failures", "points", "end", "nominal_pose", "nominal_joints", "count", "radius",
     "tilt"}
)  # fmt: skip
_GENERATOR_KEYS = ("nominal_pose", "nominal_joints", "count", "radius", "tilt")
_POINT_KEYS = frozenset({"pose", "joints"})


def _numbers(value: object, n: int, where: str, names: Sequence[str]) -> tuple[float, ...]:
    if (
        not isinstance(value, list)
        or len(value) != n
        or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        )
    ):
        raise ConfigError(f"{where}: must be a list of {n} finite numbers ({', '.join(names)})")
    return tuple(_wire_round(float(v)) for v in value)


def _point(value: object, where: str) -> CalibrationPoint:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: must be a table with pose = [X, Y, Z, A, B, C] and "
                          "joints = [A1, ..., A6]")  # fmt: skip
    unknown = set(value) - _POINT_KEYS
    missing = _POINT_KEYS - set(value)
    if unknown or missing:
        problem = f"unknown key(s) {sorted(unknown)}" if unknown else f"missing {sorted(missing)}"
        raise ConfigError(f"{where}: {problem}; a point has exactly 'pose' and 'joints'")
    pose = Pose(*_numbers(value["pose"], 6, f"{where}.pose", POSE_FIELDS))
    joints = Joints(*_numbers(value["joints"], 6, f"{where}.joints", JOINT_FIELDS))
    return CalibrationPoint(pose, joints)


def _number(value: object, where: str) -> float:
    return in_file(where, check_real, value)


def calibration_settings_from_toml(table: Mapping[str, Any], source: str) -> CalibrationSettings:
    """Build settings from a cell file's ``[calibration]`` table (``{}`` gives defaults).

    Schema (every key optional)::

        [calibration]
        max_failures = 3                  # points that may fail; one more -> 7004
        # Either generate a sphere cap (defaults shown) ...
        nominal_pose = [800, 0, 900, 180, 0, 180]   # X, Y, Z mm; A, B, C degrees
        nominal_joints = [0, -90, 90, 0, 90, 0]     # A1..A6 degrees
        count = 12                        # points, 1..10000
        radius = 150.0                    # mm from the board, > 0
        tilt = 25.0                       # largest angle from vertical, 0 <= tilt < 90
        # ... or list the points explicitly (not both):
        [[calibration.points]]
        pose = [800, 0, 900, 180, 0, 180]
        joints = [0, -90, 90, 0, 90, 0]
        # Optional safe end point (default: the start pose the robot reported):
        [calibration.end]
        pose = [...]
        joints = [...]

    Explicit values are rounded to the wire's 6 decimals.

    Args:
        table: the parsed ``[calibration]`` table.
        source: the cell file's name, for messages.

    Raises:
        ConfigError: naming ``source``, the key and the problem.
    """
    where = f"{source}: [calibration]"
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: must be a table")
    unknown = set(table) - _KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_KEYS)}")
    max_failures = table.get("max_failures", 3)
    if isinstance(max_failures, bool) or not isinstance(max_failures, int) or max_failures < 0:
        raise ConfigError(f"{where} max_failures: {max_failures!r} must be an integer >= 0")
    end = _point(table["end"], f"{where} end") if "end" in table else None
    generator = [k for k in _GENERATOR_KEYS if k in table]
    if "points" in table:
        if generator:
            raise ConfigError(
                f"{where}: 'points' lists the points explicitly; remove {generator} "
                "(they only shape the generated sphere cap)"
            )
        raw = table["points"]
        if not isinstance(raw, list) or not raw:
            raise ConfigError(f"{where} points: must be a non-empty array of tables "
                              "([[calibration.points]])")  # fmt: skip
        if len(raw) > _MAX_POINTS:
            raise ConfigError(f"{where} points: {len(raw)} points, at most {_MAX_POINTS}")
        points = tuple(_point(p, f"{where} points[{i}]") for i, p in enumerate(raw))
    else:
        nominal_pose = DEFAULT_NOMINAL_POSE
        nominal_joints = DEFAULT_NOMINAL_JOINTS
        if "nominal_pose" in table:
            nominal_pose = Pose(
                *_numbers(table["nominal_pose"], 6, f"{where} nominal_pose", POSE_FIELDS)
            )
        if "nominal_joints" in table:
            nominal_joints = Joints(
                *_numbers(table["nominal_joints"], 6, f"{where} nominal_joints", JOINT_FIELDS)
            )
        count = table.get("count", 12)
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= _MAX_POINTS:
            raise ConfigError(f"{where} count: {count!r} must be an integer 1..{_MAX_POINTS}")
        radius = _number(table.get("radius", 150.0), f"{where} radius")
        if radius <= 0:
            raise ConfigError(f"{where} radius: {radius!r} must be > 0 (mm)")
        tilt = _number(table.get("tilt", 25.0), f"{where} tilt")
        if not 0 <= tilt < 90:
            raise ConfigError(f"{where} tilt: {tilt!r} must be 0 <= tilt < 90 (degrees)")
        points = sphere_cap_points(
            nominal_pose, nominal_joints, count=count, radius=radius, tilt=tilt
        )
    return CalibrationSettings(points, max_failures, end, source=source)


# -- the driver ---------------------------------------------------------------------


class CalibrationDriver:
    """The server's side of the 701 loop: hands out points, records what was reached.

    Not thread-safe by itself: the emulator calls :meth:`handle` under its lock.

    Args:
        settings: the point list and limits.
    """

    def __init__(self, settings: CalibrationSettings | None = None) -> None:
        self.settings = settings if settings is not None else default_calibration_settings()
        self._reported: list[ReportedPose] = []
        self._failures: list[int] = []
        self._start: CalibrationPoint | None = None
        self._pending: int | None = None  # index of the point handed out last
        self._active = False
        self._finished = False
        self._aborted = False
        self.starts = 0
        self.reset()

    # -- inspection ----------------------------------------------------------------

    @property
    def reported(self) -> tuple[ReportedPose, ...]:
        """Every state-1 report of the current run, in order."""
        return tuple(self._reported)

    @property
    def reported_poses(self) -> tuple[Pose, ...]:
        """The poses the robot said it reached, one per reached point, in order."""
        return tuple(r.pose for r in self._reported)

    @property
    def reached_points(self) -> tuple[CalibrationPoint, ...]:
        """The handed-out points the robot reported reaching, in order."""
        return tuple(r.target for r in self._reported)

    @property
    def failures(self) -> tuple[int, ...]:
        """Indexes of the points the robot failed to reach (state 2), in order."""
        return tuple(self._failures)

    @property
    def start_point(self) -> CalibrationPoint | None:
        """The pose and joints reported with the last state 0, or None."""
        return self._start

    @property
    def active(self) -> bool:
        """True while a run is in progress (after state 0, before done 1 or 7004)."""
        return self._active

    @property
    def finished(self) -> bool:
        """True once done 1 was sent for the current run."""
        return self._finished

    @property
    def aborted(self) -> bool:
        """True once the current run ended with 7004 (too many failures)."""
        return self._aborted

    @property
    def end_point(self) -> CalibrationPoint | None:
        """The safe end point of the current run (configured, else the start point)."""
        return self.settings.end if self.settings.end is not None else self._start

    def reset(self) -> None:
        """Forget every run (as at construction)."""
        self._reported.clear()
        self._failures.clear()
        self._start = None
        self._pending = None
        self._active = False
        self._finished = False
        self._aborted = False
        self.starts = 0

    # -- the protocol --------------------------------------------------------------

    def handle(self, args: Mapping[str, FieldValue]) -> tuple[int, dict[str, FieldValue]]:
        """Answer one decoded 701 request.

        Args:
            args: the request by field name (State, X..C, A1..A6, E1); fields the
                wire profile leaves out are 0, as the codec gives them.

        Returns:
            ``(status, outputs)``; outputs are empty for an error status.
        """
        try:
            state = args.get("State")
            pose = Pose(*(float(args.get(n, 0.0)) for n in POSE_FIELDS))
            joints = Joints(*(float(args.get(n, 0.0)) for n in JOINT_FIELDS))
            e1 = float(args.get("E1", 0.0))
        except (TypeError, ValueError):  # InvalidArgument is a ValueError
            return _PARAMETER_ERROR, {}
        if isinstance(state, bool) or state not in (0, 1, 2) or not math.isfinite(e1):
            return _PARAMETER_ERROR, {}
        if state == 0:
            self.reset_run(CalibrationPoint(pose, joints))
            return self._hand_out(0)
        if not self._active or self._pending is None:
            return _PARAMETER_ERROR, {}
        index = self._pending
        target = self.settings.points[index]
        if state == 1:
            self._reported.append(ReportedPose(index, target, pose, joints, e1))
        else:
            self._failures.append(index)
            if len(self._failures) > self.settings.max_failures:
                self._active = False
                self._aborted = True
                self._pending = None
                return _FAILED_TO_REACH, {}
        return self._hand_out(index + 1)

    def reset_run(self, start: CalibrationPoint) -> None:
        """Start a new run from ``start`` (what state 0 does)."""
        self._reported.clear()
        self._failures.clear()
        self._start = start
        self._pending = None
        self._active = True
        self._finished = False
        self._aborted = False
        self.starts += 1

    def _hand_out(self, index: int) -> tuple[int, dict[str, FieldValue]]:
        points = self.settings.points
        if index < len(points):
            self._pending = index
            return _OK, _outputs(points[index], 0)
        end = self.end_point
        assert end is not None  # a run in progress always has its start point
        self._pending = None
        self._active = False
        self._finished = True
        return _OK, _outputs(end, 1)
