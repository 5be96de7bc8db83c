"""The event loop the asyncio tests run on is the one asked for (``MMKUKA_TEST_LOOP``,
see tests/conftest.py)."""

from __future__ import annotations

import asyncio

from aioutil import run
from conftest import TEST_LOOP


def test_the_tests_run_on_the_loop_asked_for() -> None:
    async def loop_kind() -> str:
        loop = asyncio.get_running_loop()
        return "uvloop" if type(loop).__module__.startswith("uvloop") else "asyncio"

    assert run(loop_kind()) == TEST_LOOP
