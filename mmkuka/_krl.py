"""The KRL-named routines, as a KUKA program calls them.

Each function has the routine's name and IN parameters in the same order, and returns
its OUT parameters. Like the robot routines they never raise for communication
trouble: any connect/send/receive failure, timeout, early close, oversize or malformed
reply gives status ``-99`` with outputs 0, the reason kept in
:attr:`KrlSession.last_error` and logged on ``mmkuka.krl``. A server error code comes
back as the status, outputs 0. Invalid arguments raise
:class:`~mmkuka._errors.InvalidArgument` before any connection is opened.

``MM_Init_Socket`` makes a :class:`KrlSession` and installs it as the default used by
the module-level functions. For several robots side by side, keep one session each
(one per thread) and call its methods, which have the same names.
"""

from __future__ import annotations

import functools
import inspect
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, Concatenate, NamedTuple, ParamSpec, TypeVar, overload

from mmkuka._calibration import (
    DEFAULT_MAX_POINTS,
    CalibrationResult,
    CalibrationStep,
    RobotMotion,
    SimulatedRobot,
    check_calibration_args,
)
from mmkuka._checks import check_int, check_seconds
from mmkuka._client import Client, ClientCore, key_args
from mmkuka._config import EkiConfig, load_config
from mmkuka._errors import (
    CalibrationFailed,
    CommunicationError,
    ConfigError,
    MsrError,
    NotInitializedError,
)
from mmkuka._status import Status
from mmkuka._trace import TraceWriter
from mmkuka._transport import Flags, WireObserver
from mmkuka.protocol._fields import FieldValue
from mmkuka.protocol.codec import Reply
from mmkuka.protocol.profile import WireProfile

__all__ = [
    "MSR_SW_PROJ",
    "EndMeasureOut",
    "FailedCount",
    "KrlSession",
    "MM_Calib",
    "MM_Init_Socket",
    "MSR_End_Measure",
    "MSR_Measure_Feature",
    "MSR_Set_Piece_Info",
    "MSR_Start_Measure",
    "MSR_View_Piece_Data",
    "StartMeasureOut",
    "current_session",
]

log = logging.getLogger("mmkuka.krl")

COMMUNICATION_ERROR = int(Status.COMMUNICATION_ERROR)


class FailedCount(Sequence[int]):
    """KRL's ``Failed_Count[1..3]``: indexed from 1 like the robot array.

    ``Failed_Count[1]`` is the number of items beyond tolerance 1; ``[0]`` raises
    :class:`IndexError` (KRL has no element 0). Otherwise a full read-only sequence of
    the three counts in order: ``len``, iteration, ``reversed``, ``in``, ``count``,
    ``index`` (which answers a KRL index, 1..3) and equality with tuples and lists.
    """

    __slots__ = ("_counts",)

    def __init__(self, counts: Sequence[int] = (0, 0, 0)) -> None:
        if len(counts) != 3:
            raise ValueError(f"Failed_Count holds exactly 3 counts, got {len(counts)}")
        self._counts = tuple(int(c) for c in counts)

    @overload
    def __getitem__(self, index: int) -> int: ...
    @overload
    def __getitem__(self, index: slice) -> Sequence[int]: ...
    def __getitem__(self, index: int | slice) -> int | Sequence[int]:
        if isinstance(index, slice):
            raise TypeError("Failed_Count is a KRL array: index it with 1, 2 or 3")
        if isinstance(index, bool) or not isinstance(index, int) or not 1 <= index <= 3:
            raise IndexError(f"Failed_Count[{index!r}] does not exist: KRL indexes it 1..3")
        return self._counts[index - 1]

    def __len__(self) -> int:
        return 3

    def __iter__(self) -> Iterator[int]:
        return iter(self._counts)

    def __reversed__(self) -> Iterator[int]:
        return reversed(self._counts)

    def __contains__(self, value: object) -> bool:
        return value in self._counts

    def index(self, value: object, start: int = 1, stop: int = 4) -> int:
        """The KRL index (1..3) of the first count equal to ``value``.

        Raises:
            ValueError: no count between ``start`` and ``stop`` (KRL indexes) equals it.
        """
        for krl_index in range(max(start, 1), min(stop, 4)):
            if self._counts[krl_index - 1] == value:
                return krl_index
        raise ValueError(f"{value!r} is not in {self!r}")

    def count(self, value: object) -> int:
        """How many of the three counts equal ``value``."""
        return self._counts.count(value)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, FailedCount):
            return self._counts == other._counts
        if isinstance(other, (tuple, list)):
            return self._counts == tuple(other)
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self._counts)

    def __repr__(self) -> str:
        return f"FailedCount({list(self._counts)})"


