"""docs/asyncio.md: its Python blocks run and print what the page says."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from aioutil import run

import mmkuka.aio
from mmkuka.emulator import Emulator

ROOT = Path(__file__).resolve().parents[2]
PAGE = ROOT / "docs" / "asyncio.md"


def blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", PAGE.read_text(encoding="utf-8"), re.S)


def test_the_quick_start_runs_as_a_script(tmp_path: Path) -> None:
    script = tmp_path / "quick_start.py"
    script.write_text(blocks()[0], encoding="utf-8")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    done = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True,
        text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout == "[(1, 8102), (1, 8102)]\n"
    assert "# [(1, 8102), (1, 8102)]" in blocks()[0]  # the comment says what it prints


@pytest.fixture
def emulator() -> Any:
    with Emulator() as emu:
        yield emu


def test_the_client_and_robot_examples_run(
    emulator: Emulator, capsys: pytest.CaptureFixture[str]
) -> None:
    client_code, robot_code = blocks()[1:3]
    names: dict[str, Any] = {}
    exec(compile(client_code, "asyncio.md (client)", "exec"), names)
    exec(compile(robot_code, "asyncio.md (robot)", "exec"), names)
    run(names["measure"](emulator.host, emulator.port))
    # Feature 42 of part 1 does not exist in the built-in cell: 8006, then the judgement.
    assert capsys.readouterr().out.splitlines() == [
        "8006 Mech-MSR not open or its project for the feature not found",
        "True (0, 0, 0)",
    ]
    robot = names["MyRobot"]()
    assert isinstance(robot, mmkuka.aio.AsyncRobotMotion)
    session = run(
        mmkuka.aio.MM_Init_Socket(
            "XML_Kuka_MSR", 20, 30, 5, host=emulator.host, port=emulator.port, install=False
        )
    )
    assert run(session.MM_Calib(2, 1, 0, 0, robot=robot)) == 7101
