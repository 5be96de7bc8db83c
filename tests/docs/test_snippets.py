"""Every code block of the README and the documentation runs (see snippets.py for the rules).

Python blocks run in this process against an in-process emulator that stands at
127.0.0.1:4000 (connections to that address are redirected to it); shell blocks run
their ``mmkuka`` lines as subprocesses with the same redirect (a ``sitecustomize`` on
their PYTHONPATH) and a guard that refuses any connection beyond loopback.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import socket
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from snippets import EMULATOR_ADDRESS, SHELLS, Block, all_blocks, commands, like_a_checkout

from mmkuka.emulator import Emulator

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

TIMEOUT_S = 60

PYTHON = all_blocks("python")
SHELL = [b for b in all_blocks(*SHELLS) if commands(b)]
DATA = all_blocks("toml", "json")


@contextlib.contextmanager
def emulator_at_the_default_address(
    monkeypatch: pytest.MonkeyPatch, cell: str | None
) -> Iterator[Emulator]:
    """An emulator on a free port that this process reaches at 127.0.0.1:4000."""
    with Emulator(cell, host="127.0.0.1", port=0) as emulator:
        real = (emulator.host, emulator.port)
        connect, connect_ex = socket.socket.connect, socket.socket.connect_ex

        def redirect(address: Any) -> Any:
            return real if tuple(address[:2]) == EMULATOR_ADDRESS else address

        monkeypatch.setattr(socket.socket, "connect", lambda s, a: connect(s, redirect(a)))
        monkeypatch.setattr(socket.socket, "connect_ex", lambda s, a: connect_ex(s, redirect(a)))
        yield emulator


@pytest.mark.parametrize(
    "block",
    [
        # A block of test functions runs pytest in a subprocess: part of the full run.
        pytest.param(b, id=b.id, marks=[pytest.mark.slow] if "pytest" in b.words else [])
        for b in PYTHON
    ],
)
def test_python_block_runs(
    block: Block,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    code = compile(block.code, block.id, "exec")
    if "norun" in block.words:
        return  # a skeleton: it must compile, and that was checked
    if "pytest" in block.words:
        _run_as_a_pytest_suite(block, tmp_path)
        return
    like_a_checkout(tmp_path)
    monkeypatch.chdir(tmp_path)
    with emulator_at_the_default_address(monkeypatch, block.option("cell")):
        namespace: dict[str, Any] = {"__name__": "__main__"}
        try:
            exec(code, namespace)
        except BaseException as exc:  # SystemExit too: a snippet must not exit
            out = capsys.readouterr()
            pytest.fail(f"{block.id} raised {exc!r}\n--- output:\n{out.out}{out.err}")
    if block.output is not None:
        assert capsys.readouterr().out == block.output, f"{block.id}: not what the page shows"


def _run_as_a_pytest_suite(block: Block, tmp_path: Path) -> None:
    """A block of test functions (``python pytest``): run them as a user's suite."""
    (tmp_path / "test_doc_snippet.py").write_text(block.code, encoding="utf-8")
    installed = any(
        ep.value == "mmkuka._pytest_plugin"
        for ep in importlib.metadata.entry_points(group="pytest11")
    )
    plugin = [] if installed else ["-p", "mmkuka._pytest_plugin"]
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *plugin,
         "test_doc_snippet.py"],
        cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT_S, check=False,
    )  # fmt: skip
    assert done.returncode == 0, f"{block.id}:\n{done.stdout}{done.stderr}"
    assert " passed" in done.stdout and "failed" not in done.stdout, done.stdout


# Runs in each shell line's Python (before mmkuka is imported): the same redirect, and
# the suite's rule that nothing connects beyond loopback.
SITECUSTOMIZE = textwrap.dedent(
    """
    import ipaddress, os, socket

    _to = int(os.environ["MMKUKA_SNIPPET_EMULATOR_PORT"])
    _connect, _connect_ex = socket.socket.connect, socket.socket.connect_ex

    def _where(address):
        if isinstance(address, tuple) and len(address) >= 2:  # AF_INET, AF_INET6
            host = str(address[0]).split("%", 1)[0]
            if not ipaddress.ip_address(host).is_loopback:
                raise ConnectionRefusedError(f"snippet test: {host} is beyond loopback")
            if tuple(address[:2]) == ("127.0.0.1", 4000):
                return ("127.0.0.1", _to)
        return address

    socket.socket.connect = lambda s, a: _connect(s, _where(a))
    socket.socket.connect_ex = lambda s, a: _connect_ex(s, _where(a))
    """
)


def _mmkuka_on_path() -> str:
    here = Path(sys.executable).parent
    if not (here / "mmkuka").exists():
        pytest.skip(f"no mmkuka console script beside {sys.executable} (not installed)")
    return os.pathsep.join([str(here), os.environ.get("PATH", "")])


@pytest.mark.slow
@pytest.mark.parametrize("block", SHELL, ids=[b.id for b in SHELL])
def test_shell_block_mmkuka_lines_run(
    block: Block, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    site = tmp_path / "_site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE, encoding="utf-8")
    work = tmp_path / "work"
    work.mkdir()
    like_a_checkout(work)
    path = _mmkuka_on_path()
    ran = 0
    with emulator_at_the_default_address(monkeypatch, block.option("cell")) as emulator:
        env = dict(
            os.environ,
            PATH=path,
            PYTHONPATH=str(site),
            MMKUKA_SNIPPET_EMULATOR_PORT=str(emulator.port),
            COLUMNS="100",
        )
        for command in commands(block):
            if command.skip is not None:
                continue
            done = subprocess.run(
                ["bash", "-c", command.text],
                cwd=work, env=env, capture_output=True, text=True, timeout=TIMEOUT_S,
                stdin=subprocess.DEVNULL, check=False,
            )  # fmt: skip
            ran += 1
            assert done.returncode == command.exit_status, (
                f"{block.id}: {command.text!r} exited {done.returncode}, expected "
                f"{command.exit_status}\n--- stdout:\n{done.stdout}--- stderr:\n{done.stderr}"
            )
            assert "Traceback" not in done.stderr, f"{block.id}: {command.text!r}\n{done.stderr}"
    if ran == 0:
        pytest.skip(
            "; ".join(
                sorted({f"{c.text.split('#')[0].strip()}: {c.skip}" for c in commands(block)})
            )
        )


@pytest.mark.parametrize("block", DATA, ids=[b.id for b in DATA])
def test_data_block_parses(block: Block) -> None:
    if block.language == "toml":
        tomllib.loads(block.code)
    else:
        json.loads(block.code)


def test_the_rules_find_the_blocks() -> None:
    """The README has Python blocks that run and a shell block with the demo."""
    readme = [b for b in PYTHON if b.path.name == "README.md"]
    assert len(readme) >= 2
    demo = [c for b in SHELL if b.path.name == "README.md" for c in commands(b)]
    assert any(c.text.startswith("mmkuka demo") and c.skip is None for c in demo)
