"""Status codes of the Mech-Metrics KUKA interface."""

from __future__ import annotations

import enum

__all__ = ["Status", "describe"]


class Status(enum.IntEnum):
    """Every status code the interface defines, with a one-line description.

    ``Status.COMMUNICATION_ERROR`` (-99) never travels on the wire: the robot side
    produces it when the exchange itself failed.
    """

    description: str

    def __new__(cls, value: int, description: str) -> Status:
        member = int.__new__(cls, value)
        member._value_ = value
        member.description = description
        return member

    COMMUNICATION_ERROR = (
        -99,
        "robot communication error (connect, send, receive, timeout or malformed reply)",
    )
    CALIB_POINT_REACHED = (7100, "robot reached the calibration point")
    CALIB_POSE_DELIVERED = (7101, "calibration pose delivered / calibration finished")
    CALIB_PARAMETER_ERROR = (7001, "calibration parameter error")
    CALIB_NO_FLANGE_POSE = (7002, "no calibration flange pose")
    CALIB_NO_JOINT_POSITIONS = (7003, "no calibration joint positions")
    CALIB_ROBOT_FAILED_TO_REACH = (7004, "robot failed to reach the calibration point")
    INVALID_PARAMETER = (8002, "invalid parameter (value, count or format)")
    PROJECT_NOT_OPEN = (8003, "Mech-Metrics project not open")
    PART_NOT_FOUND = (8004, "part not found")
    TASK_NOT_STARTED = (8005, "measurement task not started")
    MSR_NOT_OPEN = (8006, "Mech-MSR not open or its project for the feature not found")
    MSR_RUN_ERROR = (8007, "Mech-MSR project run error")
    METRICS_NOT_REGISTERED = (8021, "Mech-Metrics not registered")
    START_MEASURE_OK = (8100, "measurement task started")
    MEASURE_FEATURE_OK = (8101, "feature measured")
    END_MEASURE_OK = (8102, "measurement task ended and judged")
    SET_PIECE_INFO_OK = (8103, "part serial number set")
    VIEW_PIECE_DATA_OK = (8104, "part data shown")
    SWITCH_PROJECT_OK = (8105, "project switched")


def describe(status: int) -> str:
    """Return the one-line meaning of ``status``, or ``"unknown status code"``."""
    try:
        return Status(status).description  # type: ignore[call-arg]
    except ValueError:
        return "unknown status code"
