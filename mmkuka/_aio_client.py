"""The asyncio client (``mmkuka.aio.AsyncClient``) and the async calibration driver.

:class:`AsyncClient` is :class:`~mmkuka.Client` with coroutines: the same arguments,
methods, typed results and exceptions, sharing its setup, result building and error
naming (:class:`~mmkuka._client.ClientCore`); only the I/O loop
(:class:`~mmkuka._aio_transport.AsyncTransport`) differs.
"""

from __future__ import annotations

import asyncio
import inspect
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import Any, Protocol, TypeVar, runtime_checkable

from mmkuka._aio_transport import AsyncLink, AsyncTransport
from mmkuka._calibration import (
    DEFAULT_MAX_POINTS,
    CalibrationOp,
    CalibrationPlan,
    CalibrationPoint,
    CalibrationResult,
    CalibrationStep,
    Drive,
    ExchangeRequest,
    Joints,
    MoveKind,
    Pose,
    ReadE1,
    ReadPosition,
    RobotMotion,
    Settle,
    calibration_steps,
    checked_position,
    move_failed,
    next_step,
)
from mmkuka._client import (
    ClientCore,
    EndMeasureResult,
    StartMeasureResult,
    end_measure_result,
    key_args,
    name_the_calibration,
    outputs_of,
    padded_customs,
    start_measure_result,
)
from mmkuka._errors import CalibrationFailed, CommunicationError, MoveError, MsrError
from mmkuka._transport import Transport
from mmkuka.protocol._fields import FieldValue
from mmkuka.protocol.codec import Reply, Request, WireCodec

__all__ = ["AsyncClient", "AsyncRobotMotion", "drive_calibration_async"]

_T = TypeVar("_T")


@runtime_checkable
class AsyncRobotMotion(Protocol):
    """:class:`~mmkuka.RobotMotion` for a robot driven from an event loop.

    The same four methods as coroutines (``async def``). The async calibration also
    takes a sync :class:`~mmkuka.RobotMotion` (such as
    :class:`~mmkuka.SimulatedRobot`): each method's result is awaited only when it is
    awaitable.
    """

    async def current_pose(self) -> Pose:
        """The current flange pose (reported in every 701 request)."""
        ...

    async def current_joints(self) -> Joints:
        """The current joint angles A1..A6 (reported in every 701 request)."""
        ...

    async def current_e1(self) -> float:
        """The external axis E1 value; 0.0 without a 7th axis (used when Ext is None)."""
        ...

    async def move(self, target: Pose | Joints, kind: MoveKind, point: CalibrationPoint) -> bool:
        """Move to ``target`` and return once the robot stands still.

        Returns True if the target was reached, False if not (or raise
        :class:`~mmkuka.MoveError`); any other exception aborts the calibration.
        """
        ...


AnyRobot = AsyncRobotMotion | RobotMotion
"""A robot the async calibration drives: its methods may be coroutines or not."""


async def _resolve(value: Awaitable[_T] | _T) -> _T:
    if inspect.isawaitable(value):
        return await value
    return value


async def robot_position_async(robot: AnyRobot) -> tuple[Pose, Joints]:
    """:func:`~mmkuka._calibration.robot_position` for an async (or sync) robot.

    Raises:
        TypeError: the robot returns other types than Pose/Joints.
    """
    pose = await _resolve(robot.current_pose())
    return checked_position(pose, await _resolve(robot.current_joints()))


async def drive_calibration_async(
    link: AsyncLink,
    codec: WireCodec,
    robot: AnyRobot,
    plan: CalibrationPlan,
    *,
    progress: Callable[[CalibrationStep], None] | None = None,
    sleep: Callable[[float], Awaitable[None]] | None = None,
) -> CalibrationResult:
    """Drive :func:`~mmkuka._calibration.calibration_steps` with awaits.

    The asyncio counterpart of :func:`~mmkuka._calibration.drive_calibration`;
    ``sleep`` is a coroutine function (default :func:`asyncio.sleep`).
    """
    do_sleep = sleep if sleep is not None else asyncio.sleep

    async def exchange(op: ExchangeRequest) -> Reply:
        return await link.exchange_within(op.request, time.monotonic() + plan.timeout_s)

    async def drive(op: Drive) -> bool:
        try:
            return bool(await _resolve(robot.move(op.target, op.kind, op.point)))
        except MoveError as exc:
            return move_failed(op.target, exc)

    async def position(op: ReadPosition) -> tuple[Pose, Joints]:
        return await robot_position_async(robot)

    async def e1(op: ReadE1) -> object:
        return await _resolve(robot.current_e1())

    async def settle(op: Settle) -> None:
        await do_sleep(op.seconds)

    perform: dict[type[CalibrationOp], Callable[[Any], Awaitable[object]]] = {
        ExchangeRequest: exchange, Drive: drive, ReadPosition: position, ReadE1: e1,
        Settle: settle,
    }  # fmt: skip
    steps = calibration_steps(codec, plan, peer=link.peer, progress=progress)
    op = next_step(steps, None)
    while not isinstance(op, CalibrationResult):
        op = next_step(steps, await perform[type(op)](op))
    return op


