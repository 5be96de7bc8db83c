"""What a run records and reports: routine calls, motions, messages, and the events.

The interpreter never prints: it hands an event to the ``observer`` for each line it
executes, each Mech-Mind routine (with its wire exchange and OUT values), each
motion, each message and each ``MM_Init_Socket``. ``mmkuka run`` prints them; a
Python caller may collect them or ignore them. The same records are kept in the
run's :class:`~mmkuka.krl_program.RunResult`.
"""

from __future__ import annotations

from typing import Any

import attrs

from mmkuka import CalibrationStep, Joints, Pose

__all__ = [
    "CalibrationEvent",
    "Event",
    "LineEvent",
    "Message",
    "MessageEvent",
    "MotionEvent",
    "MotionRecord",
    "PendingAction",
    "RoutineCall",
    "RoutineEvent",
    "SessionEvent",
]


@attrs.frozen
class RoutineCall:
    """One Mech-Mind routine as the program called it.

    Attributes:
        routine: its name (``MSR_Start_Measure``).
        line: the ``.src`` line of the call.
        args: the IN values, in order (strings as sent, numbers converted as KRL does).
        outputs: the OUT values written back, by the routine's parameter names
            (``Failed_Count`` as a tuple of three).
        status: the status code (8100, 8004, -99 ...); None for ``MM_Init_Socket``.
        request: the request line as sent (with its terminator), or None (none made,
            or ``MM_Calib``, whose lines are in the trace).
        reply: the reply record as read, or None.
        error: why the routine did not succeed (``session.last_error``), or None.
        seconds: how long the call took.
    """

    routine: str
    line: int
    args: tuple[Any, ...]
    outputs: tuple[tuple[str, Any], ...]
    status: int | None
    request: bytes | None
    reply: bytes | None
    error: str | None
    seconds: float


@attrs.frozen
class MotionRecord:
    """One motion of the robot interface.

    Attributes:
        line: the ``.src`` line (of the motion, or of the ``MM_Calib`` call).
        kind: ``PTP``, ``LIN``, ``PTP_REL`` or ``LIN_REL`` (a calibration move is
            ``PTP`` or ``LIN``).
        target: where the robot was told to go (absolute), a Pose or Joints.
        reached: whether it got there.
        options: what followed the target (``C_PTP``, ``#BASE``).
        source: ``"program"`` or ``"MM_Calib"``.
    """

    line: int
    kind: str
    target: Pose | Joints
    reached: bool
    options: tuple[str, ...] = ()
    source: str = "program"


@attrs.frozen
class Message:
    """A message routine (``MsgNotify``, ``MsgState``, ``MsgQuit``) as printed."""

    line: int
    routine: str
    text: str
    module: str = ""
    number: int | None = None


@attrs.frozen
class LineEvent:
    """A statement about to run: ``line`` of the ``.src``, its text, the routine, call depth."""

    line: int
    text: str
    routine: str
    depth: int


@attrs.frozen
class RoutineEvent:
    """A Mech-Mind routine finished (or ``MM_Init_Socket`` loaded its configuration)."""

    call: RoutineCall


@attrs.frozen
class SessionEvent:
    """``MM_Init_Socket`` ran: where the routines will connect, and why there.

    Attributes:
        line: the ``.src`` line.
        xml: the EthernetKRL file that was loaded.
        host, port: the server every routine connects to.
        origin: why that server: ``"from <xml file>"``, ``"--host/--port"`` or
            ``"in-process emulator"``.
        time_out: ``Time_Out`` in seconds.
    """

    line: int
    xml: str
    host: str
    port: int
    origin: str
    time_out: float


@attrs.frozen
class MotionEvent:
    """The robot interface executed a motion of the program (reached or not)."""

    motion: MotionRecord


@attrs.frozen
class CalibrationEvent:
    """One point of ``MM_Calib`` (the robot moved; ``step.final`` for the end pose)."""

    line: int
    step: CalibrationStep


@attrs.frozen
class MessageEvent:
    """A message routine ran (``MsgNotify``, ``MsgState``, ``MsgQuit``)."""

    message: Message


@attrs.frozen
class PendingAction:
    """What ``before`` (``--step``) is asked about: a ``"routine"`` or ``"motion"`` at ``line``."""

    kind: str
    line: int
    text: str


Event = LineEvent | RoutineEvent | SessionEvent | MotionEvent | CalibrationEvent | MessageEvent
