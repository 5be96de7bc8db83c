"""The ``mmkuka`` command line itself: entry points, version, sub-command list."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import mmkuka
from mmkuka._cli import COMMAND_MODULES, main

ROOT = Path(__file__).resolve().parents[2]


def test_version_flag(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"mmkuka {mmkuka.__version__}"


def test_help_lists_every_sub_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert COMMAND_MODULES == ("demo", "emulator", "calibrate", "send", "proxy", "profile", "run")
    for name in COMMAND_MODULES:
        assert f"    {name}" in out


def test_python_dash_m_runs_the_cli(tmp_path: Path) -> None:
    # From an unrelated directory, as a user would, with this checkout importable.
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path)
    done = subprocess.run(
        [sys.executable, "-m", "mmkuka", "--version"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"mmkuka {mmkuka.__version__}"


def test_no_sub_command_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([])
    assert exit_info.value.code == 2
    assert "COMMAND" in capsys.readouterr().err
