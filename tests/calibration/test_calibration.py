"""Hand-eye calibration (701), robot side: values, robot, loop, KRL, Client, CLI.

Every server here is a small loopback server on 127.0.0.1 port 0 (never any other
address); every loop is bounded by a reply count, ``max_points`` or a deadline.
"""

from __future__ import annotations

import argparse
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

import mmkuka
from mmkuka import _krl as krl
from mmkuka._calibration import (
    NEUTRAL_JOINTS,
    NEUTRAL_POSE,
    CalibrationFailed,
    CalibrationLimitExceeded,
    CalibrationPoint,
    CalibrationStep,
    Joints,
    MoveError,
    MoveKind,
    Pose,
    RobotMotion,
    SimulatedRobot,
    Workspace,
)
from mmkuka._cli import main as cli_main
from mmkuka._client import Client
from mmkuka._commands import calibrate as calibrate_cmd
from mmkuka._config import bundled_config_path, load_config
from mmkuka._errors import (
    CommunicationError,
    ConfigError,
    InvalidArgument,
    MsrError,
    ReplyTimeout,
)
from mmkuka.emulator._calibration import (
    CalibrationDriver,
    CalibrationSettings,
)
from mmkuka.protocol import DEFAULT_PROFILE, RequestError, default_codec, profile_from_mapping

HOST = "127.0.0.1"
_CONFIG = load_config(bundled_config_path())
ALIVE, RECV = _CONFIG.alive_flag, _CONFIG.recv_flag
SILENT = b""  # a handler's answer meaning "read the line, never reply"

Handler = Callable[[bytes], "bytes | None"]


class Loopback:
    """A 127.0.0.1:0 server: each request line is answered with ``handler(line)``.

    ``handler`` returns the bytes to send, :data:`SILENT` to send nothing, or None to
    close the connection. Every line received is kept in :attr:`lines`.
    """

    def __init__(self, handler: Handler) -> None:
        self.handler = handler
        self.lines: list[bytes] = []
        self.connections = 0
        self._stop = threading.Event()
        self._sock = socket.create_server((HOST, 0))
        self._sock.settimeout(0.02)
        self.port: int = self._sock.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.connections += 1
            with conn:
                self._handle(conn)

    def _handle(self, conn: socket.socket) -> None:
        conn.settimeout(0.02)
        buf = b""
        while not self._stop.is_set():
            try:
                data = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                line += b"\n"
                self.lines.append(line)
                answer = self.handler(line)
                if answer is None:
                    return
                if answer:
                    conn.sendall(answer)

    def stop(self) -> None:
        self._stop.set()
        self._sock.close()
        self._thread.join(5)
        assert not self._thread.is_alive()


@pytest.fixture
def serve() -> Iterator[Callable[[Handler], Loopback]]:
    servers: list[Loopback] = []

    def make(handler: Handler) -> Loopback:
        server = Loopback(handler)
        servers.append(server)
        return server

    yield make
    for server in servers:
        server.stop()


def scripted(*replies: bytes) -> Handler:
    """Answer the n-th request with ``replies[n]``; close after the last one."""
    pending = list(replies)

    def handle(line: bytes) -> bytes | None:
        return pending.pop(0) if pending else None

    return handle


def driver_handler(driver: CalibrationDriver) -> Handler:
    """A mini emulator: decode with the codec, answer with the driver."""
    codec = default_codec()

    def handle(line: bytes) -> bytes | None:
        try:
            request = codec.decode_request(line.rstrip(b"\r\n"))
        except RequestError:
            return b"701,7001\r\n"
        status, outputs = driver.handle(request.args)
        return codec.encode_reply("MM_Calib", status, outputs)

    return handle


def session_for(port: int, time_out: float = 2.0, **kwargs: Any) -> krl.KrlSession:
    assert ALIVE is not None and RECV is not None
    session = krl.MM_Init_Socket(
        "XML_Kuka_MSR", ALIVE, RECV, time_out, host=HOST, port=port, **kwargs
    )
    session.sleep = lambda s: None  # Wait_time is checked by its own tests
    return session


