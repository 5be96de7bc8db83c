"""The ``mmkuka`` command line itself: entry points, version, sub-command list."""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import mmkuka
from mmkuka._cli import COMMAND_MODULES, _log_handler, _walk, build_parser, main
from mmkuka._commands._common import DEFAULT_PORT
from mmkuka._config import bundled_config_path, load_config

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


def test_bare_mmkuka_prints_help_and_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: mmkuka ")
    for name in COMMAND_MODULES:
        assert f"    {name}" in out


def test_a_command_without_its_action_prints_its_help(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["profile"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: mmkuka profile ")
    assert "show" in out and "check" in out


@pytest.mark.parametrize(
    ("argv", "usage", "error"),
    [
        (["demoo"], "usage: mmkuka [-h]",
         "mmkuka: error: unknown command 'demoo' (did you mean 'demo'?); "
         "commands: demo, emulator, calibrate, send, proxy, profile, run"),
        (["-v", "emulatr", "--port", "0"], "usage: mmkuka [-h]",
         "mmkuka: error: unknown command 'emulatr' (did you mean 'emulator'?); "
         "commands: demo, emulator, calibrate, send, proxy, profile, run"),
        (["profile", "shwo"], "usage: mmkuka profile [-h]",
         "mmkuka profile: error: unknown command 'shwo' (did you mean 'show'?); "
         "commands: show, check, learn"),
        (["emulator", "--prot", "5000"], "usage: mmkuka emulator [-h]",
         "mmkuka emulator: error: unrecognized arguments: --prot 5000 "
         "(did you mean '--port'?)"),
        (["demo", "--snn", "X1"], "usage: mmkuka demo [-h]",
         "mmkuka demo: error: unrecognized arguments: --snn X1 (did you mean '--sn'?)"),
        (["profile", "check", "t.jsonl", "--profle", "p.toml"],
         "usage: mmkuka profile check [-h]",
         "mmkuka profile check: error: unrecognized arguments: --profle p.toml "
         "(did you mean '--profile'?)"),
        (["send", "--zzz", "800,1,1"], "usage: mmkuka send [-h]",
         "mmkuka send: error: unrecognized arguments: --zzz"),
    ],
)  # fmt: skip
def test_misspelt_commands_and_options_show_that_usage_and_a_suggestion(
    capsys: pytest.CaptureFixture[str], argv: list[str], usage: str, error: str
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith(usage)
    assert captured.err.splitlines()[-1] == error


def _log_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if " mmkuka.emulator.server INFO " in line]


@pytest.mark.parametrize(
    "argv",
    [["-v", "demo"], ["demo", "-v"], ["--verbose", "demo"], ["demo", "--verbose"]],
)
def test_verbose_works_before_and_after_the_command(
    capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    assert main(argv) == 0
    assert _log_lines(capsys.readouterr().err)  # "emulator listening on ..." at INFO


def test_without_verbose_no_log_lines(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo"]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    ("argv", "level"),
    [
        (["-q", "demo"], logging.ERROR), (["demo", "-q"], logging.ERROR),
        (["--quiet", "profile", "show"], logging.ERROR),
        (["profile", "show", "--quiet"], logging.ERROR),
        (["-qq", "demo"], logging.CRITICAL), (["demo"], logging.WARNING),
        (["-v", "demo", "-q"], logging.WARNING), (["demo", "-vv"], logging.DEBUG),
        # The proxy keeps its own --quiet (no record lines); -q is the shared one.
        (["proxy", "--to", "127.0.0.1:1", "-q"], logging.ERROR),
        (["proxy", "--to", "127.0.0.1:1", "--quiet"], logging.WARNING),
    ],
)  # fmt: skip
def test_quiet_and_verbose_anywhere_set_the_log_level(argv: list[str], level: int) -> None:
    args = build_parser().parse_args(argv)
    assert _log_handler(args)[1] == level


def test_help_texts_have_no_markup(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    parsers = [parser, *_walk(parser)]
    assert len(parsers) >= 9  # mmkuka, six commands, profile show and check
    for each in parsers:
        text = each.format_help()
        assert "``" not in text, each.prog
        assert not re.search(r":[a-z]+:`", text), each.prog
        assert "examples/" not in text, each.prog  # an installed user has no examples/


def test_the_default_port_is_the_bundled_xml_port() -> None:
    assert load_config(bundled_config_path()).port == DEFAULT_PORT