class AsyncClient(ClientCore):
    """:class:`~mmkuka.Client` for asyncio: the same methods as coroutines.

    The same arguments as :class:`~mmkuka.Client`, the same typed results and the same
    exceptions (:class:`~mmkuka.MsrError`, :class:`~mmkuka.CommunicationError` ...);
    ``timeout`` bounds each call from the moment it is awaited: waiting for another
    call on this client, connecting, sending and receiving. Per-command by default
    (one connection per call, the KUKA way), or ``persistent=True``. Use it with
    ``async with`` or ``await client.close()``.

    Cancelling a call (``asyncio.timeout``, ``task.cancel()``) closes its connection;
    the next call starts on a new one.

    Task-safe: calls from several tasks are serialised. For robots in parallel, use
    one client per robot.
    """

    transport: AsyncTransport

    def _attach(self, endpoint: Transport) -> None:
        self.transport = AsyncTransport(endpoint)

    @property
    def endpoint(self) -> Transport:
        """The transport endpoint: address, settings, flags and event subscribers."""
        return self.transport.endpoint

    # -- generic ------------------------------------------------------------------

    async def request(
        self,
        routine: str,
        args: Mapping[str, object],
        *,
        timeout: float | None = None,
        deadline: float | None = None,
    ) -> Reply:
        """Run one command and return its decoded reply, whatever its status.

        See :meth:`mmkuka.Client.request`; ``deadline`` is a :func:`time.monotonic`
        value, as there.
        """
        request, start, deadline = self._begin(routine, args, timeout, deadline)
        return await self._exchange(request, start, deadline)

    async def _exchange(self, request: Request, start: float, deadline: float) -> Reply:
        """The one call path: run ``request`` before ``deadline``, remember the pair."""
        try:
            reply = await self.transport.exchange(request, deadline)
        except CommunicationError as exc:
            self._exchange_failed(exc, request.routine, request, start, deadline)
            raise
        except BaseException:  # cancelled: no reply was taken
            self._exchanged(request, start, None)
            raise
        self._last = (request, reply.raw, start, time.monotonic())
        return reply

    async def call(self, routine: str, args: Mapping[str, object]) -> Mapping[str, FieldValue]:
        """Like :meth:`request`, but raise :class:`~mmkuka.MsrError` on an error status.

        See :meth:`mmkuka.Client.call`.
        """
        reply = await self.request(routine, args)
        if not reply.ok:
            raise MsrError(routine, reply.status, key_args(args))
        return reply.outputs

    async def _call(self, routine: str, *values: object) -> Mapping[str, FieldValue]:
        # :meth:`call` with the IN parameters in the routine's order (the command table).
        self._last = None
        request = self.codec.request_for(routine, values)
        start = time.monotonic()
        reply = await self._exchange(request, start, start + self.timeout)
        return outputs_of(reply, request.args)

    # -- the six measurement commands ---------------------------------------------

    async def switch_project(self, robot_id: int, job: int) -> None:
        """``800``: see :meth:`mmkuka.Client.switch_project`."""
        await self._call("MSR_SW_PROJ", robot_id, job)

    async def start_measure(
        self,
        robot_id: int,
        piece_name: str,
        piece_sn: str = "",
        qc_mode: int = 0,
        customs: Sequence[int] = (),
    ) -> StartMeasureResult:
        """``801``: see :meth:`mmkuka.Client.start_measure`."""
        padded = padded_customs(customs)
        outputs = await self._call(
            "MSR_Start_Measure", robot_id, piece_name, piece_sn, qc_mode, *padded
        )
        return start_measure_result(self.profile, outputs)

    async def measure_feature(self, robot_id: int, index_num: int) -> None:
        """``802``: see :meth:`mmkuka.Client.measure_feature`."""
        await self._call("MSR_Measure_Feature", robot_id, index_num)

    async def end_measure(self, robot_id: int) -> EndMeasureResult:
        """``803``: see :meth:`mmkuka.Client.end_measure`."""
        return end_measure_result(self.profile, await self._call("MSR_End_Measure", robot_id))

    async def set_piece_info(self, robot_id: int, piece_sn: str) -> None:
        """``804``: see :meth:`mmkuka.Client.set_piece_info`."""
        await self._call("MSR_Set_Piece_Info", robot_id, piece_sn)

    async def view_piece_data(self, robot_id: int, piece_sn: str) -> None:
        """``805``: see :meth:`mmkuka.Client.view_piece_data`."""
        await self._call("MSR_View_Piece_Data", robot_id, piece_sn)

    # -- calibration (701) ---------------------------------------------------------

    async def calibrate(
        self,
        move_type: int,
        pos_jps: int,
        wait_time: float,
        ext: float | None = None,
        *,
        robot: AnyRobot,
        progress: Callable[[CalibrationStep], None] | None = None,
        max_points: int = DEFAULT_MAX_POINTS,
        timeout: float | None = None,
        sleep: Callable[[float], Awaitable[None]] | None = None,
        deadline: float | None = None,
    ) -> CalibrationResult:
        """``701``: the hand-eye calibration point loop on one connection.

        See :meth:`mmkuka.Client.calibrate`. ``robot`` is an
        :class:`AsyncRobotMotion` or a sync :class:`~mmkuka.RobotMotion`; ``sleep`` a
        coroutine function (default :func:`asyncio.sleep`); ``progress`` is called
        (not awaited) after every move.
        """
        plan = self._plan_calibration(move_type, pos_jps, wait_time, ext, timeout, max_points)
        await robot_position_async(robot)  # a robot returning the wrong types fails here
        try:
            async with self.transport.link(deadline or time.monotonic() + plan.timeout_s) as link:
                result = await drive_calibration_async(
                    link, self.codec, robot, plan, progress=progress, sleep=sleep
                )
        except CommunicationError as exc:
            name_the_calibration(exc, plan.timeout_s)
            raise
        if not result.ok:
            raise CalibrationFailed(result)
        return result

    # -- lifetime -----------------------------------------------------------------

    async def close(self) -> None:
        """Close a persistent connection and a trace file it opened; idempotent."""
        try:
            await self.transport.close()
        finally:
            self._finish_tracer()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