def client_for(port: int, timeout: float = 2.0) -> Client:
    return Client(_CONFIG, host=HOST, port=port, timeout=timeout)


P1 = CalibrationPoint(Pose(810, 10, 990, 170, 5, -175), Joints(1, -89, 91, 2, 88, -3))
P2 = CalibrationPoint(Pose(790.5, -10.25, 985, -170, -5, 175), Joints(-1, -91, 89, -2, 92, 3))
END = CalibrationPoint(NEUTRAL_POSE, NEUTRAL_JOINTS)


def reply(point: CalibrationPoint, done: int = 0) -> bytes:
    return f"701,7101,{done},{point.pose.wire()},{point.joints.wire()}\r\n".encode()


NEUTRAL_WIRE = (
    "800.000000,0.000000,1000.000000,180.000000,0.000000,180.000000,"
    "0.000000,-90.000000,90.000000,0.000000,90.000000,0.000000"
)
P1_WIRE = (
    "810.000000,10.000000,990.000000,170.000000,5.000000,-175.000000,"
    "1.000000,-89.000000,91.000000,2.000000,88.000000,-3.000000"
)
P2_WIRE = (
    "790.500000,-10.250000,985.000000,-170.000000,-5.000000,175.000000,"
    "-1.000000,-91.000000,89.000000,-2.000000,92.000000,3.000000"
)


# -- values -------------------------------------------------------------------------


