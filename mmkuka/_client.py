"""The Pythonic client: typed methods, typed results, exceptions.

:class:`Client` raises :class:`~mmkuka.MsrError` when the server answers with an error
status, and a :class:`~mmkuka.CommunicationError` subclass (:class:`~mmkuka.ReplyTimeout`,
:class:`~mmkuka.RemoteProtocolError`) when the exchange itself fails. The KRL-named
routines are built on it and turn those failures into status codes instead. Every
typed method goes through one call path (:meth:`Client.call`), its arguments named by
the profile's command table.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence

import attrs

from mmkuka._calibration import (
    DEFAULT_MAX_POINTS,
    CalibrationPlan,
    CalibrationResult,
    CalibrationStep,
    RobotMotion,
    drive_calibration,
    plan_calibration,
    robot_position,
)
from mmkuka._checks import check_seconds
from mmkuka._config import DEFAULT_CONFIG_NAME, EkiConfig, load_config
from mmkuka._errors import (
    CalibrationFailed,
    CommunicationError,
    InvalidArgument,
    MsrError,
    RemoteProtocolError,
)
from mmkuka._net import is_loopback
from mmkuka._trace import ClientTracer, TraceWriter, client_tracer
from mmkuka._transport import ConnectPolicy, Flags, Transport, WireObserver
from mmkuka.protocol._fields import FieldValue
from mmkuka.protocol._framing import PADDING
from mmkuka.protocol.codec import Reply, Request, WireCodec
from mmkuka.protocol.profile import WireProfile, load_profile

__all__ = [
    "Client",
    "EndMeasureResult",
    "Exchange",
    "StartMeasureResult",
    "StatusResult",
]

log = logging.getLogger("mmkuka.client")

_KEY_ARGS = 3  # an MsrError names the first IN parameters: part ID, then name/SN/feature


@attrs.frozen
class StatusResult:
    """Deprecated (removed in 0.3): what the status-only methods returned before 0.2.

    They now return None (the status of a success is always the command's success
    code, and an error status raises :class:`~mmkuka.MsrError`).

    Attributes:
        status: the command's success code.
    """

    status: int


@attrs.frozen
class StartMeasureResult:
    """Result of ``801`` (:meth:`Client.start_measure`).

    Attributes:
        continuous_mode: 1 = loop back to :meth:`Client.start_measure` after this
            round (continuous mode), 0 = single execution or the last round.
        status: the success code, 8100.
    """

    continuous_mode: int
    status: int


@attrs.frozen
class EndMeasureResult:
    """Result of ``803`` (:meth:`Client.end_measure`).

    Attributes:
        judge: 1 = OK, 0 = NG.
        failed_count: items beyond tolerance 1, 2 and 3.
        status: the success code, 8102.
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


def key_args(args: Mapping[str, object]) -> dict[str, object]:
    """The IN parameters an :class:`~mmkuka.MsrError` names: part ID, then name/SN/feature."""
    return dict(list(args.items())[:_KEY_ARGS])


def outputs_of(reply: Reply, args: Mapping[str, object]) -> Mapping[str, FieldValue]:
    if not reply.ok:
        raise MsrError(reply.routine, reply.status, key_args(args))
    return reply.outputs


def padded_customs(customs: object) -> tuple[object, ...]:
    """``customs`` of :meth:`Client.start_measure` as the eight KRL custom integers.

    Raises:
        InvalidArgument: not a sequence of at most 8 values (each is checked by the codec).
    """
    if isinstance(customs, (str, bytes)) or not isinstance(customs, Sequence) or len(customs) > 8:
        raise InvalidArgument("customs", customs, "must be a sequence of at most 8 integers")
    return (*customs, *(0,) * (8 - len(customs)))


def start_measure_result(
    profile: WireProfile, outputs: Mapping[str, FieldValue]
) -> StartMeasureResult:
    """The typed result of a successful ``801``."""
    return StartMeasureResult(
        int(outputs["MSR_Continuous_Mode"]), profile["MSR_Start_Measure"].success
    )


