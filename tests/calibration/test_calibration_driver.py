"""The emulator's calibration driver and its [calibration] settings (no sockets)."""

from __future__ import annotations

import math
import sys
from typing import Any

import pytest

from mmkuka._calibration import CalibrationPoint, Joints, Pose
from mmkuka._errors import ConfigError, InvalidArgument
from mmkuka.emulator._calibration import (
    DEFAULT_NOMINAL_POSE,
    CalibrationDriver,
    CalibrationSettings,
    calibration_settings_from_toml,
    default_calibration_settings,
    sphere_cap_points,
)
from mmkuka.protocol import default_codec

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

START = CalibrationPoint(Pose(700, 1, 1100, 90, 0, 180), Joints(10, -80, 85, 0, 85, 5))
P = [
    CalibrationPoint(Pose(800 + i, i, 900, 180, i, 180), Joints(i, -90, 90, 0, 90, -i))
    for i in range(4)
]


def args(state: int, point: CalibrationPoint = START, e1: float = 0.0) -> dict[str, Any]:
    return {"State": state, **point.pose.as_dict(), **point.joints.as_dict(), "E1": e1}


def outputs(point: CalibrationPoint, done: int) -> dict[str, Any]:
    return {"Done": done, **point.pose.as_dict(), **point.joints.as_dict()}


def test_full_run_hands_out_every_point_then_the_start_pose() -> None:
    driver = CalibrationDriver(CalibrationSettings(P[:3]))
    assert driver.handle(args(0)) == (7101, outputs(P[0], 0))
    assert driver.active and driver.start_point == START
    assert driver.handle(args(1, P[0], e1=3.0)) == (7101, outputs(P[1], 0))
    assert driver.handle(args(1, P[1])) == (7101, outputs(P[2], 0))
    assert not driver.finished
    assert driver.handle(args(1, P[2])) == (7101, outputs(START, 1))
    assert driver.finished and not driver.active
    assert driver.reported_poses == (P[0].pose, P[1].pose, P[2].pose)
    assert driver.reached_points == tuple(P[:3])
    assert [r.index for r in driver.reported] == [0, 1, 2]
    assert driver.reported[0].e1 == 3.0 and driver.reported[0].joints == P[0].joints
    assert driver.failures == ()


def test_state_2_records_the_failure_and_skips() -> None:
    driver = CalibrationDriver(CalibrationSettings(P[:3], max_failures=1))
    driver.handle(args(0))
    assert driver.handle(args(2)) == (7101, outputs(P[1], 0))
    assert driver.handle(args(1, P[1])) == (7101, outputs(P[2], 0))
    assert driver.handle(args(1, P[2])) == (7101, outputs(START, 1))
    assert driver.failures == (0,)
    assert [r.index for r in driver.reported] == [1, 2]


def test_more_failures_than_allowed_reply_7004_and_end_the_run() -> None:
    driver = CalibrationDriver(CalibrationSettings(P, max_failures=2))
    driver.handle(args(0))
    assert driver.handle(args(2))[0] == 7101
    assert driver.handle(args(2))[0] == 7101
    assert driver.handle(args(2)) == (7004, {})
    assert driver.aborted and not driver.active and driver.failures == (0, 1, 2)
    assert driver.handle(args(1)) == (7001, {})  # the run is over
    assert driver.handle(args(0)) == (7101, outputs(P[0], 0))  # a restart works
    assert driver.failures == () and not driver.aborted and driver.starts == 2


def test_max_failures_zero_fails_on_the_first_failure() -> None:
    driver = CalibrationDriver(CalibrationSettings(P, max_failures=0))
    driver.handle(args(0))
    assert driver.handle(args(2)) == (7004, {})


@pytest.mark.parametrize("state", [1, 2])
def test_report_before_start_or_after_finish_is_7001(state: int) -> None:
    driver = CalibrationDriver(CalibrationSettings(P[:1]))
    assert driver.handle(args(state)) == (7001, {})
    assert not driver.active and driver.reported == () and driver.failures == ()
    driver.handle(args(0))
    assert driver.handle(args(1, P[0]))[1]["Done"] == 1
    assert driver.handle(args(state)) == (7001, {})
    assert driver.reported_poses == (P[0].pose,)


def test_state_0_restarts_mid_run() -> None:
    driver = CalibrationDriver(CalibrationSettings(P))
    driver.handle(args(0))
    driver.handle(args(1, P[0]))
    other = CalibrationPoint(Pose(1, 2, 3, 4, 5, 6), Joints(1, 2, 3, 4, 5, 6))
    assert driver.handle(args(0, other)) == (7101, outputs(P[0], 0))
    assert driver.reported == () and driver.start_point == other
    driver.reset()
    assert driver.start_point is None and driver.starts == 0 and not driver.active


@pytest.mark.parametrize(
    "bad",
    [
        {"State": 3},
        {"State": -1},
        {"State": True},
        {"State": "1"},
        {"X": math.nan},
        {"A6": math.inf},
        {"E1": math.nan},
        {"Y": "abc"},
    ],
)
def test_malformed_arguments_are_7001(bad: dict[str, Any]) -> None:
    driver = CalibrationDriver(CalibrationSettings(P))
    assert driver.handle({**args(0), **bad}) == (7001, {})
    assert not driver.active


def test_configured_end_point_and_empty_point_list() -> None:
    end = CalibrationPoint(Pose(0, 0, 1500, 0, 90, 0), Joints(0, -90, 90, 0, 0, 0))
    driver = CalibrationDriver(CalibrationSettings(P[:1], end=end))
    driver.handle(args(0))
    assert driver.handle(args(1, P[0])) == (7101, outputs(end, 1))
    empty = CalibrationDriver(CalibrationSettings(()))
    assert empty.handle(args(0)) == (7101, outputs(START, 1))