def test_pose_and_joints_are_validated_frozen_values() -> None:
    pose = Pose(1, 2, 3, 4, 5, 6)
    assert pose == Pose(1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert isinstance(pose.X, float)
    assert pose.as_tuple() == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert pose.as_dict() == {"X": 1.0, "Y": 2.0, "Z": 3.0, "A": 4.0, "B": 5.0, "C": 6.0}
    assert Joints(*range(6)).as_dict()["A6"] == 5.0
    with pytest.raises(AttributeError):
        pose.X = 5.0  # type: ignore[misc]
    for bad in (math.nan, math.inf, -math.inf, True, "1", None):
        with pytest.raises(InvalidArgument) as info:
            Pose(0, 0, bad, 0, 0, 0)  # type: ignore[arg-type]
        assert info.value.parameter == "Pose.Z"
        with pytest.raises(ValueError):  # InvalidArgument is a ValueError
            Joints(0, 0, 0, 0, 0, bad)  # type: ignore[arg-type]


def test_wire_formatting_has_six_decimals_and_no_negative_zero() -> None:
    assert Pose(-0.0, -1e-9, 1.5, -2.25, 1e-7, -0.0000004).wire() == (
        "0.000000,0.000000,1.500000,-2.250000,0.000000,0.000000"
    )
    assert Joints(-0.0, 0, 0, 0, 0, 123456.1234567).wire().endswith("123456.123457")
    assert str(Pose(800, 0, 1000, 180, 0, 180)).startswith("{X 800.000, Y 0.000")
    assert math.copysign(1.0, Pose(-0.0, 0, 0, 0, 0, 0).X) == 1.0


def test_simulated_robot_adopts_the_servers_pose_and_joints() -> None:
    robot = SimulatedRobot()
    assert isinstance(robot, RobotMotion)
    assert (robot.current_pose(), robot.current_joints(), robot.current_e1()) == (
        NEUTRAL_POSE,
        NEUTRAL_JOINTS,
        0.0,
    )
    assert robot.move(P1.joints, MoveKind.PTP, P1)
    assert (robot.pose, robot.joints) == (P1.pose, P1.joints)
    assert robot.trajectory[-1].target == P1.joints
    assert robot.trajectory[-1].kind is MoveKind.PTP


def test_simulated_robot_workspace_makes_moves_fail() -> None:
    robot = SimulatedRobot(e1=12.5, workspace=Workspace(x=(795.0, 1000.0)))
    assert not robot.move(P2.pose, MoveKind.LIN, P2)  # X 790.5 is outside
    assert (robot.pose, robot.joints) == (NEUTRAL_POSE, NEUTRAL_JOINTS)
    assert robot.move(P1.pose, MoveKind.LIN, P1)
    assert [m.reached for m in robot.trajectory] == [False, True]
    assert robot.current_e1() == 12.5
    with pytest.raises(InvalidArgument):
        SimulatedRobot(e1=math.nan)
    with pytest.raises(InvalidArgument):
        SimulatedRobot(pose=(1, 2, 3, 4, 5, 6))  # type: ignore[arg-type]


# -- the loop: exact lines, targets, end pose ----------------------------------------


def test_exact_request_lines_and_end_pose(serve: Callable[[Handler], Loopback]) -> None:
    server = serve(scripted(reply(P1), reply(P2), reply(END, done=1)))
    robot = SimulatedRobot()
    session = session_for(server.port)
    assert session.MM_Calib(2, 1, 0, 0, robot=robot) == 7101
    assert session.last_error is None
    assert server.lines == [
        f"701,0,{NEUTRAL_WIRE}\r\n".encode(),  # 14 fields: state, X..C, A1..A6
        f"701,1,{P1_WIRE}\r\n".encode(),
        f"701,1,{P2_WIRE}\r\n".encode(),
    ]
    assert server.connections == 1  # one connection for the whole loop
    # The robot still moved to the end pose, then stopped without another request.
    assert [m.point for m in robot.trajectory] == [P1, P2, END]
    assert robot.pose == NEUTRAL_POSE
    result = session.last_calibration
    assert result is not None and result.ok and result.finished and result.end_reached
    assert (result.points, result.reached, result.failed) == (2, 2, 0)


@pytest.mark.parametrize(
    ("move_type", "pos_jps", "kind", "want"),
    [
        (1, 1, MoveKind.LIN, "pose"),
        (1, 2, MoveKind.LIN, "joints"),
        (2, 1, MoveKind.PTP, "pose"),
        (2, 2, MoveKind.PTP, "joints"),
    ],
)
def test_move_type_and_pos_jps_choose_the_target(
    serve: Callable[[Handler], Loopback], move_type: int, pos_jps: int, kind: MoveKind, want: str
) -> None:
    server = serve(scripted(reply(P1), reply(END, done=1)))
    robot = SimulatedRobot()
    assert session_for(server.port).MM_Calib(move_type, pos_jps, 0, 0, robot=robot) == 7101
    assert [m.kind for m in robot.trajectory] == [kind, kind]
    assert [m.target for m in robot.trajectory] == [getattr(P1, want), getattr(END, want)]
    assert all(isinstance(m.target, Pose if pos_jps == 1 else Joints) for m in robot.trajectory)


def test_ext_is_held_by_the_robot_and_sent_only_when_the_profile_lists_e1(
    serve: Callable[[Handler], Loopback],
) -> None:
    server = serve(scripted(reply(P1), reply(END, done=1)))
    robot = SimulatedRobot()
    assert session_for(server.port).MM_Calib(2, 1, 0, -12.5, robot=robot) == 7101
    assert all(line.count(b",") == 13 for line in server.lines)  # Ext is not on the wire
    assert [m.e1 for m in robot.trajectory] == [-12.5, -12.5]  # held during every move
    assert {m.point.e1 for m in robot.trajectory} == {-12.5}
    # A profile whose 701 request lists E1 sends it as the 15th field ...
    with_e1 = profile_from_mapping(
        {"commands": {"MM_Calib": {"request": [*DEFAULT_PROFILE["MM_Calib"].request, "E1"]}}}
    )
    server2 = serve(scripted(reply(P1), reply(END, done=1)))
    assert session_for(server2.port, profile=with_e1).MM_Calib(2, 1, 0, -12.5) == 7101
    assert all(line.endswith(b",-12.500000\r\n") for line in server2.lines)
    # ... and Ext None (Client.calibrate) asks the robot.
    server3 = serve(scripted(reply(END, done=1)))
    with Client(_CONFIG, host=HOST, port=server3.port, timeout=2.0, profile=with_e1) as client:
        client.calibrate(2, 1, 0, robot=SimulatedRobot(e1=250), sleep=lambda s: None)
    assert server3.lines[0].endswith(b",250.000000\r\n")


def test_state_2_when_the_robot_cannot_reach_a_point(
    serve: Callable[[Handler], Loopback],
) -> None:
    server = serve(scripted(reply(P2), reply(P1), reply(END, done=1)))
    robot = SimulatedRobot(workspace=Workspace(x=(795.0, 1000.0)))  # P2 is at X 790.5
    session = session_for(server.port)
    assert session.MM_Calib(1, 1, 0, 0, robot=robot) == 7101
    assert server.lines[1] == f"701,2,{NEUTRAL_WIRE}\r\n".encode()  # still at start
    assert server.lines[2] == f"701,1,{P1_WIRE}\r\n".encode()
    result = session.last_calibration
    assert result is not None and (result.reached, result.failed) == (1, 1)


def test_move_error_means_not_reached_other_errors_abort(
    serve: Callable[[Handler], Loopback],
) -> None:
    class Flaky(SimulatedRobot):
        def move(self, target: Pose | Joints, kind: MoveKind, point: CalibrationPoint) -> bool:
            if point == P1:
                raise MoveError("soft limit A5")
            if point == P2:
                raise RuntimeError("driver crashed")
            return super().move(target, kind, point)

    server = serve(scripted(reply(P1), reply(P2), reply(END, done=1)))
    with pytest.raises(RuntimeError, match="driver crashed"):
        session_for(server.port).MM_Calib(2, 1, 0, 0, robot=Flaky())
    assert server.lines[1].startswith(b"701,2,")
    assert len(server.lines) == 2  # aborted: nothing sent after the crash


# -- server errors, dropped connections, bounds --------------------------------------


@pytest.mark.parametrize("status", [7001, 7002, 7003, 7004])
def test_server_error_status_is_returned(serve: Callable[[Handler], Loopback], status: int) -> None:
    server = serve(scripted(reply(P1), f"701,{status}\r\n".encode()))
    robot = SimulatedRobot()
    session = session_for(server.port)
    assert session.MM_Calib(2, 1, 0, 0, robot=robot) == status
    assert isinstance(session.last_error, MsrError) and session.last_error.status == status
    assert session.last_calibration is not None and session.last_calibration.points == 1
    assert len(robot.trajectory) == 1  # the error reply's outputs are not a target
    server2 = serve(scripted(f"701,{status}\r\n".encode()))
    with client_for(server2.port) as client, pytest.raises(CalibrationFailed) as info:
        client.calibrate(2, 1, 0, 0, robot=SimulatedRobot())
    assert isinstance(info.value, MsrError) and info.value.status == status
    assert info.value.result.steps == ()


def test_7004_from_the_driver_after_too_many_failures(
    serve: Callable[[Handler], Loopback],
) -> None:
    driver = CalibrationDriver(CalibrationSettings((P1, P2, P1, P2), max_failures=1))
    server = serve(driver_handler(driver))
    robot = SimulatedRobot(workspace=Workspace(z=(0.0, 100.0)))  # nothing is reachable
    session = session_for(server.port)
    assert session.MM_Calib(2, 1, 0, 0, robot=robot) == 7004
    assert driver.failures == (0, 1) and driver.aborted and not driver.active
    assert [line[:6] for line in server.lines] == [b"701,0,", b"701,2,", b"701,2,"]


def test_dropped_connection_mid_loop_gives_minus_99(
    serve: Callable[[Handler], Loopback], caplog: pytest.LogCaptureFixture
) -> None:
    server = serve(scripted(reply(P1), reply(P2)))  # then closes instead of answering
    session = session_for(server.port)
    robot = SimulatedRobot()
    with caplog.at_level(logging.WARNING, logger="mmkuka.krl"):
        assert session.MM_Calib(2, 1, 0, 0, robot=robot) == -99
    assert isinstance(session.last_error, CommunicationError)
    assert "closed" in str(session.last_error)
    assert "-99" in caplog.text
    assert len(robot.trajectory) == 2 and len(server.lines) == 3


def test_garbled_reply_gives_minus_99(serve: Callable[[Handler], Loopback]) -> None:
    server = serve(scripted(reply(P1), b"701,7101,0,1,2,3\r\n"))
    session = session_for(server.port)
    assert session.MM_Calib(2, 1, 0, 0) == -99
    assert isinstance(session.last_error, mmkuka.ProtocolError)


@pytest.mark.slow
def test_connect_refused_gives_minus_99() -> None:
    with socket.create_server((HOST, 0)) as probe:
        port = probe.getsockname()[1]  # closed again below: nothing listens there
    session = session_for(port, time_out=0.3)
    start = time.monotonic()
    assert session.MM_Calib(2, 1, 0, 0) == -99
    assert time.monotonic() - start < 3.0
    assert isinstance(session.last_error, CommunicationError)


def test_a_server_that_never_finishes_is_bounded_by_max_points(
    serve: Callable[[Handler], Loopback],
) -> None:
    server = serve(lambda line: reply(P1))  # done 0 forever
    robot = SimulatedRobot()
    session = session_for(server.port)
    assert session.MM_Calib(2, 1, 0, 0, robot=robot, max_points=5) == -99
    assert isinstance(session.last_error, CalibrationLimitExceeded)
    assert "max_points=5" in str(session.last_error)
    assert len(robot.trajectory) == 5 and len(server.lines) == 6  # no 6th move
    session.calib_max_points = 3
    assert session.MM_Calib(2, 1, 0, 0, robot=SimulatedRobot()) == -99
    with client_for(server.port) as client, pytest.raises(CalibrationLimitExceeded) as info:
        client.calibrate(2, 1, 0, 0, robot=SimulatedRobot(), max_points=2)
    assert isinstance(info.value, CommunicationError)  # -99 class of failure
    assert info.value.result.points == 2


@pytest.mark.slow
def test_a_silent_server_is_bounded_by_time_out(serve: Callable[[Handler], Loopback]) -> None:
    answers = iter([reply(P1)])
    server = serve(lambda line: next(answers, SILENT))  # answers once, then never again
    session = session_for(server.port, time_out=0.3)
    start = time.monotonic()
    assert session.MM_Calib(2, 1, 0, 0) == -99
    elapsed = time.monotonic() - start
    assert isinstance(session.last_error, ReplyTimeout)
    assert isinstance(session.last_error, TimeoutError)
    assert 0.25 <= elapsed < 2.0
    with client_for(server.port, timeout=0.2) as client, pytest.raises(ReplyTimeout):
        client.calibrate(2, 1, 0, 0, robot=SimulatedRobot())


@pytest.mark.slow
def test_each_reply_has_its_own_time_out(serve: Callable[[Handler], Loopback]) -> None:
    # Six replies 0.1 s apart take longer than one Time_Out of 0.3 s in all: fine.
    pending = [reply(P1)] * 5 + [reply(END, done=1)]

    def slow(line: bytes) -> bytes | None:
        time.sleep(0.1)
        return pending.pop(0) if pending else None

    server = serve(slow)
    assert session_for(server.port, time_out=0.3).MM_Calib(2, 1, 0, 0) == 7101


# -- Wait_time, progress, logging ----------------------------------------------------


def test_wait_time_is_honoured_with_a_fake_sleep(serve: Callable[[Handler], Loopback]) -> None:
    server = serve(scripted(reply(P1), reply(P2), reply(END, done=1)))
    session = session_for(server.port)
    waits: list[float] = []
    session.sleep = waits.append
    assert session.MM_Calib(2, 1, 2, 0) == 7101
    assert waits == [2.0, 2.0]  # after each point, not after the end pose


@pytest.mark.slow
def test_wait_time_is_honoured_for_real(serve: Callable[[Handler], Loopback]) -> None:
    server = serve(scripted(reply(P1), reply(P2), reply(END, done=1)))
    with client_for(server.port) as client:
        start = time.monotonic()
        result = client.calibrate(1, 2, 0.1, 0, robot=SimulatedRobot())
        assert time.monotonic() - start >= 0.2
    assert result.ok and result.status == 7101


def test_progress_callback_and_info_logging(
    serve: Callable[[Handler], Loopback], caplog: pytest.LogCaptureFixture
) -> None:
    server = serve(scripted(reply(P1), reply(P2), reply(END, done=1)))
    steps: list[CalibrationStep] = []

    def progress(step: CalibrationStep) -> None:
        steps.append(step)
        if step.n == 1:
            raise ValueError("display broke")  # logged, the calibration goes on

    robot = SimulatedRobot(workspace=Workspace(x=(795.0, 1000.0)))
    with caplog.at_level(logging.INFO, logger="mmkuka.calibration"):
        assert session_for(server.port).MM_Calib(2, 1, 0, 0, robot=robot, progress=progress) == 7101
    assert [(s.n, s.point, s.kind, s.reached, s.final) for s in steps] == [
        (1, P1, MoveKind.PTP, True, False),
        (2, P2, MoveKind.PTP, False, False),
        (3, END, MoveKind.PTP, True, True),
    ]
    assert steps[0].target == P1.pose
    messages = [r.getMessage() for r in caplog.records if r.name == "mmkuka.calibration"]
    assert any("point 1: PTP" in m and "reached" in m for m in messages)
    assert any("point 2" in m and "not reached" in m for m in messages)
    assert any("finished after 2 point(s)" in m for m in messages)
    assert "display broke" in caplog.text


# -- arguments -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "parameter"),
    [
        ((0, 1, 0, 0), "Move_Type"),
        ((3, 1, 0, 0), "Move_Type"),
        ((True, 1, 0, 0), "Move_Type"),
        ((1.0, 1, 0, 0), "Move_Type"),
        ((1, 0, 0, 0), "Pos_Jps"),
        ((1, 3, 0, 0), "Pos_Jps"),
        ((1, "1", 0, 0), "Pos_Jps"),
        ((1, 1, -0.1, 0), "Wait_time"),
        ((1, 1, math.nan, 0), "Wait_time"),
        ((1, 1, 3601, 0), "Wait_time"),
        ((1, 1, 0, math.inf), "Ext"),
        ((1, 1, 0, "0"), "Ext"),
    ],
)
@pytest.mark.slow
def test_invalid_arguments_raise_before_connecting(
    serve: Callable[[Handler], Loopback], args: tuple[Any, ...], parameter: str
) -> None:
    server = serve(scripted(reply(END, done=1)))
    session = session_for(server.port)
    with pytest.raises(InvalidArgument) as info:
        session.MM_Calib(*args)
    assert info.value.parameter == parameter
    with client_for(server.port) as client, pytest.raises(InvalidArgument):
        client.calibrate(*args, robot=SimulatedRobot())
    time.sleep(0.05)
    assert server.connections == 0


