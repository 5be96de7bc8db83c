"""99 robots from one event loop: every part ID runs full cycles (801, ten 802, 803) at
the same time, each on its own session, against one emulator; nothing crosses between
part IDs. (Speed is measured in benchmarks/run.py, not here.)
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import pytest
from aioutil import FEATURES, PARTS, async_session, cell_99, fds_back_to, judgement, open_fds, run

from mmkuka.aio import AsyncKrlSession
from mmkuka.emulator import Emulator

CYCLES = 2


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator(cell_99(), idle_timeout=60) as emu:
        yield emu


async def robot(session: AsyncKrlSession, part: int, errors: list[str]) -> list[object]:
    judged: list[object] = []
    for cycle in range(CYCLES):
        sn = f"P{part}C{cycle}"
        _, status = await session.MSR_Start_Measure(part, f"part{part}", sn, 1)
        if status != 8100:
            errors.append(f"{part} 801 -> {status} {session.last_error}")
        for feature in range(1, FEATURES + 1):
            if (status := await session.MSR_Measure_Feature(part, feature)) != 8101:
                errors.append(f"{part} 802 -> {status} {session.last_error}")
        judge, failed_count, status = await session.MSR_End_Measure(part)
        if status != 8102:
            errors.append(f"{part} 803 -> {status} {session.last_error}")
        judged.append((judge, list(failed_count)))
        exchange = session.client.last_exchange
        assert exchange is not None and exchange.request == f"803,{part}\r\n".encode()
    return judged


@pytest.mark.parametrize("persistent", [False, True], ids=["per-command", "persistent"])
def test_99_robots_on_one_loop_without_cross_talk(persistent: bool, emulator: Emulator) -> None:
    sessions = {
        part: async_session(emulator.port, time_out=30, persistent=persistent)
        for part in range(1, PARTS + 1)
    }
    errors: list[str] = []

    async def body() -> dict[int, list[object]]:
        fds = open_fds()
        results = await asyncio.gather(*(robot(sessions[part], part, errors) for part in sessions))
        for session in sessions.values():
            await session.close()
        assert all(not s.flags[20] for s in sessions.values())
        assert await fds_back_to(fds, within=10) <= fds  # the emulator closes its side too
        return dict(zip(sessions, results, strict=True))

    results = run(body())
    assert errors == []
    for part, judged in results.items():
        assert judged == [judgement(part)] * CYCLES, part
    history = emulator.history
    assert len(history) == PARTS * CYCLES
    for record in history:
        assert record.name == f"part{record.part_id}"
        assert record.sn.startswith(f"P{record.part_id}C")
        assert (record.judge, list(record.failed_count)) == judgement(record.part_id)
    requests = emulator.exchanges
    assert len(requests) == PARTS * CYCLES * (FEATURES + 2)
    if persistent:
        assert len({e.conn for e in requests}) == PARTS  # one connection per robot


def test_one_session_shared_by_99_tasks_serialises_them(emulator: Emulator) -> None:
    """A shared session: the routines queue (each within its own Time_Out) and each
    task still gets the reply to its own request."""
    session = async_session(emulator.port, time_out=30)

    async def cycle(part: int) -> tuple[int, tuple[int, list[int]]]:
        await session.MSR_Start_Measure(part, f"part{part}", f"S{part}", 1)
        for feature in range(1, FEATURES + 1):
            assert await session.MSR_Measure_Feature(part, feature) == 8101
        judge, failed_count, status = await session.MSR_End_Measure(part)
        assert status == 8102 and session.last_error is None
        return part, (judge, list(failed_count))

    async def body() -> list[tuple[int, tuple[int, list[int]]]]:
        return await asyncio.gather(*(cycle(part) for part in range(1, PARTS + 1)))

    for part, judged in run(body()):
        assert judged == judgement(part)
