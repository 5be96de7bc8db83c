"""mmkuka for asyncio: drive many robots from one event loop, with the KRL semantics.

The same API as the sync one, as coroutines, on the same protocol implementation
(connection, codec, profile, trace writer and status funnel); only the I/O loop is
asyncio's::

    import asyncio
    import mmkuka.aio

    async def main() -> None:
        session = await mmkuka.aio.MM_Init_Socket(
            "XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1", port=4000, install=False
        )
        async with session:
            mode, status = await session.MSR_Start_Measure(1, "zcl", "ABC", 2)
            status = await session.MSR_Measure_Feature(1, 1)
            judge, failed_count, status = await session.MSR_End_Measure(1)

    asyncio.run(main())

* :class:`AsyncKrlSession` (from :func:`MM_Init_Socket`): the KRL routines; they return
  exactly what the sync ones return (-99 with ``last_error`` for a communication
  failure, never an exception for one). ``last_error`` is kept per asyncio task.
* :class:`AsyncClient`: :class:`mmkuka.Client` with coroutines (typed results,
  exceptions), ``async with``, per-command or ``persistent=True``.
* :class:`AsyncRobotMotion`: the robot ``MM_Calib`` / ``calibrate`` drives, with
  coroutine methods; a sync :class:`mmkuka.RobotMotion` (``SimulatedRobot``) works too.
* The module-level coroutines (``mmkuka.aio.MSR_Start_Measure`` ...) run on the session
  the last ``mmkuka.aio.MM_Init_Socket`` installed (separate from the sync default).

``Time_Out`` (or ``timeout``) bounds each routine from the moment it is awaited:
waiting for another routine of the same session, connecting, sending and receiving.
Cancelling a routine (``asyncio.timeout``, ``task.cancel()``) closes its connection
and lets the :class:`asyncio.CancelledError` through; the next routine starts clean.
See docs/asyncio.md.
"""

from mmkuka._aio_client import AsyncClient, AsyncRobotMotion
from mmkuka._aio_krl import (
    MSR_SW_PROJ,
    AsyncKrlSession,
    MM_Calib,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Set_Piece_Info,
    MSR_Start_Measure,
    MSR_View_Piece_Data,
    current_session,
)

__all__ = [
    "MSR_SW_PROJ",
    "AsyncClient",
    "AsyncKrlSession",
    "AsyncRobotMotion",
    "MM_Calib",
    "MM_Init_Socket",
    "MSR_End_Measure",
    "MSR_Measure_Feature",
    "MSR_Set_Piece_Info",
    "MSR_Start_Measure",
    "MSR_View_Piece_Data",
    "current_session",
]