def test_replies_encode_with_the_codec() -> None:
    codec = default_codec()
    driver = CalibrationDriver(CalibrationSettings(P[:1]))
    status, out = driver.handle(args(0))
    line = codec.encode_reply("MM_Calib", status, out)
    assert line == (
        b"701,7101,0,800.000000,0.000000,900.000000,180.000000,0.000000,180.000000,"
        b"0.000000,-90.000000,90.000000,0.000000,90.000000,0.000000\r\n"
    )
    request = codec.decode_request(codec.encode_request("MM_Calib", args(1, P[0])).rstrip(b"\r\n"))
    assert driver.handle(request.args)[1]["Done"] == 1
    assert codec.encode_reply("MM_Calib", 7004, {}) == b"701,7004\r\n"


# -- settings -----------------------------------------------------------------------


def test_default_settings_are_a_dozen_points_on_a_sphere_cap() -> None:
    settings = default_calibration_settings()
    assert len(settings.points) == 12 and settings.max_failures == 3 and settings.end is None
    assert settings.points[0].pose == DEFAULT_NOMINAL_POSE
    board = (DEFAULT_NOMINAL_POSE.X, DEFAULT_NOMINAL_POSE.Y, DEFAULT_NOMINAL_POSE.Z - 150)
    for point in settings.points:
        distance = math.dist(board, (point.pose.X, point.pose.Y, point.pose.Z))
        assert distance == pytest.approx(150, abs=0.01)
        assert all(-180 < a <= 180 for a in (point.pose.A, point.pose.B, point.pose.C))
        assert all(abs(j) <= 180 for j in point.joints)
    assert len(set(settings.points)) == 12  # all distinct
    # Values are short decimals, so the wire round trip is exact.
    for point in settings.points:
        assert Pose(*(float(t) for t in point.pose.wire().split(","))) == point.pose


def test_sphere_cap_arguments_are_checked() -> None:
    assert len(sphere_cap_points(count=1)) == 1
    assert len(sphere_cap_points(count=30, tilt=0)) == 30
    for kwargs in ({"count": 0}, {"radius": 0}, {"tilt": 90}, {"radius": math.nan}):
        with pytest.raises(InvalidArgument):
            sphere_cap_points(**kwargs)


def test_settings_from_toml_defaults_generated_and_explicit() -> None:
    assert calibration_settings_from_toml({}, "cell.toml") == default_calibration_settings()
    data = tomllib.loads(
        """
        [calibration]
        max_failures = 0
        nominal_pose = [500, 100, 800, 0, 90, 0]
        count = 5
        radius = 200
        tilt = 10.5
        """
    )
    settings = calibration_settings_from_toml(data["calibration"], "cell.toml")
    assert len(settings.points) == 5 and settings.max_failures == 0
    assert settings.points[0].pose == Pose(500, 100, 800, 0, 90, 0)
    assert settings.source == "cell.toml"
    data = tomllib.loads(
        """
        [[calibration.points]]
        pose = [800, 0, 900, 180, 0, 180]
        joints = [0, -90, 90, 0, 90, 0.12345678]
        [[calibration.points]]
        pose = [810, 0, 900, 180, 0, 180]
        joints = [0, -90, 90, 0, 90, 0]
        [calibration.end]
        pose = [0, 0, 1500, 0, 90, 0]
        joints = [0, -90, 90, 0, 0, 0]
        """
    )
    settings = calibration_settings_from_toml(data["calibration"], "cell.toml")
    assert [p.pose.X for p in settings.points] == [800.0, 810.0]
    assert settings.points[0].joints.A6 == 0.123457  # rounded to the wire's 6 decimals
    assert settings.end == CalibrationPoint(Pose(0, 0, 1500, 0, 90, 0), Joints(0, -90, 90, 0, 0, 0))


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ({"bogus": 1}, ["bogus"]),
        ({"max_failures": -1}, ["max_failures"]),
        ({"max_failures": True}, ["max_failures"]),
        ({"count": 0}, ["count"]),
        ({"count": 10**6}, ["count"]),
        ({"radius": -5}, ["radius"]),
        ({"tilt": 95}, ["tilt"]),
        ({"tilt": "x"}, ["tilt"]),
        ({"nominal_pose": [1, 2, 3]}, ["nominal_pose", "6"]),
        ({"nominal_joints": [1, 2, 3, 4, 5, math.nan]}, ["nominal_joints"]),
        ({"points": []}, ["points"]),
        ({"points": [{"pose": [0] * 6}]}, ["points[0]", "joints"]),
        ({"points": [{"pose": [0] * 6, "joints": [0] * 6, "speed": 1}]}, ["points[0]", "speed"]),
        ({"points": [{"pose": [0] * 6, "joints": [0] * 5}]}, ["points[0].joints"]),
        ({"points": ["x"]}, ["points[0]"]),
        ({"points": [{"pose": [0] * 6, "joints": [0] * 6}], "count": 3}, ["count"]),
        ({"end": {"pose": [0] * 6}}, ["end"]),
    ],
)
def test_settings_from_toml_errors_name_source_and_key(
    table: dict[str, Any], words: list[str]
) -> None:
    with pytest.raises(ConfigError) as info:
        calibration_settings_from_toml(table, "cell.toml")
    message = str(info.value)
    assert message.startswith("cell.toml: [calibration]")
    for word in words:
        assert word in message


def test_settings_validate_directly() -> None:
    with pytest.raises(InvalidArgument):
        CalibrationSettings(P, max_failures=-1)
    with pytest.raises(InvalidArgument):
        CalibrationSettings([P[0], "point"])  # type: ignore[list-item]
    assert CalibrationSettings(iter(P)).points == tuple(P)