class StartMeasureOut(NamedTuple):
    """OUT parameters of ``MSR_Start_Measure``.

    Attributes:
        MSR_Continuous_Mode: 1 = loop back to ``MSR_Start_Measure`` after this round
            (continuous mode), 0 = single execution or the last round; 0 on failure.
        MSR_Status: 8100 on success, the server's error code, or -99.
    """

    MSR_Continuous_Mode: int
    MSR_Status: int


class EndMeasureOut(NamedTuple):
    """OUT parameters of ``MSR_End_Measure``.

    Attributes:
        Judge: 1 = OK, 0 = NG; 0 on failure.
        Failed_Count: items beyond tolerance 1, 2 and 3, indexed 1..3 like the KRL
            array (all 0 on failure).
        MSR_Status: 8102 on success, the server's error code, or -99.
    """

    Judge: int
    Failed_Count: FailedCount
    MSR_Status: int


class SessionCore:
    """What :class:`KrlSession` and :class:`mmkuka.aio.AsyncKrlSession` share.

    The configuration of one robot (client, flags, ``Time_Out``) and the one funnel
    from an exchange's outcome to a KRL status: a reply's status with its outputs, or
    -99 for a communication failure with the reason kept in :attr:`last_error`. Where
    an outcome is kept (per thread, per asyncio task) is the subclass's :meth:`_slot`.
    """

    client: ClientCore

    def __init__(
        self, client: ClientCore, *, alive_flag: int, recv_flag: int, time_out: float
    ) -> None:
        self.client = client
        self.calib_max_points = DEFAULT_MAX_POINTS
        self.flags = client.flags
        self.alive_flag = alive_flag
        self.recv_flag = recv_flag
        self.time_out = time_out

    def _slot(self) -> Any:
        """The object holding the caller's outcome (``error``, ``calibration``)."""
        raise NotImplementedError

    @property
    def last_error(self) -> Exception | None:
        """Why the caller's last routine did not succeed, or None."""
        error: Exception | None = getattr(self._slot(), "error", None)
        return error

    @last_error.setter
    def last_error(self, error: Exception | None) -> None:
        self._slot().error = error

    @property
    def last_calibration(self) -> CalibrationResult | None:
        """The caller's last ``MM_Calib`` result, or None."""
        result: CalibrationResult | None = getattr(self._slot(), "calibration", None)
        return result

    @last_calibration.setter
    def last_calibration(self, result: CalibrationResult | None) -> None:
        self._slot().calibration = result

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.client!r}, Time_Out={self.time_out}s)"

    def _outcome(
        self, routine: str, args: Mapping[str, object], reply: Reply
    ) -> tuple[int, Mapping[str, FieldValue]]:
        """A reply as the KRL routine gives it: its status and outputs (0 on an error)."""
        if reply.ok:
            self._slot().error = None  # (the last_error setter, one call shorter)
        else:
            self.last_error = MsrError(routine, reply.status, key_args(args))
            log.info("%s: server answered %s", routine, self.last_error)
        return reply.status, reply.outputs

    def _failed(
        self, routine: str, exc: CommunicationError
    ) -> tuple[int, Mapping[str, FieldValue]]:
        """A failed exchange as the KRL routine gives it: -99 and every output 0."""
        return self._communication_failed(routine, exc), self.client.codec.zero_outputs(routine)

    def _communication_failed(self, routine: str, exc: CommunicationError) -> int:
        """The one place where a failed exchange becomes -99 (kept and logged)."""
        self.last_error = exc
        log.warning("%s: communication error, status -99: %s", routine, exc)
        return COMMUNICATION_ERROR

    def _calibration_limit(
        self, Move_Type: int, Pos_Jps: int, Wait_time: float, Ext: float, max_points: int | None
    ) -> int:
        """``MM_Calib``'s checks before anything is sent; returns the point limit."""
        limit = self.calib_max_points if max_points is None else max_points
        check_calibration_args(Move_Type, Pos_Jps, Wait_time, Ext, limit)
        self.last_calibration = None
        return limit

    def _calibration_failed(self, exc: CalibrationFailed) -> int:
        """``MM_Calib`` ended by a server error status: that status is TOP_Status."""
        self.last_error, self.last_calibration = exc, exc.result
        log.info("MM_Calib: server answered %s", exc)
        return exc.status

    def _calibrated(self, result: CalibrationResult) -> int:
        """``MM_Calib`` finished: TOP_Status 7101."""
        self.last_error, self.last_calibration = None, result
        return result.status


