"""Helpers for the asyncio tests (tests/aio): sessions on loopback, a bounded runner,
cancellation at the n-th suspension of a coroutine, and resource counts.

Nothing here connects anywhere but 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Coroutine, Generator
from typing import Any, TypeVar

import attrs
from scripted_server import HOST

from mmkuka._config import bundled_config_path, load_config
from mmkuka.aio import AsyncClient, AsyncKrlSession

_T = TypeVar("_T")
_BASE = load_config(bundled_config_path())
RUN_LIMIT_S = 120.0  # no asyncio test body runs longer than this


_runners: set[asyncio.Task[Any]] = set()


def run(body: Coroutine[Any, Any, _T], limit: float = RUN_LIMIT_S) -> _T:
    """Run ``body`` in a fresh event loop, bounded in time."""

    async def bounded() -> _T:
        runner = asyncio.current_task()
        assert runner is not None
        _runners.add(runner)
        try:
            return await asyncio.wait_for(body, limit)
        finally:
            _runners.discard(runner)

    return asyncio.run(bounded())


def stray_tasks() -> set[asyncio.Task[Any]]:
    """Tasks other than the caller's and the :func:`run` harness's."""
    return asyncio.all_tasks() - {asyncio.current_task()} - _runners  # type: ignore[operator]


def async_session(
    port: int,
    time_out: float = 0.5,
    persistent: bool = False,
    robot: Any = None,
    **changes: Any,
) -> AsyncKrlSession:
    """An :class:`AsyncKrlSession` like ``mmkuka.aio.MM_Init_Socket`` returns, for the
    bundled XML pointed at ``127.0.0.1:port`` with attribute ``changes``."""
    config = attrs.evolve(_BASE.with_server(HOST, port), **changes)
    client = AsyncClient(config, timeout=time_out, persistent=persistent)
    assert config.alive_flag is not None and config.recv_flag is not None
    return AsyncKrlSession(
        client,
        alive_flag=config.alive_flag,
        recv_flag=config.recv_flag,
        time_out=time_out,
        robot=robot,
    )


def open_fds() -> int:
    """File descriptors open in this process."""
    return len(os.listdir("/proc/self/fd"))


async def fds_back_to(count: int, within: float = 3.0) -> int:
    """Wait (bounded) until at most ``count`` descriptors are open; return how many are.

    In-process servers close their side of a connection a moment after the client:
    a leak stays, a server's socket goes.
    """
    end = time.monotonic() + within
    while (now := open_fds()) > count and time.monotonic() < end:
        await asyncio.sleep(0.005)
    return now


class CancelAt:
    """Await a coroutine in the current task and cancel it at its ``n``-th suspension.

    Each time the coroutine suspends (it yields a future, or a bare yield), that is
    one await point. At the ``n``-th, it is cancelled there as ``task.cancel()`` would:
    the future it waits for is cancelled and :class:`asyncio.CancelledError` is thrown
    in, either at once (``after=False``) or once the future has completed, its result
    dropped (``after=True``: e.g. bytes already taken from the socket). ``n=None``
    never cancels. :attr:`count` is the number of suspensions seen.
    """

    def __init__(self, coro: Awaitable[_T], n: int | None, *, after: bool = False) -> None:
        self.coro = coro
        self.n = n
        self.after = after
        self.count = 0
        self.cancelled = False

    def __await__(self) -> Generator[Any, Any, Any]:
        inner = self.coro.__await__()
        send: Any = None
        throw: BaseException | None = None
        while True:
            try:
                yielded = inner.send(send) if throw is None else inner.throw(throw)
            except StopIteration as stop:
                return stop.value
            send, throw = None, None
            self.count += 1
            here = self.count == self.n
            if here and not self.after:
                if isinstance(yielded, asyncio.Future):
                    yielded.cancel()
                    # As task.cancel() does, the future's own callbacks (a reader or
                    # writer removed from the selector) run before the task resumes.
                    yield None
                self.cancelled = True
                throw = asyncio.CancelledError()
                continue
            try:
                send = yield yielded
            except BaseException as exc:  # the task itself was cancelled: pass it on
                throw = exc
            if here and throw is None:
                self.cancelled = True
                throw = asyncio.CancelledError()


PARTS = 99
FEATURES = 10


def deviations(part: int) -> list[float]:
    """The deviation of feature 1..10's one item for ``part`` (tolerances 0.1/0.2/0.3).

    Features 1..part % 4 are beyond tol1; feature 10 of an odd part beyond tol2 too,
    so that neighbouring parts are judged differently.
    """
    values = [0.15 if feature <= part % 4 else 0.0 for feature in range(1, FEATURES + 1)]
    if part % 2:
        values[-1] = 0.25
    return values


def judgement(part: int) -> tuple[int, list[int]]:
    """``(Judge, Failed_Count[1..3])`` the cell of :func:`cell_99` gives ``part``."""
    values = deviations(part)
    counts = [sum(1 for v in values if abs(v) > tol) for tol in (0.1, 0.2, 0.3)]
    return int(counts[0] == 0), counts


def cell_99() -> Any:
    """An emulator cell of parts 1..99, features 1..10 each, judged by :func:`judgement`."""
    from mmkuka.emulator import cell_from_mapping

    parts = {
        str(part): {
            "features": {
                str(feature): {
                    "items": [
                        {
                            "name": "size",
                            "nominal": 10.0,
                            "tol1": 0.1,
                            "tol2": 0.2,
                            "tol3": 0.3,
                            "deviation": deviation,
                        }
                    ]
                }
                for feature, deviation in enumerate(deviations(part), start=1)
            }
        }
        for part in range(1, PARTS + 1)
    }
    return cell_from_mapping({"name": "aio-99-parts", "parts": parts}, source="<aio 99 parts>")


async def server_idle(server: Any, within: float = 10.0) -> None:
    """Wait (bounded, without a thread) until a ScriptedServer's handlers have finished."""
    end = time.monotonic() + within
    while True:
        try:
            server.wait_idle(0.001)
            return
        except TimeoutError:
            if time.monotonic() >= end:
                raise
            await asyncio.sleep(0.005)
