"""The KRL-named routines as coroutines (``mmkuka.aio``): one event loop, many robots.

:class:`AsyncKrlSession` has :class:`~mmkuka.KrlSession`'s routines, with the same
parameters and the same return values: status codes, -99 for any communication
failure with the reason in :attr:`~AsyncKrlSession.last_error`, never an exception
for one; :class:`~mmkuka.InvalidArgument` before any byte for a bad argument. The
status funnel is :class:`~mmkuka._krl.SessionCore`'s, shared with the sync session.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
import weakref
from collections.abc import Awaitable, Callable, Mapping

from mmkuka._aio_client import AnyRobot, AsyncClient
from mmkuka._calibration import CalibrationStep, SimulatedRobot
from mmkuka._errors import CalibrationFailed, CommunicationError, NotInitializedError
from mmkuka._krl import (
    EndMeasureOut,
    SessionCore,
    StartMeasureOut,
    end_measure_out,
    init_config,
    on_session,
    start_measure_out,
)
from mmkuka._trace import TraceWriter
from mmkuka._transport import WireObserver
from mmkuka.protocol._fields import FieldValue
from mmkuka.protocol.profile import WireProfile

__all__ = [
    "MSR_SW_PROJ",
    "AsyncKrlSession",
    "MM_Calib",
    "MM_Init_Socket",
    "MSR_End_Measure",
    "MSR_Measure_Feature",
    "MSR_Set_Piece_Info",
    "MSR_Start_Measure",
    "MSR_View_Piece_Data",
    "current_session",
]

log = logging.getLogger("mmkuka.krl")


class _Outcome:
    """One task's ``last_error`` and ``last_calibration``."""

    __slots__ = ("calibration", "error")

    def __init__(self) -> None:
        self.error: Exception | None = None
        self.calibration: object = None