def start_measure_out(status: int, out: Mapping[str, FieldValue]) -> StartMeasureOut:
    """``MSR_Start_Measure``'s OUT values from a status and the outputs."""
    return StartMeasureOut(int(out["MSR_Continuous_Mode"]), status)


def end_measure_out(status: int, out: Mapping[str, FieldValue]) -> EndMeasureOut:
    """``MSR_End_Measure``'s OUT values from a status and the outputs."""
    counts = FailedCount([int(out[f"Failed_Count{i}"]) for i in (1, 2, 3)])
    return EndMeasureOut(int(out["Judge"]), counts, status)


class KrlSession(SessionCore):
    """What ``MM_Init_Socket`` sets up: one robot's configuration and flags.

    Attributes:
        client: the :class:`~mmkuka._client.Client` doing the exchanges.
        flags: KUKA ``$FLAG[]``; ``flags[Alive_Flag]`` is True while a connection is
            open, ``flags[Recv_Flag]`` while a complete record is held unread.
        last_error: why the calling thread's last routine did not succeed (a
            :class:`~mmkuka._errors.CommunicationError` for -99, an
            :class:`~mmkuka._errors.MsrError` for a server error code), or None.
            Kept per thread, so a thread sharing the session reads its own.
        time_out: the reply deadline in seconds (``Time_Out``).
        robot: the :class:`~mmkuka._calibration.RobotMotion` ``MM_Calib`` drives
            (default a :class:`~mmkuka._calibration.SimulatedRobot` at a neutral pose).
        last_calibration: the :class:`~mmkuka._calibration.CalibrationResult` of the
            calling thread's last ``MM_Calib`` that got a result (None after -99).
        calib_max_points: most points one ``MM_Calib`` drives to (more gives -99).
        sleep: the wait ``MM_Calib`` uses for ``Wait_time`` (tests inject a fake).

    A session serialises its routines (a robot program is sequential) with its
    client's one lock: threads sharing one wait for each other, and each routine ends
    within its own ``Time_Out`` from the moment it is called, waiting included. Use one
    session per robot for parallelism.
    """

    client: Client

    def __init__(
        self,
        client: Client,
        *,
        alive_flag: int,
        recv_flag: int,
        time_out: float,
        robot: RobotMotion | None = None,
    ) -> None:
        super().__init__(client, alive_flag=alive_flag, recv_flag=recv_flag, time_out=time_out)
        self.robot: RobotMotion = robot if robot is not None else SimulatedRobot()
        self._outcome_of_thread = threading.local()
        self.sleep: Callable[[float], None] = time.sleep

    def _slot(self) -> threading.local:
        return self._outcome_of_thread

    def _run(self, routine: str, *values: object) -> tuple[int, Mapping[str, FieldValue]]:
        """Run one command; failures become status codes, as the KRL routine does.

        The deadline is fixed here, when the routine is called; the IN parameters are
        named by the command table.
        """
        deadline = time.monotonic() + self.time_out
        client = self.client
        client._last = None  # (as Client's own calls: none stale after a refusal)
        request = client.codec.request_for(routine, values)  # refuses bad arguments, unsent
        try:
            reply = client._exchange(request, deadline)
        except CommunicationError as exc:
            return self._failed(routine, exc)
        if reply.ok:  # _outcome()'s usual case, two calls shorter
            self._outcome_of_thread.error = None
            return reply.status, reply.outputs
        return self._outcome(routine, request.args, reply)

    def MSR_SW_PROJ(self, Robot_Id: int, Job: int) -> int:
        """Switch the active Mech-Metrics project to ``Job`` (800).

        Args:
            Robot_Id: the part ID, 1..99.
            Job: the project (Job ID), >= 1.

        Returns:
            MSR_Status: 8105 on success, the server's error code (8003: no such
            project), or -99 (the reason in :attr:`last_error`).

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
        """
        return self._run("MSR_SW_PROJ", Robot_Id, Job)[0]

    def MSR_Start_Measure(
        self,
        RobotID: int,
        Piece_Name: str,
        Piece_SN: str,
        Qc_Mode: int = 0,
        Custom_int1: int = 0,
        Custom_int2: int = 0,
        Custom_int3: int = 0,
        Custom_int4: int = 0,
        Custom_int5: int = 0,
        Custom_int6: int = 0,
        Custom_int7: int = 0,
        Custom_int8: int = 0,
    ) -> StartMeasureOut:
        """Open a measurement task for part ``RobotID`` (801).

        Args:
            RobotID: the part ID, 1..99.
            Piece_Name: 1..20 ASCII letters or digits.
            Piece_SN: 0..30 ASCII letters or digits; empty to give it later with
                :meth:`MSR_Set_Piece_Info`.
            Qc_Mode: 1 = full inspection, 2 = partial, other = keep the setting.
            Custom_int1: the first of eight custom integers (KRL INT range), all
                always sent; ``Custom_int2`` .. ``Custom_int8`` likewise.

        Returns:
            ``(MSR_Continuous_Mode, MSR_Status)``: MSR_Status 8100 on success, the
            server's error code, or -99; see :class:`StartMeasureOut`.

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
        """
        return start_measure_out(*self._run(
            "MSR_Start_Measure", RobotID, Piece_Name, Piece_SN, Qc_Mode, Custom_int1,
            Custom_int2, Custom_int3, Custom_int4, Custom_int5, Custom_int6, Custom_int7,
            Custom_int8,
        ))  # fmt: skip

    def MSR_Measure_Feature(self, RobotID: int, Index_Num: int) -> int:
        """Measure feature ``Index_Num`` of the open task (802).

        Args:
            RobotID: the part ID, 1..99.
            Index_Num: the feature, 1..999.

        Returns:
            MSR_Status: 8101 on success, the server's error code (8005: no open task,
            8006/8007: Mech-MSR), or -99.

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
        """
        return self._run("MSR_Measure_Feature", RobotID, Index_Num)[0]

    def MSR_End_Measure(self, Robot_ID: int) -> EndMeasureOut:
        """Close the open task and get its judgement (803).

        Args:
            Robot_ID: the part ID, 1..99.

        Returns:
            ``(Judge, Failed_Count, MSR_Status)``: MSR_Status 8102 on success, the
            server's error code, or -99; see :class:`EndMeasureOut`.

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
        """
        return end_measure_out(*self._run("MSR_End_Measure", Robot_ID))

    def MSR_Set_Piece_Info(self, Robot_Id: int, Piece_Sn: str) -> int:
        """Set the serial number of the open task, e.g. a scanned barcode (804).

        Args:
            Robot_Id: the part ID, 1..99.
            Piece_Sn: 1..30 ASCII letters or digits.

        Returns:
            MSR_Status: 8103 on success, the server's error code (8005: no open
            task), or -99.

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
        """
        return self._run("MSR_Set_Piece_Info", Robot_Id, Piece_Sn)[0]

    def MSR_View_Piece_Data(self, Robot_Id: int, Piece_Sn: str) -> int:
        """Show a finished part's data in Mech-Metrics' main view (805).

        Args:
            Robot_Id: the part ID, 1..99.
            Piece_Sn: the part's serial number, 1..30 ASCII letters or digits.

        Returns:
            MSR_Status: 8104 on success, the server's error code (8004: no finished
            part with this SN), or -99.

        Raises:
            InvalidArgument: an argument breaks its rule (nothing was sent).
        """
        return self._run("MSR_View_Piece_Data", Robot_Id, Piece_Sn)[0]

    def MM_Calib(
        self,
        Move_Type: int,
        Pos_Jps: int,
        Wait_time: float,
        Ext: float,
        *,
        robot: RobotMotion | None = None,
        progress: Callable[[CalibrationStep], None] | None = None,
        max_points: int | None = None,
    ) -> int:
        """Run the hand-eye calibration point loop (701); returns TOP_Status.

        One connection for the whole loop; each reply has
        ``Time_Out`` seconds.

        Args:
            Move_Type: 1 = LIN, 2 = PTP.
            Pos_Jps: 1 = drive to the returned flange pose, 2 = to the returned joints.
            Wait_time: seconds to settle after each move before reporting (0 allowed).
            Ext: the external axis value sent in the E1 field of every request (0
                without a 7th axis); the loop never moves E1.
            robot: the robot to drive; default the session's :attr:`robot`.
            progress: called after every move with a
                :class:`~mmkuka._calibration.CalibrationStep`.
            max_points: most points to drive to; default ``calib_max_points``.

        Returns:
            7101 when the calibration finished (the robot is at the end pose), the
            server's error code (7001..7004, ...), or -99 for any communication
            failure, including a server that hands out more than ``max_points``
            points (the reason in :attr:`last_error`).

        Raises:
            InvalidArgument: Move_Type/Pos_Jps not 1 or 2, Wait_time negative, Ext
                not a finite number (before connecting).
            ConfigError: the wire profile's 701 reply lacks a field the loop needs.
            TypeError: the robot's ``current_pose``/``current_joints`` return other
                types (checked before connecting; later in the loop it ends the loop
                like any robot fault).
            Exception: whatever the robot's ``move`` raises other than
                :class:`~mmkuka._calibration.MoveError` (a robot fault is not a
                communication failure; the connection is closed first).
        """
        deadline = time.monotonic() + self.time_out  # fixed when called, waiting included
        limit = self._calibration_limit(Move_Type, Pos_Jps, Wait_time, Ext, max_points)
        try:
            result = self.client.calibrate(
                Move_Type, Pos_Jps, Wait_time, Ext, robot=robot or self.robot,
                progress=progress, max_points=limit, timeout=self.time_out, sleep=self.sleep,
                deadline=deadline,
            )  # fmt: skip
        except CalibrationFailed as exc:
            return self._calibration_failed(exc)
        except CommunicationError as exc:
            return self._communication_failed("MM_Calib", exc)
        return self._calibrated(result)

    def close(self) -> None:
        """Close the session's persistent connection, if any; idempotent."""
        self.client.close()

    def __enter__(self) -> KrlSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_default_lock = threading.Lock()
