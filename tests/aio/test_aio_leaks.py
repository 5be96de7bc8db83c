"""No leaks on the event loop: 5,000 routine calls over the fault paths (the sync leak
test's scripts, tests/leakutil.py), refusals, arguments refused before connecting and
cancellations, plus every slow (deadline-bound) path, leave no extra file descriptor,
thread or task, and flat memory. Run with ``-s`` to see the figures.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import time
from typing import Any

import pytest
from aioutil import CancelAt, async_session, fds_back_to, run, server_idle, stray_tasks
from leakutil import FAST_SCRIPTS, usage
from scripted_server import ReadLine, ScriptedServer, Send, Serve, Silence, full_backlog

from mmkuka import InvalidArgument

FAST_CALLS = 5_000
SLOW_EACH = 10
TIME_OUT_S = 0.05


def test_no_leaks_after_5000_calls(monkeypatch: pytest.MonkeyPatch) -> None:
    # pytest keeps every log record it captures; those would be pytest's memory.
    monkeypatch.setattr(logging.getLogger("mmkuka"), "propagate", False)
    tally: collections.Counter[str] = collections.Counter()
    with contextlib.ExitStack() as stack:
        fast_server = stack.enter_context(
            ScriptedServer(*FAST_SCRIPTS, threaded=False, cycle=True, keep_logs=50)
        )
        slow_servers = [
            stack.enter_context(ScriptedServer(script, keep_logs=50))
            for script in ([ReadLine(), Silence()], [ReadLine(), Send(b"803,8102,1"), Silence()])
        ]
        refusing = ScriptedServer(listen_delay=3600)
        refusing.stop()  # its port now refuses
        backlog = stack.enter_context(full_backlog())
        fast = async_session(fast_server.port, time_out=2, buffsize_limit=64)
        # Persistent: reused while healthy, dropped by each cancellation, then reopened.
        serving = stack.enter_context(ScriptedServer([Serve()], keep_logs=50))
        persistent = async_session(serving.port, time_out=2, persistent=True)
        refused_fast = async_session(refusing.port, time_out=2, connect_timeout_s=0.001)
        slow = [
            async_session(port, time_out=TIME_OUT_S)
            for port in (*(s.port for s in slow_servers), backlog, refusing.port)
        ]
        routines: list[Any] = [
            lambda s: s.MSR_SW_PROJ(1, 1),
            lambda s: s.MSR_Start_Measure(1, "P1", "S1", 2, 1, 2, 3, 4, 5, 6, 7, 8),
            lambda s: s.MSR_Measure_Feature(1, 7),
            lambda s: s.MSR_End_Measure(1),
            lambda s: s.MSR_Set_Piece_Info(1, "S1"),
            lambda s: s.MSR_View_Piece_Data(1, "S1"),
        ]

        async def run_fast(count: int) -> None:
            for i in range(count):
                if i % 10 == 9:
                    with contextlib.suppress(InvalidArgument):
                        await fast.MSR_Set_Piece_Info(1, "a,b\r\n803,1")  # nothing sent
                    tally["InvalidArgument"] += 1
                    continue
                if i % 10 == 8:
                    session = refused_fast  # refused, no time to retry
                elif i % 3 == 0:
                    session = persistent
                else:
                    session = fast
                call = routines[i % len(routines)](session)
                if i % 10 == 7:  # cancelled at its first await point
                    try:
                        out = await CancelAt(call, 1)
                    except asyncio.CancelledError:
                        tally["cancelled"] += 1
                        continue
                else:
                    out = await call
                status = out if isinstance(out, int) else out[-1]
                tally[str(status)] += 1
            await server_idle(fast_server)

        async def run_slow(each: int) -> None:
            async def worker(session: Any) -> None:
                for _ in range(each):
                    assert (await session.MSR_End_Measure(1))[2] == -99, session.last_error

            await asyncio.gather(*(worker(s) for s in slow))
            for server in (fast_server, *slow_servers):
                await server_idle(server)
            await persistent.close()
            await server_idle(serving)

        async def body() -> tuple[Any, Any, float]:
            await run_fast(500)  # warm-up: imports, caches, allocator pools
            await run_slow(2)
            tally.clear()
            before = usage()
            start = time.monotonic()
            await run_fast(FAST_CALLS)
            await run_slow(SLOW_EACH)
            seconds = time.monotonic() - start
            await fds_back_to(before.fds)
            assert not stray_tasks()
            return before, usage(), seconds

        before, after, seconds = run(body())
    print(
        f"\naio leaks: {FAST_CALLS} fast + {SLOW_EACH * len(slow)} slow calls in {seconds:.1f} s"
        f"\n  results: {dict(sorted(tally.items()))}\n  before: {before}\n  after:  {after}"
    )
    assert tally["-99"] > 2000 and tally["InvalidArgument"] == FAST_CALLS // 10
    assert tally["cancelled"] > 100
    assert after.fds == before.fds
    assert after.threads == before.threads
    assert after.os_threads == before.os_threads
    assert after.rss - before.rss < 8 * 2**20
