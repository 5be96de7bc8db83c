"""The Pythonic client: typed methods, typed results, exceptions.

:class:`Client` raises :class:`~mmkuka._errors.MsrError` when the server answers with an
error status, and a :class:`~mmkuka._errors.CommunicationError` subclass
(:class:`~mmkuka._errors.ReplyTimeout`, :class:`~mmkuka._errors.ProtocolError`) when the
exchange itself fails. The KRL-named functions in :mod:`mmkuka._krl` are built on it and
turn those failures into status codes instead.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence

import attrs

from mmkuka._calibration import (
    DEFAULT_MAX_POINTS,
    CalibrationFailed,
    CalibrationResult,
    CalibrationStep,
    RobotMotion,
    check_calibration_args,
    check_calibration_profile,
    robot_position,
    run_calibration,
)
from mmkuka._config import DEFAULT_CONFIG_NAME, EkiConfig, load_config
from mmkuka._errors import InvalidArgument, MsrError, ProtocolError
from mmkuka._trace import ClientTracer, TraceWriter, client_tracer, tee_observer
from mmkuka._transport import ConnectPolicy, Flags, Transport, WireObserver
from mmkuka.protocol._fields import FieldValue
from mmkuka.protocol.codec import Reply, WireCodec
from mmkuka.protocol.profile import WireProfile, load_profile

__all__ = [
    "MAX_SECONDS",
    "Client",
    "EndMeasureResult",
    "Exchange",
    "StartMeasureResult",
    "StatusResult",
    "check_seconds",
]

log = logging.getLogger("mmkuka.client")

_CUSTOMS = tuple(f"Custom_int{i}" for i in range(1, 9))


@attrs.frozen
class StatusResult:
    """Result of a command whose only output is its status.

    Attributes:
        status: the command's success code (an error status raises instead).
    """

    status: int


@attrs.frozen
class StartMeasureResult:
    """Result of ``801``.

    Attributes:
        continuous_mode: 1 = loop back to :meth:`Client.start_measure` after this
            round (continuous mode), 0 = single execution or the last round.
        status: the success code, 8100.
    """

    continuous_mode: int
    status: int


@attrs.frozen
class EndMeasureResult:
    """Result of ``803``.

    Attributes:
        judge: 1 = OK, 0 = NG.
        failed_count: items beyond tolerance 1, 2 and 3.
        status: the status code.
    """

    judge: int
    failed_count: tuple[int, int, int]
    status: int

    @property
    def ok(self) -> bool:
        """True when the part was judged OK."""
        return self.judge == 1


@attrs.frozen
class Exchange:
    """The last request/reply pair of a client, for display and diagnostics.

    Attributes:
        routine: the KRL routine of the request.
        request: the request line as encoded, with its terminator. It is recorded
            even when it was never sent (the connect failed).
        reply: the reply record as read, without its end-of-record, or None when no
            complete record arrived.
        elapsed_s: seconds the exchange took, connect included.
    """

    routine: str
    request: bytes
    reply: bytes | None
    elapsed_s: float


MAX_SECONDS = 3600.0
"""The longest deadline a call may be given (an hour: anything longer is a mistake)."""


def check_seconds(name: str, value: object) -> float:
    """Check a deadline in seconds: a number with 0 < value <= :data:`MAX_SECONDS`.

    Args:
        name: the parameter's name, for the message (``"Time_Out"``, ``"timeout"``).
        value: what was given.

    Returns:
        The value as a float.

    Raises:
        InvalidArgument: not a number (booleans included) or out of range.
    """
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not 0 < value <= MAX_SECONDS
    ):
        raise InvalidArgument(name, value, "must be a number of seconds, 0 < value <= 3600")
    return float(value)


class Client:
    """A connection manager for one Mech-Metrics server.

    Args:
        config: an :class:`~mmkuka._config.EkiConfig`, or the XML name/path to load.
        host, port: override the server of the XML (tests, benches, the emulator).
        timeout: seconds each call may take in all (connect, send, reply); default
            the XML's ``TIMEOUT Receive``.
        persistent: keep one connection for all calls instead of one per call.
        profile: a :class:`~mmkuka.protocol.profile.WireProfile` or TOML path.
        config_dir: where to look first for a bare XML name.
        flags: a :class:`~mmkuka._transport.Flags` to mirror alive/receive flags into.
        observer: a wire observer (see :mod:`mmkuka._transport`), e.g. a trace writer.
        connect_policy: connect retry waits.
        trace: record every request and reply to this JSON Lines file (appended; the
            :mod:`mmkuka._trace` format, source ``client``), or a
            :class:`~mmkuka._trace.TraceWriter`. A path is opened here and closed by
            :meth:`close`; a writer passed in is left for its owner to close.

    Thread-safe: calls from several threads are serialised. For several robots in
    parallel, use one client per robot.
    """

    def __init__(
        self,
        config: EkiConfig | str | os.PathLike[str] = DEFAULT_CONFIG_NAME,
        *,
        host: str | None = None,
        port: int | None = None,
        timeout: float | None = None,
        persistent: bool = False,
        profile: WireProfile | str | os.PathLike[str] | None = None,
        config_dir: str | os.PathLike[str] | None = None,
        flags: Flags | None = None,
        observer: WireObserver | None = None,
        connect_policy: ConnectPolicy | None = None,
        trace: str | os.PathLike[str] | TraceWriter | None = None,
    ) -> None:
        if not isinstance(config, EkiConfig):
            config = load_config(config, config_dir=config_dir)
        if host is not None or port is not None:
            config = config.with_server(host, port)
        self.config = config
        self.profile = load_profile(profile)
        self.codec = WireCodec(self.profile)
        self.timeout = check_seconds(
            "timeout", config.receive_timeout_s if timeout is None else timeout
        )
        self.flags = flags if flags is not None else Flags()
        self.last_exchange: Exchange | None = None
        # Opened last, once everything else is valid, so a bad argument leaks no file.
        self.tracer: ClientTracer | None = None
        if trace is not None:
            self.tracer = client_tracer(
                trace, profile=self.profile, eos=config.eos, limit=config.buffsize_limit
            )
            observer = tee_observer(observer, self.tracer)
        self.transport = Transport(
            config.ip,
            config.port,
            connect_timeout=config.connect_timeout_s,
            eos=config.eos,
            buffer_limit=config.buffsize_limit,
            flags=self.flags,
            alive_flag=config.alive_flag,
            recv_flag=config.recv_flag,
            persistent=persistent,
            observer=observer,
            connect_policy=connect_policy,
        )

    def __repr__(self) -> str:
        mode = "persistent" if self.transport.persistent else "per-command"
        return f"Client({self.transport.peer}, {mode}, timeout={self.timeout}s)"

    # -- generic ------------------------------------------------------------------

    def request(
        self, routine: str, args: Mapping[str, object], *, timeout: float | None = None
    ) -> Reply:
        """Run one command and return its decoded reply, whatever its status.

        Args:
            routine: the KRL routine name, e.g. ``"MSR_Measure_Feature"``.
            args: its IN parameters by KRL name, e.g. ``{"RobotID": 1, "Index_Num": 2}``.
            timeout: seconds for this call in all; default the client's timeout.

        Returns:
            The decoded :class:`~mmkuka.protocol.codec.Reply` (``.status``, ``.ok``,
            ``.outputs``).

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: connect/send/receive failed, or the deadline passed.
            ProtocolError: the reply breaks the protocol.
        """
        self.last_exchange = None  # never leave a stale pair behind a refused argument
        data = self.codec.encode_request(routine, args)
        seconds = self.timeout if timeout is None else check_seconds("timeout", timeout)
        start = time.monotonic()
        record: bytes | None = None
        try:
            record = self.transport.exchange(data, start + seconds)
            try:
                return self.codec.decode_reply(record, routine)
            except ProtocolError:
                # A reply that breaks the protocol (a wrong echo may be a stale answer):
                # a persistent connection can no longer be trusted; the next call
                # starts on a fresh one, like after a transport failure.
                self.transport.close()
                raise
        finally:
            self.last_exchange = Exchange(routine, data, record, time.monotonic() - start)

    def call(self, routine: str, args: Mapping[str, object]) -> Mapping[str, FieldValue]:
        """Like :meth:`request`, but raise :class:`MsrError` on an error status.

        Args:
            routine: the KRL routine name.
            args: its IN parameters by KRL name.

        Returns:
            The reply's outputs by name.

        Raises:
            MsrError: the server answered an error status (``.status``).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed (see :meth:`request`).
        """
        reply = self.request(routine, args)
        if not reply.ok:
            raise MsrError(routine, reply.status)
        return reply.outputs

    # -- the six measurement commands ---------------------------------------------

    def switch_project(self, robot_id: int, job: int) -> StatusResult:
        """``800``: make project ``job`` the active Mech-Metrics project.

        Args:
            robot_id: the part ID, 1..99.
            job: the project (Job ID), >= 1.

        Returns:
            The result; its status is 8105.

        Raises:
            MsrError: an error status (8003: no such project).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        self.call("MSR_SW_PROJ", {"Robot_Id": robot_id, "Job": job})
        return StatusResult(self.profile["MSR_SW_PROJ"].success)

    def start_measure(
        self,
        robot_id: int,
        piece_name: str,
        piece_sn: str = "",
        qc_mode: int = 0,
        customs: Sequence[int] = (),
    ) -> StartMeasureResult:
        """``801``: open a measurement task for part ``robot_id``.

        Args:
            robot_id: the part ID, 1..99.
            piece_name: 1..20 ASCII letters or digits.
            piece_sn: serial number, 0..30 letters/digits; empty to give it later.
            qc_mode: 1 full inspection, 2 partial, other keeps the setting.
            customs: up to eight custom integers (missing ones are 0).

        Returns:
            The continuous mode and the status (8100).

        Raises:
            MsrError: an error status (8003, 8004, ...).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        if isinstance(customs, (str, bytes)) or not isinstance(customs, Sequence):
            raise InvalidArgument("customs", customs, "must be a sequence of at most 8 integers")
        if len(customs) > 8:
            raise InvalidArgument("customs", customs, "must be a sequence of at most 8 integers")
        args: dict[str, object] = {
            "RobotID": robot_id,
            "Piece_Name": piece_name,
            "Piece_SN": piece_sn,
            "Qc_Mode": qc_mode,
        }
        args.update(zip(_CUSTOMS, (*customs, *(0,) * (8 - len(customs))), strict=True))
        outputs = self.call("MSR_Start_Measure", args)
        return StartMeasureResult(
            int(outputs["MSR_Continuous_Mode"]), self.profile["MSR_Start_Measure"].success
        )

    def measure_feature(self, robot_id: int, index_num: int) -> StatusResult:
        """``802``: measure feature ``index_num`` of the open task.

        Args:
            robot_id: the part ID, 1..99.
            index_num: the feature, 1..999.

        Returns:
            The result; its status is 8101.

        Raises:
            MsrError: an error status (8005 no open task, 8006, 8007 Mech-MSR).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        self.call("MSR_Measure_Feature", {"RobotID": robot_id, "Index_Num": index_num})
        return StatusResult(self.profile["MSR_Measure_Feature"].success)

    def end_measure(self, robot_id: int) -> EndMeasureResult:
        """``803``: close the open task and return the judgement.

        Args:
            robot_id: the part ID, 1..99.

        Returns:
            Judge, Failed_Count[1..3] and the status (8102).

        Raises:
            MsrError: an error status (8005: no open task).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        outputs = self.call("MSR_End_Measure", {"Robot_ID": robot_id})
        counts = (
            int(outputs["Failed_Count1"]),
            int(outputs["Failed_Count2"]),
            int(outputs["Failed_Count3"]),
        )
        return EndMeasureResult(
            int(outputs["Judge"]), counts, self.profile["MSR_End_Measure"].success
        )

    def set_piece_info(self, robot_id: int, piece_sn: str) -> StatusResult:
        """``804``: set the serial number of the open task (e.g. a scanned barcode).

        Args:
            robot_id: the part ID, 1..99.
            piece_sn: 1..30 ASCII letters or digits.

        Returns:
            The result; its status is 8103.

        Raises:
            MsrError: an error status (8005: no open task).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        self.call("MSR_Set_Piece_Info", {"Robot_Id": robot_id, "Piece_Sn": piece_sn})
        return StatusResult(self.profile["MSR_Set_Piece_Info"].success)

    def view_piece_data(self, robot_id: int, piece_sn: str) -> StatusResult:
        """``805``: show a finished part's data in Mech-Metrics' main view.

        Args:
            robot_id: the part ID, 1..99.
            piece_sn: the part's serial number, 1..30 ASCII letters or digits.

        Returns:
            The result; its status is 8104.

        Raises:
            MsrError: an error status (8004: no finished part with this SN).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        self.call("MSR_View_Piece_Data", {"Robot_Id": robot_id, "Piece_Sn": piece_sn})
        return StatusResult(self.profile["MSR_View_Piece_Data"].success)

    # -- calibration (701) ---------------------------------------------------------

    def calibrate(
        self,
        move_type: int,
        pos_jps: int,
        wait_time: float,
        ext: float | None = None,
        *,
        robot: RobotMotion,
        progress: Callable[[CalibrationStep], None] | None = None,
        max_points: int = DEFAULT_MAX_POINTS,
        timeout: float | None = None,
        sleep: Callable[[float], None] | None = None,
    ) -> CalibrationResult:
        """``701``: run the hand-eye calibration point loop on one connection.

        See :func:`mmkuka._calibration.run_calibration` for the loop. The connection is
        this call's own (also in persistent mode) and is closed on every path; it does
        not block other calls made on this client from other threads meanwhile.

        Args:
            move_type: 1 = LIN, 2 = PTP.
            pos_jps: 1 = drive to the returned flange pose, 2 = to the joints.
            wait_time: seconds to settle after each move (0 allowed).
            ext: the E1 value sent in every request; None asks ``robot.current_e1()``.
            robot: the :class:`~mmkuka._calibration.RobotMotion` to drive.
            progress: called after every move with a
                :class:`~mmkuka._calibration.CalibrationStep`.
            max_points: most points to drive to; more raises
                :class:`~mmkuka._calibration.CalibrationLimitExceeded`.
            timeout: seconds for the connect and for each reply; default the
                client's timeout.
            sleep: the wait used for ``wait_time`` (tests inject a fake).

        Returns:
            The finished result (status 7101).

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CalibrationFailed: the server answered an error status (an
                :class:`MsrError`; ``.result`` holds the steps done).
            CalibrationLimitExceeded: the server never finished (a ProtocolError).
            TypeError: the robot returns other types than Pose/Joints (checked
                before connecting).
            CommunicationError: connect/send/receive failed or a reply was late.
        """
        _, target, *_ = check_calibration_args(move_type, pos_jps, wait_time, ext, max_points)
        check_calibration_profile(self.codec, target)  # before connecting
        robot_position(robot)  # a robot class returning the wrong types fails here, unsent
        seconds = self.timeout if timeout is None else check_seconds("timeout", timeout)
        with self.transport.open_channel(time.monotonic() + seconds) as channel:
            result = run_calibration(
                channel, self.codec, robot, move_type=move_type, pos_jps=pos_jps,
                wait_time=wait_time, ext=ext, timeout=seconds, max_points=max_points,
                progress=progress, sleep=sleep,
            )  # fmt: skip
        if not result.ok:
            raise CalibrationFailed(result)
        return result

    # -- lifetime -----------------------------------------------------------------

    def close(self) -> None:
        """Close a persistent connection and a trace file it opened; idempotent."""
        try:
            self.transport.close()
        finally:
            if self.tracer is not None:
                self.tracer.finish()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