_default_session: KrlSession | None = None


def init_config(
    XML_Name: str,
    Alive_Flag: object,
    Recv_Flag: object,
    Time_Out: object,
    *,
    config_dir: str | os.PathLike[str] | None = None,
) -> tuple[EkiConfig, int, int, float]:
    """``MM_Init_Socket``'s checks and configuration: ``(config, alive, recv, Time_Out)``.

    Raises:
        ConfigError: the XML is unusable, or a flag does not match it.
        InvalidArgument: a flag number or ``Time_Out`` breaks its rule.
    """
    rule = f"must be a flag number 1..{Flags.SIZE}"
    alive = check_int("Alive_Flag", Alive_Flag, 1, Flags.SIZE, rule)
    recv = check_int("Recv_Flag", Recv_Flag, 1, Flags.SIZE, rule)
    seconds = check_seconds("Time_Out", Time_Out)
    config = load_config(XML_Name, config_dir=config_dir)
    if config.alive_flag != alive:
        raise ConfigError(
            f"{config.source}: <ALIVE Set_Flag> is {config.alive_flag}, "
            f"but Alive_Flag={alive} was given"
        )
    if config.recv_flag != recv:
        raise ConfigError(
            f"{config.source}: <ELEMENT Tag={config.receive.tag!r}> Set_Flag is "
            f"{config.recv_flag}, but Recv_Flag={recv} was given"
        )
    return config, alive, recv, seconds


