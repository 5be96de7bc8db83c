"""docs/real-cell-workflow.md is true: its commands are run and their output compared.

Every ``$ `` line of the page's ``console`` blocks is run, in order, in a scratch copy
of examples/real_cell (so ``-o cell.toml`` writes there), and what it prints
(stdout, then stderr) must be the lines the page shows under it. ``...`` on a line of
its own stands for any lines; ``[exit status N]`` is the exit status; ``^C`` is the
interrupt the page's reader types. The one long-running command, ``mmkuka emulator``,
is started in the background on a free port (the page says 4000; the port it got is
put in its place, in its output and in the command that connects to it), the next
block runs against it, then it gets SIGINT and its output is compared.

Also: the learned profile the page shows is the one committed as
examples/real_cell/learned.toml, and make_capture.py remakes the committed capture.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGE = ROOT / "docs" / "real-cell-workflow.md"
EXAMPLE = ROOT / "examples" / "real_cell"
TIMEOUT_S = 60
DOC_PORT = "4000"

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")


def env() -> dict[str, str]:
    out = dict(os.environ)
    out["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), out.get("PYTHONPATH")) if p)
    return out


def argv(command: str) -> list[str]:
    words = shlex.split(command)
    if words[0] == "mmkuka":
        return [sys.executable, "-m", "mmkuka", *words[1:]]
    assert words[0] == "python", command
    return [sys.executable, *words[1:]]


def blocks(text: str, kind: str) -> list[list[str]]:
    return [b.split("\n")[:-1] for b in re.findall(rf"```{kind}\n(.*?)```", text, re.S)]


def commands(block: list[str]) -> list[tuple[str, list[str]]]:
    """``(command, expected output lines)`` of a console block."""
    out: list[tuple[str, list[str]]] = []
    for line in block:
        if line.startswith("$ "):
            out.append((line[2:], []))
        else:
            assert out, f"output before any command: {line!r}"
            out[-1][1].append(line)
    return out


def split_status(expected: list[str]) -> tuple[list[str], int]:
    if expected and (match := re.fullmatch(r"\[exit status (\d+)\]", expected[-1])):
        return expected[:-1], int(match.group(1))
    return expected, 0


def assert_lines(got: list[str], expected: list[str], what: str) -> None:
    """``expected`` with ``...`` lines standing for any run of lines."""
    pattern = "\n".join(".*?" if line == "..." else re.escape(line) for line in expected)
    joined = "\n".join(got)
    assert re.fullmatch(pattern.replace("\n.*?\n", "\n(?:.*\n)*?"), joined, re.S), (
        f"{what}: output differs from the page\n--- page\n"
        + "\n".join(expected)
        + "\n--- got\n"
        + joined
    )


def run(command: str, cwd: Path) -> tuple[list[str], int]:
    done = subprocess.run(argv(command), cwd=cwd, env=env(), capture_output=True, text=True,
                          timeout=TIMEOUT_S, check=False)  # fmt: skip
    assert "Traceback" not in done.stderr, done.stderr
    return (done.stdout + done.stderr).splitlines(), done.returncode


@pytest.fixture
def scratch(tmp_path: Path) -> Path:
    shutil.copytree(EXAMPLE, tmp_path / "examples" / "real_cell",
                    ignore=shutil.ignore_patterns("__pycache__"))  # fmt: skip
    return tmp_path


def test_every_command_of_the_page_prints_what_the_page_shows(scratch: Path) -> None:
    page = PAGE.read_text()
    ran = 0
    emulator: tuple[subprocess.Popen[str], str, list[str]] | None = None
    for block in blocks(page, "console"):
        for command, shown in commands(block):
            expected, status = split_status(shown)
            if command.startswith("mmkuka emulator"):
                assert emulator is None
                emulator = start_emulator(command, scratch, expected)
                ran += 1
                continue
            if emulator is not None:
                command = command.replace(f"--port {DOC_PORT}", f"--port {emulator[1]}")
            got, code = run(command, scratch)
            assert_lines(got, expected, command)
            assert code == status, (command, code)
            ran += 1
        if emulator is not None and not block[0].startswith("$ mmkuka emulator"):
            stop_emulator(*emulator)
            emulator = None
    assert emulator is None
    assert ran == 6
    # The profile the page learned is the committed one, and holds the excerpt shown.
    learned = (scratch / "cell.toml").read_text()
    assert learned == (EXAMPLE / "learned.toml").read_text()
    [excerpt] = blocks(page, "toml")
    assert "\n".join(excerpt) + "\n" in learned


def start_emulator(
    command: str, cwd: Path, expected: list[str]
) -> tuple[subprocess.Popen[str], str, list[str]]:
    proc = subprocess.Popen(argv(command.replace(f"--port {DOC_PORT}", "--port 0")), cwd=cwd,
                            env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    assert proc.stdout is not None
    head = [proc.stdout.readline().rstrip("\n") for _ in range(3)]  # listening, cell, replay
    match = re.fullmatch(r"mmkuka emulator listening on 127\.0\.0\.1:(\d+)", head[0])
    if match is None:
        proc.kill()
        pytest.fail(f"the emulator did not start: {head} {proc.communicate(timeout=10)}")
    return proc, match.group(1), [*head, *expected]


def stop_emulator(proc: subprocess.Popen[str], port: str, expected: list[str]) -> None:
    head, shown = expected[:3], expected[3:]
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err
    # The page shows the standard loop; with mmkuka[fast] installed the emulator says
    # uvloop (its only difference here).
    got = [line.replace("event loop: uvloop;", "event loop: asyncio;")
           for line in (*head, *out.splitlines())]  # fmt: skip
    page = [line.replace(f"127.0.0.1:{DOC_PORT}", f"127.0.0.1:{port}") for line in shown]
    assert_lines(got, [line for line in page if line != "^C"], "mmkuka emulator")


def records(path: Path) -> list[tuple[str, str, str]]:
    """The request and reply records: the connection events' order is the threads'."""
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    return [(r["dir"], r["raw"], str(r["conn"])) for r in rows if r["dir"] in ("request", "reply")]


def test_make_capture_remakes_the_committed_capture(scratch: Path) -> None:
    # Same records, bytes and connections; only times, ports and event order may differ.
    got, code = run("python examples/real_cell/make_capture.py --output again.jsonl", scratch)
    assert code == 0, got
    assert got[-1] == "wrote again.jsonl"
    assert records(scratch / "again.jsonl") == records(EXAMPLE / "capture.jsonl")