class AsyncKrlSession(SessionCore):
    """What ``await mmkuka.aio.MM_Init_Socket(...)`` sets up: one robot, asyncio.

    The routines of :class:`~mmkuka.KrlSession`, with the same names, parameters and
    return values, as coroutines. Each routine ends within ``Time_Out`` from the
    moment it is awaited, waiting for another routine of this session included.

    Attributes:
        client: the :class:`~mmkuka.aio.AsyncClient` doing the exchanges.
        flags: KUKA ``$FLAG[]``, as in the sync session.
        last_error: why the calling task's last routine did not succeed, or None.
            Kept **per asyncio task**: tasks sharing a session each read their own.
            A routine run in a task of its own (``asyncio.create_task``,
            ``asyncio.gather``, ``asyncio.wait_for`` before Python 3.12) sets that
            task's; read outside any task (after ``asyncio.run``), it is the outcome
            of the task that used the session last.
        last_calibration: the calling task's last ``MM_Calib`` result (same rule).
        time_out: ``Time_Out`` in seconds.
        robot: what ``MM_Calib`` drives: an :class:`~mmkuka.aio.AsyncRobotMotion` or a
            sync :class:`~mmkuka.RobotMotion` (default a
            :class:`~mmkuka.SimulatedRobot`).
        calib_max_points: most points one ``MM_Calib`` drives to (more gives -99).
        sleep: the coroutine ``MM_Calib`` awaits for ``Wait_time``.
    """

    client: AsyncClient

    def __init__(
        self,
        client: AsyncClient,
        *,
        alive_flag: int,
        recv_flag: int,
        time_out: float,
        robot: AnyRobot | None = None,
    ) -> None:
        super().__init__(client, alive_flag=alive_flag, recv_flag=recv_flag, time_out=time_out)
        self.robot: AnyRobot = robot if robot is not None else SimulatedRobot()
        self.sleep: Callable[[float], Awaitable[None]] = asyncio.sleep
        self._of_task: weakref.WeakKeyDictionary[asyncio.Task[object], _Outcome] = (
            weakref.WeakKeyDictionary()
        )
        self._latest = _Outcome()  # the slot of the task that used the session last
        self._latest_task: Callable[[], object] = lambda: None

    def _slot(self) -> _Outcome:
        try:
            task = asyncio.current_task()
        except RuntimeError:  # no running loop
            task = None
        if task is None:
            return self._latest
        if self._latest_task() is task:  # the usual case: the same task again
            return self._latest
        slot = self._of_task.get(task)
        if slot is None:
            slot = self._of_task[task] = _Outcome()
        self._latest, self._latest_task = slot, weakref.ref(task)
        return slot

    async def _run(self, routine: str, *values: object) -> tuple[int, Mapping[str, FieldValue]]:
        """Run one command; failures become status codes (see ``KrlSession._run``)."""
        start = time.monotonic()
        deadline = start + self.time_out  # fixed when awaited
        client = self.client
        client._last = None  # (as AsyncClient's own calls: none stale after a refusal)
        request = client.codec.request_for(routine, values)  # refuses bad arguments, unsent
        try:
            reply = await client._exchange(request, start, deadline)
        except CommunicationError as exc:
            return self._failed(routine, exc)
        return self._outcome(routine, request.args, reply)

    async def MSR_SW_PROJ(self, Robot_Id: int, Job: int) -> int:
        """800: see :meth:`mmkuka.KrlSession.MSR_SW_PROJ`."""
        return (await self._run("MSR_SW_PROJ", Robot_Id, Job))[0]

    async def MSR_Start_Measure(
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
        """801: see :meth:`mmkuka.KrlSession.MSR_Start_Measure`."""
        return start_measure_out(*await self._run(
            "MSR_Start_Measure", RobotID, Piece_Name, Piece_SN, Qc_Mode, Custom_int1,
            Custom_int2, Custom_int3, Custom_int4, Custom_int5, Custom_int6, Custom_int7,
            Custom_int8,
        ))  # fmt: skip

    async def MSR_Measure_Feature(self, RobotID: int, Index_Num: int) -> int:
        """802: see :meth:`mmkuka.KrlSession.MSR_Measure_Feature`."""
        return (await self._run("MSR_Measure_Feature", RobotID, Index_Num))[0]

    async def MSR_End_Measure(self, Robot_ID: int) -> EndMeasureOut:
        """803: see :meth:`mmkuka.KrlSession.MSR_End_Measure`."""
        return end_measure_out(*await self._run("MSR_End_Measure", Robot_ID))

    async def MSR_Set_Piece_Info(self, Robot_Id: int, Piece_Sn: str) -> int:
        """804: see :meth:`mmkuka.KrlSession.MSR_Set_Piece_Info`."""
        return (await self._run("MSR_Set_Piece_Info", Robot_Id, Piece_Sn))[0]

    async def MSR_View_Piece_Data(self, Robot_Id: int, Piece_Sn: str) -> int:
        """805: see :meth:`mmkuka.KrlSession.MSR_View_Piece_Data`."""
        return (await self._run("MSR_View_Piece_Data", Robot_Id, Piece_Sn))[0]

    async def MM_Calib(
        self,
        Move_Type: int,
        Pos_Jps: int,
        Wait_time: float,
        Ext: float,
        *,
        robot: AnyRobot | None = None,
        progress: Callable[[CalibrationStep], None] | None = None,
        max_points: int | None = None,
    ) -> int:
        """701: see :meth:`mmkuka.KrlSession.MM_Calib`; returns TOP_Status.

        ``robot`` may be an :class:`~mmkuka.aio.AsyncRobotMotion`; ``Time_Out`` bounds
        waiting for another routine and connecting, then each reply.
        """
        deadline = time.monotonic() + self.time_out  # fixed when awaited, waiting included
        limit = self._calibration_limit(Move_Type, Pos_Jps, Wait_time, Ext, max_points)
        try:
            result = await self.client.calibrate(
                Move_Type, Pos_Jps, Wait_time, Ext, robot=robot or self.robot,
                progress=progress, max_points=limit, timeout=self.time_out, sleep=self.sleep,
                deadline=deadline,
            )  # fmt: skip
        except CalibrationFailed as exc:
            return self._calibration_failed(exc)
        except CommunicationError as exc:
            return self._communication_failed("MM_Calib", exc)
        return self._calibrated(result)

    async def close(self) -> None:
        """Close the session's persistent connection, if any; idempotent."""
        await self.client.close()

    async def __aenter__(self) -> AsyncKrlSession:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


_default_session: AsyncKrlSession | None = None


async def MM_Init_Socket(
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
    robot: AnyRobot | None = None,
    trace: str | os.PathLike[str] | TraceWriter | None = None,
    install: bool = True,
) -> AsyncKrlSession:
    """Load the EthernetKRL configuration; the asyncio form of :func:`mmkuka.MM_Init_Socket`.

    The same arguments and checks; returns an :class:`AsyncKrlSession`, installed as
    the default of the module-level coroutines (``mmkuka.aio.MSR_Start_Measure`` ...)
    unless ``install=False``. This default is separate from the sync one. No
    connection is opened.

    Raises:
        ConfigError: the XML is unusable, or a flag does not match it.
        InvalidArgument: a flag number or ``Time_Out`` breaks its rule.
    """
    global _default_session
    config, alive, recv, seconds = init_config(
        XML_Name, Alive_Flag, Recv_Flag, Time_Out, config_dir=config_dir
    )
    client = AsyncClient(
        config, host=host, port=port, timeout=seconds, persistent=persistent,
        profile=profile, observer=observer, trace=trace,
    )  # fmt: skip
    session = AsyncKrlSession(
        client, alive_flag=alive, recv_flag=recv, time_out=seconds, robot=robot
    )
    if install:
        _default_session = session  # one event loop thread: no lock needed
    log.info("aio.MM_Init_Socket(%s): %s", XML_Name, session)
    return session


def current_session() -> AsyncKrlSession:
    """The session installed by the last ``mmkuka.aio.MM_Init_Socket``.

    Raises:
        NotInitializedError: it was not called yet.
    """
    session = _default_session
    if session is None:
        raise NotInitializedError(
            "await mmkuka.aio.MM_Init_Socket(XML_Name, Alive_Flag, Recv_Flag, Time_Out) first"
        )
    return session


_INIT = "mmkuka.aio.MM_Init_Socket"
MSR_SW_PROJ = on_session(AsyncKrlSession.MSR_SW_PROJ, current_session, _INIT)
MSR_Start_Measure = on_session(AsyncKrlSession.MSR_Start_Measure, current_session, _INIT)
MSR_Measure_Feature = on_session(AsyncKrlSession.MSR_Measure_Feature, current_session, _INIT)
MSR_End_Measure = on_session(AsyncKrlSession.MSR_End_Measure, current_session, _INIT)
MSR_Set_Piece_Info = on_session(AsyncKrlSession.MSR_Set_Piece_Info, current_session, _INIT)
MSR_View_Piece_Data = on_session(AsyncKrlSession.MSR_View_Piece_Data, current_session, _INIT)
MM_Calib = on_session(AsyncKrlSession.MM_Calib, current_session, _INIT)