def MM_Init_Socket(
    XML_Name: str,
    Alive_Flag: int,
    Recv_Flag: int,
    Time_Out: float,
    *,
    host: str | None = None,
    port: int | None = None,
    config_dir: str | os.PathLike[str] | None = None,
    profile: WireProfile | str | os.PathLike[str] | None = None,
    persistent: bool = False,
    observer: WireObserver | None = None,
    robot: RobotMotion | None = None,
    trace: str | os.PathLike[str] | TraceWriter | None = None,
    install: bool = True,
) -> KrlSession:
    """Load the EthernetKRL configuration and make it the default session.

    Like the KRL routine it only loads the configuration: no connection is opened
    (every other routine opens its own). The previous default session is replaced
    but not closed — another thread may still be using it; close sessions you are
    done with (``session.close()`` or a ``with`` block).

    Args:
        XML_Name: the EthernetKRL file name without ``.xml`` (case-sensitive), or a path.
        Alive_Flag: must equal the XML's ``<ALIVE Set_Flag>``.
        Recv_Flag: must equal the RECEIVE element's ``Set_Flag``.
        Time_Out: seconds each routine may take for its reply.
        host, port: override the XML's server (always do this in tests).
        config_dir: where to look first for ``XML_Name``.
        profile: wire profile override (TOML path or object).
        persistent: keep one connection for all routines (not KUKA behaviour).
        observer: wire observer, e.g. a trace writer.
        robot: the robot ``MM_Calib`` drives (default a
            :class:`~mmkuka._calibration.SimulatedRobot` at a neutral pose).
        trace: JSON Lines trace file (or :class:`~mmkuka._trace.TraceWriter`) recording
            every request and reply; closed when the session closes.
        install: make the session the module default used by the module-level
            functions; ``False`` only returns it (one session per robot/thread).

    Returns:
        The new :class:`KrlSession` (the module default unless ``install=False``).

    Raises:
        ConfigError: the XML is unusable, or a flag does not match it.
        InvalidArgument: a flag number or ``Time_Out`` breaks its rule.
    """
    global _default_session
    config, alive, recv, seconds = init_config(
        XML_Name, Alive_Flag, Recv_Flag, Time_Out, config_dir=config_dir
    )
    client = Client(
        config, host=host, port=port, timeout=seconds, persistent=persistent,
        profile=profile, observer=observer, trace=trace,
    )  # fmt: skip
    session = KrlSession(client, alive_flag=alive, recv_flag=recv, time_out=seconds, robot=robot)
    if install:
        with _default_lock:
            _default_session = session
    log.info("MM_Init_Socket(%s): %s", XML_Name, session)
    return session