def test_max_points_must_be_positive(serve: Callable[[Handler], Loopback]) -> None:
    server = serve(scripted(reply(END, done=1)))
    for bad in (0, -1, True, 2.5):
        with pytest.raises(InvalidArgument):
            session_for(server.port).MM_Calib(2, 1, 0, 0, max_points=bad)  # type: ignore[arg-type]
    assert server.connections == 0


def test_a_profile_without_the_target_fields_is_refused(
    serve: Callable[[Handler], Loopback],
) -> None:
    server = serve(scripted(reply(END, done=1)))
    profile = profile_from_mapping(
        {"commands": {"MM_Calib": {"reply": ["Done", "X", "Y", "Z", "A", "B", "C"]}}},
        source="cell.toml",
    )
    session = session_for(server.port, profile=profile)
    with pytest.raises(ConfigError, match="A1"):
        session.MM_Calib(2, 2, 0, 0)  # Pos_Jps 2 needs the joints
    assert server.connections == 0


# -- session robot, module-level routine, CLI ----------------------------------------


def test_module_level_mm_calib_uses_the_session_robot(
    serve: Callable[[Handler], Loopback],
) -> None:
    server = serve(scripted(reply(P1), reply(END, done=1)))
    robot = SimulatedRobot()
    session = session_for(server.port, robot=robot)
    assert session.robot is robot
    assert mmkuka.MM_Calib(2, 2, 0, 0) == 7101
    assert [m.point for m in robot.trajectory] == [P1, END]
    assert isinstance(session_for(server.port).robot, SimulatedRobot)  # the default