def end_measure_result(profile: WireProfile, outputs: Mapping[str, FieldValue]) -> EndMeasureResult:
    """The typed result of a successful ``803``."""
    counts = (
        int(outputs["Failed_Count1"]),
        int(outputs["Failed_Count2"]),
        int(outputs["Failed_Count3"]),
    )
    return EndMeasureResult(int(outputs["Judge"]), counts, profile["MSR_End_Measure"].success)


def name_the_call(exc: CommunicationError, routine: str, seconds: float) -> None:
    """Prefix a failed exchange's message with the routine and its deadline.

    The transport knows the peer; the caller wants the routine and the deadline.
    """
    exc.args = (f"{routine}: {exc} (deadline {seconds:.3g} s)", *exc.args[1:])


def name_the_calibration(exc: CommunicationError, seconds: float) -> None:
    """Prefix a failed calibration's message with ``MM_Calib`` and its reply deadline."""
    exc.args = (f"MM_Calib: {exc} (each reply within {seconds:.3g} s)", *exc.args[1:])


class ClientCore:
    """What :class:`Client` and :class:`mmkuka.aio.AsyncClient` share.

    The configuration, the wire profile and codec, the default timeout, the flags, the
    trace writer and the transport's endpoint (a :class:`~mmkuka._transport.Transport`:
    address, connection settings, flags and event subscribers). Only the I/O loop
    differs between the two clients: :meth:`_attach` hands the endpoint to it.
    See :class:`Client` for the arguments.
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
        if not is_loopback(config.ip):
            # Off this machine: say where, once (the bundled XML names a cell address).
            origin = "host=" if host is not None else config.source
            log.info("connecting to %s:%d (from %s)", config.ip, config.port, origin)
        self.flags = flags if flags is not None else Flags()
        self._last: tuple[Request, bytes | None, float, float] | None = None
        # Opened last, once everything else is valid, so a bad argument leaks no file.
        self.tracer: ClientTracer | None = None
        if trace is not None:
            self.tracer = client_tracer(trace, profile=self.profile)
        self._attach(
            Transport(
                config.ip,
                config.port,
                profile=self.codec,
                connect_timeout=config.connect_timeout_s,
                eos=config.eos,
                buffer_limit=config.buffsize_limit,
                flags=self.flags,
                alive_flag=config.alive_flag,
                recv_flag=config.recv_flag,
                persistent=persistent,
                observer=observer,
                listener=self.tracer,
                connect_policy=connect_policy,
            )
        )

    def _attach(self, endpoint: Transport) -> None:
        """Take the transport endpoint (the subclass's I/O loop drives it)."""
        raise NotImplementedError

    @property
    def endpoint(self) -> Transport:
        """The transport endpoint: address, settings, flags and event subscribers."""
        raise NotImplementedError

    def __repr__(self) -> str:
        endpoint = self.endpoint
        mode = "persistent" if endpoint.persistent else "per-command"
        return f"{type(self).__name__}({endpoint.peer}, {mode}, timeout={self.timeout}s)"

    def _seconds(self, timeout: float | None) -> float:
        """A call's own timeout, or the client's."""
        return self.timeout if timeout is None else check_seconds("timeout", timeout)

    @property
    def last_exchange(self) -> Exchange | None:
        """The last request/reply pair (see :class:`Exchange`), or None before any or
        after a refused argument."""
        last = self._last
        if last is None:
            return None
        request, raw, start, end = last
        record = raw.strip(PADDING) if raw else None
        return Exchange(request.routine, request.raw, record, end - start)

    def _begin(
        self,
        routine: str,
        args: Mapping[str, object],
        timeout: float | None,
        deadline: float | None,
    ) -> tuple[Request, float, float]:
        """Start a call: ``(request, start, deadline)``; bad arguments raise, unsent."""
        self._last = None  # never leave a stale pair behind a refused argument
        request = self.codec.request(routine, args)
        start = time.monotonic()
        if deadline is None:
            deadline = start + self._seconds(timeout)
        return request, start, deadline

    def _exchanged(self, request: Request, start: float, raw: bytes | None) -> None:
        """Keep the call's :class:`Exchange` (``raw``: the reply's bytes, None if none came)."""
        self._last = (request, raw, start, time.monotonic())

    def _exchange_failed(
        self,
        exc: CommunicationError,
        routine: str,
        request: Request,
        start: float,
        deadline: float,
    ) -> None:
        """Keep the failed call's :class:`Exchange` and name the call in the error.

        Only a record that broke the protocol counts as the reply; bytes of an
        unfinished record (a timeout, a close mid-record) are not one.
        """
        whole = isinstance(exc, RemoteProtocolError) and not exc.partial
        name_the_call(exc, routine, deadline - start)
        self._exchanged(request, start, exc.raw if whole else None)

    def _plan_calibration(
        self,
        move_type: object,
        pos_jps: object,
        wait_time: object,
        ext: object,
        timeout: float | None,
        max_points: object,
    ) -> CalibrationPlan:
        """``calibrate``'s checks, before anything is sent (each reply: ``timeout``)."""
        return plan_calibration(
            self.codec, move_type=move_type, pos_jps=pos_jps, wait_time=wait_time, ext=ext,
            timeout=self.timeout if timeout is None else timeout, max_points=max_points,
        )  # fmt: skip

    def _finish_tracer(self) -> None:
        if self.tracer is not None:
            self.tracer.finish()


class Client(ClientCore):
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

    transport: Transport

    def _attach(self, endpoint: Transport) -> None:
        self.transport = endpoint

    @property
    def endpoint(self) -> Transport:
        """The transport endpoint (for Client, the transport itself)."""
        return self.transport

    # -- generic ------------------------------------------------------------------

    def request(
        self,
        routine: str,
        args: Mapping[str, object],
        *,
        timeout: float | None = None,
        deadline: float | None = None,
    ) -> Reply:
        """Run one command and return its decoded reply, whatever its status.

        Args:
            routine: the KRL routine name, e.g. ``"MSR_Measure_Feature"``.
            args: its IN parameters by KRL name, e.g. ``{"RobotID": 1, "Index_Num": 2}``.
            timeout: seconds for this call in all; default the client's timeout.
            deadline: an absolute :func:`time.monotonic` deadline instead (a caller
                that fixed it earlier, such as a KRL routine).

        Returns:
            The decoded :class:`~mmkuka.protocol.Reply` (``.status``, ``.ok``,
            ``.outputs``).

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: connect/send/receive failed, or the deadline passed;
                the message names the routine and the deadline.
            RemoteProtocolError: the reply breaks the protocol.
        """
        request, _, deadline = self._begin(routine, args, timeout, deadline)
        return self._exchange(request, deadline)

    def _exchange(self, request: Request, deadline: float) -> Reply:
        """The one call path: run ``request`` before ``deadline``, remember the pair."""
        start = time.monotonic()
        try:
            reply = self.transport.exchange(request, deadline)
        except CommunicationError as exc:
            self._exchange_failed(exc, request.routine, request, start, deadline)
            raise
        self._last = (request, reply.raw, start, time.monotonic())
        return reply

    def call(self, routine: str, args: Mapping[str, object]) -> Mapping[str, FieldValue]:
        """Like :meth:`request`, but raise :class:`~mmkuka.MsrError` on an error status.

        Args:
            routine: the KRL routine name.
            args: its IN parameters by KRL name.

        Returns:
            The reply's outputs by name.

        Raises:
            MsrError: the server answered an error status (``.status``); the message
                names the routine and its key arguments.
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed (see :meth:`request`).
        """
        return outputs_of(self.request(routine, args), args)

    def _call(self, routine: str, *values: object) -> Mapping[str, FieldValue]:
        """:meth:`call` with the IN parameters in the routine's order (the command table)."""
        self._last = None
        request = self.codec.request_for(routine, values)
        reply = self._exchange(request, time.monotonic() + self.timeout)
        return outputs_of(reply, request.args)

    # -- the six measurement commands ---------------------------------------------

    def switch_project(self, robot_id: int, job: int) -> None:
        """``800``: make project ``job`` the active Mech-Metrics project.

        Args:
            robot_id: the part ID, 1..99.
            job: the project (Job ID), >= 1.

        Raises:
            MsrError: an error status (8003: no such project).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        self._call("MSR_SW_PROJ", robot_id, job)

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
            ``continuous_mode`` and ``status`` (8100).

        Raises:
            MsrError: an error status (8003, 8004, ...).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        padded = padded_customs(customs)
        outputs = self._call("MSR_Start_Measure", robot_id, piece_name, piece_sn, qc_mode, *padded)
        return start_measure_result(self.profile, outputs)

    def measure_feature(self, robot_id: int, index_num: int) -> None:
        """``802``: measure feature ``index_num`` of the open task.

        Args:
            robot_id: the part ID, 1..99.
            index_num: the feature, 1..999.

        Raises:
            MsrError: an error status (8005 no open task, 8006, 8007 Mech-MSR).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        self._call("MSR_Measure_Feature", robot_id, index_num)

    def end_measure(self, robot_id: int) -> EndMeasureResult:
        """``803``: close the open task and return the judgement.

        Args:
            robot_id: the part ID, 1..99.

        Returns:
            ``judge``, ``failed_count`` (tolerances 1..3) and ``status`` (8102).

        Raises:
            MsrError: an error status (8005: no open task).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        return end_measure_result(self.profile, self._call("MSR_End_Measure", robot_id))

    def set_piece_info(self, robot_id: int, piece_sn: str) -> None:
        """``804``: set the serial number of the open task (e.g. a scanned barcode).

        Args:
            robot_id: the part ID, 1..99.
            piece_sn: 1..30 ASCII letters or digits.

        Raises:
            MsrError: an error status (8005: no open task).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        self._call("MSR_Set_Piece_Info", robot_id, piece_sn)

    def view_piece_data(self, robot_id: int, piece_sn: str) -> None:
        """``805``: show a finished part's data in Mech-Metrics' main view.

        Args:
            robot_id: the part ID, 1..99.
            piece_sn: the part's serial number, 1..30 ASCII letters or digits.

        Raises:
            MsrError: an error status (8004: no finished part with this SN).
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CommunicationError: the exchange failed.
        """
        self._call("MSR_View_Piece_Data", robot_id, piece_sn)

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
        deadline: float | None = None,
    ) -> CalibrationResult:
        """``701``: run the hand-eye calibration point loop on one connection.

        The loop holds the client's one lock, like every other exchange: a call from
        another thread waits for it (no longer than its own deadline). The connection
        is the persistent one in persistent mode, else the loop's own, closed at the
        end; after any failure it is closed.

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
            timeout: seconds for each reply; default the client's timeout. Waiting
                for the lock and connecting must finish within it too.
            sleep: the wait used for ``wait_time`` (tests inject a fake).
            deadline: an absolute :func:`time.monotonic` deadline for waiting for the
                lock and connecting, fixed earlier by the caller (``MM_Calib``).

        Returns:
            The finished result (status 7101).

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
            CalibrationFailed: the server answered an error status (an
                an :class:`~mmkuka.MsrError`; ``.result`` holds the steps done).
            CalibrationLimitExceeded: the server never finished (a RemoteProtocolError).
            TypeError: the robot returns other types than Pose/Joints (checked
                before connecting).
            CommunicationError: connect/send/receive failed or a reply was late.
        """
        plan = self._plan_calibration(move_type, pos_jps, wait_time, ext, timeout, max_points)
        robot_position(robot)  # a robot class returning the wrong types fails here, unsent
        try:
            with self.transport.link(deadline or time.monotonic() + plan.timeout_s) as link:
                result = drive_calibration(
                    link, self.codec, robot, plan, progress=progress, sleep=sleep
                )
        except CommunicationError as exc:
            name_the_calibration(exc, plan.timeout_s)
            raise
        if not result.ok:
            raise CalibrationFailed(result)
        return result

    # -- lifetime -----------------------------------------------------------------

    def close(self) -> None:
        """Close a persistent connection and a trace file it opened; idempotent."""
        try:
            self.transport.close()
        finally:
            self._finish_tracer()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