def current_session() -> KrlSession:
    """The session installed by the last ``MM_Init_Socket``.

    Raises:
        NotInitializedError: ``MM_Init_Socket`` was not called yet.
    """
    session = _default_session
    if session is None:
        raise NotInitializedError(
            "call MM_Init_Socket(XML_Name, Alive_Flag, Recv_Flag, Time_Out) first"
        )
    return session


_P = ParamSpec("_P")
_R = TypeVar("_R")
_S = TypeVar("_S")


def on_session(
    method: Callable[Concatenate[_S, _P], _R], current: Callable[[], _S], init: str
) -> Callable[_P, _R]:
    """The module-level form of a session routine, on the session ``current()`` gives.

    Typed with the method's own signature (mypy and IDEs see the KRL parameters); the
    docstring is the method's, with a note on where it runs.

    Args:
        method: the session's routine (``KrlSession.MSR_SW_PROJ``).
        current: gives the default session, or raises NotInitializedError.
        init: the ``MM_Init_Socket`` that installs it, for the docstring.
    """

    @functools.wraps(method)
    def on_default(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        return method(current(), *args, **kwargs)

    # functools.wraps lets inspect.signature() follow __wrapped__ to the method, whose
    # first parameter (the session) the module-level form does not take.
    signature = inspect.signature(method)
    on_default.__signature__ = signature.replace(  # type: ignore[attr-defined]
        parameters=list(signature.parameters.values())[1:]
    )
    on_default.__doc__ = (
        f"Module-level form of :meth:`{method.__qualname__}` on the default session "
        f"(the last ``{init}``).\n\n"
        "Raises:\n    NotInitializedError: ``MM_Init_Socket`` was not called yet.\n"
    )
    return on_default


def _on_default_session(method: Callable[Concatenate[KrlSession, _P], _R]) -> Callable[_P, _R]:
    return on_session(method, current_session, "MM_Init_Socket")


MSR_SW_PROJ = _on_default_session(KrlSession.MSR_SW_PROJ)
MSR_Start_Measure = _on_default_session(KrlSession.MSR_Start_Measure)
MSR_Measure_Feature = _on_default_session(KrlSession.MSR_Measure_Feature)
MSR_End_Measure = _on_default_session(KrlSession.MSR_End_Measure)
MSR_Set_Piece_Info = _on_default_session(KrlSession.MSR_Set_Piece_Info)
MSR_View_Piece_Data = _on_default_session(KrlSession.MSR_View_Piece_Data)
MM_Calib = _on_default_session(KrlSession.MM_Calib)