def test_client_calibrate_returns_a_result(serve: Callable[[Handler], Loopback]) -> None:
    server = serve(scripted(reply(P1), reply(P2), reply(END, done=1)))
    steps: list[CalibrationStep] = []
    with client_for(server.port) as client:
        result = client.calibrate(
            1, 1, 0, 0, robot=SimulatedRobot(), progress=steps.append, sleep=lambda s: None
        )
    assert result.status == 7101 and result.ok
    assert [s.point for s in result.steps] == [P1, P2, END] and list(result.steps) == steps


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    calibrate_cmd.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


def test_cli_runs_a_calibration(
    serve: Callable[[Handler], Loopback], capsys: pytest.CaptureFixture[str]
) -> None:
    driver = CalibrationDriver(CalibrationSettings((P1, P2)))
    server = serve(driver_handler(driver))
    argv = ["calibrate", "--host", HOST, "--port", str(server.port), "--wait", "0"]
    assert _cli([*argv, "--pos-jps", "2", "--move-type", "1"]) == 0
    out = capsys.readouterr().out
    assert "point   1: LIN to {A1 1.000" in out
    assert "end pose: LIN" in out
    assert "TOP_Status = 7101" in out
    assert driver.finished and driver.reported_poses == (P1.pose, P2.pose)


