"""The pytest plugin, as a user's test suite sees it (run by pytest in a subprocess).

The suite written below uses the ``mmkuka_emulator`` fixture, the ``mmkuka_cell``
marker and ``mmkuka_emulator_factory``; everything runs on 127.0.0.1.
"""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

USER_SUITE = """
import socket
import threading

import pytest

import mmkuka
from mmkuka.emulator import Emulator, cell_from_mapping


def ask(port, line):
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(line)
        return sock.recv(100)


def test_fixture_gives_a_running_emulator(mmkuka_emulator):
    assert isinstance(mmkuka_emulator, Emulator) and mmkuka_emulator.running
    assert mmkuka_emulator.host == "127.0.0.1"
    assert ask(mmkuka_emulator.port, b"800,1,2\\r\\n") == b"800,8105\\r\\n"


def test_krl_against_the_fixture(mmkuka_emulator):
    mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host=mmkuka_emulator.host,
                          port=mmkuka_emulator.port)
    assert mmkuka.MSR_Start_Measure(1, "part", "", 1).MSR_Status == 8100
    assert mmkuka_emulator.open_tasks[1].name == "part"


@pytest.mark.mmkuka_cell(cell_from_mapping({"projects": [7], "parts": {"3": {}}}))
def test_marker_selects_the_cell(mmkuka_emulator):
    assert mmkuka_emulator.active_project == 7
    assert sorted(mmkuka_emulator.cell.parts) == [3]


@pytest.mark.mmkuka_cell(None, profile="profile.toml")
def test_marker_selects_the_profile(mmkuka_emulator):
    assert ask(mmkuka_emulator.port, b"800,1,1\\r\\n") == b"800,8199\\r\\n"


def test_factory_makes_several(mmkuka_emulator_factory):
    a = mmkuka_emulator_factory()
    b = mmkuka_emulator_factory(idle_timeout=2.0)
    assert a.port != b.port and b.idle_timeout == 2.0


def test_every_emulator_was_stopped():
    names = [t.name for t in threading.enumerate() if t.name.startswith("mmkuka-emulator")]
    assert names == []
"""


def _plugin_args() -> list[str]:
    # Installed, the pytest11 entry point loads the plugin; from a checkout, -p does.
    installed = any(
        ep.value == "mmkuka._pytest_plugin"
        for ep in importlib.metadata.entry_points(group="pytest11")
    )
    return [] if installed else ["-p", "mmkuka._pytest_plugin"]


@pytest.mark.slow
def test_plugin_fixtures_and_marker_in_a_user_suite(tmp_path: Path) -> None:
    (tmp_path / "test_user.py").write_text(USER_SUITE, encoding="utf-8")
    (tmp_path / "profile.toml").write_text(
        "[commands.MSR_SW_PROJ]\nsuccess = 8199\n", encoding="utf-8"
    )
    (tmp_path / "pytest.ini").write_text("[pytest]\naddopts = -p no:cacheprovider\n")
    (tmp_path / "XML_Kuka_MSR.xml").write_text(
        (ROOT / "XML_Kuka_MSR.xml").read_text(encoding="utf-8"), encoding="utf-8"
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "--strict-markers", *_plugin_args()],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "6 passed" in result.stdout