@pytest.mark.slow
def test_cli_reports_failures_once(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.create_server((HOST, 0)) as probe:
        port = probe.getsockname()[1]
    argv = ["calibrate", "--host", HOST, "--port", str(port), "--timeout", "0.3"]
    assert cli_main(argv) == 1
    captured = capsys.readouterr()
    assert "TOP_Status = -99" in captured.out
    # The reason once, from the command; not a second time as a log warning.
    assert captured.err.startswith(f"reason: MM_Calib: connect to 127.0.0.1:{port} failed after ")
    assert captured.err.endswith("[Errno 111] Connection refused (each reply within 0.3 s)\n")
    assert captured.err.count("\n") == 1
    # Refused before anything is printed or sent.
    assert cli_main([*argv, "--wait", "-1"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == (
        "mmkuka calibrate: --wait=-1.0 is invalid: must be a number of seconds, "
        "0 <= value <= 3600\n"
    )


def test_a_robot_returning_plain_tuples_is_refused_clearly(
    serve: Callable[[Handler], Loopback],
) -> None:
    class Sloppy(SimulatedRobot):
        def current_pose(self) -> Pose:
            return (800, 0, 1000, 180, 0, 180)  # type: ignore[return-value]

    server = serve(scripted(reply(END, done=1)))
    with pytest.raises(TypeError, match=r"robot\.current_pose\(\) returned"):
        session_for(server.port).MM_Calib(2, 1, 0, 0, robot=Sloppy())
    assert server.connections == 0  # checked before connecting: nothing was sent
