"""The teaching examples: each one runs, and prints the lines it exists to teach.

Every example is run as a user runs it (``python examples/NAME.py``, a subprocess),
first with its own in-process emulator, then with ``--host 127.0.0.1 --port P``
against an emulator this test starts. ``docs/krl-side-by-side.md`` is checked against the
library: its Python program is run and every request and reply line of its table
must be what crossed the wire. Nothing connects anywhere but 127.0.0.1.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

from mmkuka.emulator import Emulator
from mmkuka.protocol import DEFAULT_PROFILE

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
CELL = "teaching"  # the bundled cell the examples are written against
SIDE_BY_SIDE = ROOT / "docs" / "krl-side-by-side.md"
TIMEOUT_S = 60


def run(script: str, *args: str) -> subprocess.CompletedProcess[str]:
    """Run ``examples/<script>`` with this interpreter, the checkout importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )


def assert_in_order(out: str, expected: Sequence[str]) -> None:
    """Each text occurs in ``out``, after the previous one."""
    position = 0
    for text in expected:
        found = out.find(text, position)
        assert found != -1, f"{text!r} missing (or out of order) in:\n{out}"
        position = found + len(text)


# (script, extra arguments, exit status, key lines in the order they must appear)
IN_PROCESS: list[tuple[str, tuple[str, ...], int, list[str]]] = [
    (
        "single_part.py",
        (),
        0,
        [
            "in-process emulator on 127.0.0.1:",
            "MSR_SW_PROJ          -> '800,1,1\\r\\n'",
            "<- '800,8105'",
            "MSR_Start_Measure    -> '801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\\r\\n'",
            "MSR_Continuous_Mode = 0, MSR_Status = 8100",
            "-> '802,1,1\\r\\n'",
            "-> '802,1,2\\r\\n'",
            "-> '802,1,3\\r\\n'",
            "MSR_End_Measure      -> '803,1\\r\\n'",
            "<- '803,8102,0,2,1,0'",
            "Judge = 0, Failed_Count[1..3] = [2, 1, 0], MSR_Status = 8102",
            "feature 3 position  deviation -0.150  beyond tol1, tol2",
            "Judgement: part 1 Judge = 0 (NG -> reject station); "
            "Failed_Count[1] = 2, [2] = 1, [3] = 0",
        ],
    ),
    (
        "late_serial_number.py",
        (),
        0,
        [
            "-> '801,1,zcl,,1,0,0,0,0,0,0,0,0\\r\\n'",
            "<- '801,8100,0'",
            "-> '802,1,1\\r\\n'",
            "(barcode reader: 'ert')",
            "MSR_Set_Piece_Info   -> '804,1,ert\\r\\n'",
            "<- '804,8103'",
            "-> '802,1,3\\r\\n'",
            "<- '803,8102,0,2,1,0'",
            "MSR_View_Piece_Data  -> '805,1,ert\\r\\n'",
            "<- '805,8104'",
            "-> '805,1,NOSUCH1\\r\\n'",
            "MSR_Status = 8004 (part not found)",
            "emulator: part 1 stored with SN 'ert' (Judge 0); main view: SN 'ert'",
            "late serial number 'ert': set by 804 mid-measurement, viewed by 805",
        ],
    ),
    (
        "continuous_mode.py",
        (),
        0,
        [
            "--- round 1",
            "<- '801,8100,1'",
            "MSR_Continuous_Mode was 1: back to MSR_Start_Measure",
            "--- round 2",
            "<- '801,8100,1'",
            "--- round 3",
            "<- '801,8100,0'",
            "MSR_Continuous_Mode was 0: that was the last round",
            "round  Continuous_Mode  Judge  Failed_Count[1..3]  MSR_Status",
            "    1                1      1  [0, 0, 0]                 8102",
            "    2                1      0  [1, 0, 0]                 8102",
            "    3                0      1  [0, 0, 0]                 8102",
            "3 round(s) measured, 1 NG",
            "feature 1 height",
            "range",
        ],
    ),
    (
        "continuous_mode.py",
        ("--max-rounds", "2"),
        1,
        [
            "--- round 2",
            "STOPPED: --max-rounds 2 reached; the server still asks for more rounds",
            "2 round(s) measured, 1 NG",
        ],
    ),
    (
        "switch_project.py",
        (),
        0,
        [
            "-> '801,2,housing,H0001,1,0,0,0,0,0,0,0,0\\r\\n'",
            "<- '801,8004'",
            "MSR_SW_PROJ          -> '800,2,2\\r\\n'",
            "<- '801,8100,0'",
            "<- '802,8101'",
            "-> '802,2,3\\r\\n'",
            "<- '802,8006'",
            "<- '803,8102,1,0,0,0'",
            "<- '803,8005'",
            "aborted=True, reason 'project switched'",
            "-> '800,1,9\\r\\n'",
            "<- '800,8003'",
            "(emulator: active project 1)",
            "every status as expected: 8105, 8004, 8105, 8100, 8101, 8006, 8102, "
            "8100, 8105, 8005, 8003",
        ],
    ),
    (
        "error_handling.py",
        (),
        0,
        [
            "MSR_Measure_Feature(1, 0) refused before sending: "
            "MSR_Measure_Feature.Index_Num=0 is invalid",
            "raw socket           -> '802,1,0\\r\\n'",
            "<- '802,8002'",
            "<- '800,8003'",
            "<- '801,8004'",
            "<- '802,8006'",
            "<- '802,8007'",
            "<- '802,8005'",
            "<- '801,8021'",
            "<- (no reply)",
            "MSR_Status = -99",
            "last_error = ReplyTimeout:",
            "(a ConnectionError: True, a TimeoutError: True)",
            "last_error = CommunicationError: MSR_Start_Measure: 127.0.0.1:",
            "closed the connection before replying",
            "<- '802,8100,0'",
            "last_error = RemoteProtocolError:",
            "but the server did act on it: open tasks for parts [1]",
            "--- -99: the server is down",
            "MSR_Continuous_Mode = 0, MSR_Status = -99",
            "last_error = ConnectError: MSR_Start_Measure: connect to 127.0.0.1:",
            "summary",
            "    8002  8002  raw 802,1,0",
            "    8003  8003  MSR_SW_PROJ(1, 9)",
            "    8004  8004  MSR_Start_Measure(42, ...)",
            "    8006  8006  MSR_Measure_Feature(1, 99)",
            "    8007  8007  MSR_Measure_Feature(1, 7)",
            "    8005  8005  802 after 803",
            "    8021  8021  fault status=8021",
            "     -99   -99  fault no_reply",
            "     -99   -99  fault close",
            "     -99   -99  fault wrong_echo",
            "     -99   -99  server down",
            "11 of 11 status codes as expected",
        ],
    ),
    (
        "multi_robot.py",
        (),
        0,
        [
            "MSR_SW_PROJ(4, 1) -> MSR_Status 8105",
            "part  Piece_Name  Piece_SN  Judge  Failed_Count[1..3]  MSR_Status  seconds",
            "   4  door        D0001         1  [0, 0, 0]                 8102",
            "   5  hood        H0001         0  [1, 0, 0]                 8102",
            "   6  fender      F0001         1  [0, 0, 0]                 8102",
            "3 robots in parallel:",
            "emulator: parts [4, 5, 6] judged; 14 requests on 14 connections",
        ],
    ),
    (
        "async_cell.py",
        (),
        0,
        [
            "MSR_SW_PROJ(4, 1) -> MSR_Status 8105",
            "part  Piece_Name  Piece_SN  Judge  Failed_Count[1..3]  MSR_Status  seconds",
            "   4  door        D0001         1  [0, 0, 0]                 8102",
            "   5  hood        H0001         0  [1, 0, 0]                 8102",
            "   6  fender      F0001         1  [0, 0, 0]                 8102",
            "calibration: TOP_Status 7101 (calibration pose delivered / calibration finished) "
            "after 12 point(s), 13 move(s) of the async robot",
            "4 robots on one event loop:",
            "emulator: parts [4, 5, 6] judged; 27 requests on 15 connections",
        ],
    ),
    (
        "calibration.py",
        ("--wait", "0"),
        0,
        [
            "MM_Calib(2,1,0,0) against 127.0.0.1:",
            "point  1: PTP to",
            "point 12: PTP to",
            "end pose : PTP to",
            "TOP_Status = 7101 (calibration pose delivered / calibration finished)",
            "emulator recorded 12 reached point(s), 0 failure(s); reported == handed out: True",
            "13 exchange(s) on 1 connection(s); the first:",
            "  -> 701,0,800.000000,0.000000,1000.000000,",
            "  <- 701,7101,0,",
        ],
    ),
]


@pytest.mark.parametrize(
    ("script", "args", "exit_status", "expected"),
    IN_PROCESS,
    ids=[f"{s}{' ' + ' '.join(a) if a else ''}" for s, a, _, _ in IN_PROCESS],
)
@pytest.mark.slow
def test_example_in_process(
    script: str, args: tuple[str, ...], exit_status: int, expected: list[str]
) -> None:
    done = run(script, *args)
    assert done.returncode == exit_status, done.stdout + done.stderr
    assert done.stderr == ""
    assert_in_order(done.stdout, expected)


# Not examples: modules the examples import, with nothing of their own to run.
# _common.py is the plumbing every example shares (options, server, show, halt_unless);
# each run above goes through it.
NOT_RUNNABLE = {"_common.py"}


def test_every_example_is_tested() -> None:
    files = {p.name for p in EXAMPLES.glob("*.py")}
    assert files >= NOT_RUNNABLE  # the exclusion names files that exist, nothing stale
    assert files - NOT_RUNNABLE == {s for s, _, _, _ in IN_PROCESS}


@pytest.fixture
def server() -> Iterator[Emulator]:
    """The emulator a user would start with ``mmkuka emulator --cell teaching``."""
    with Emulator(cell=CELL, host="127.0.0.1", port=0) as emulator:
        yield emulator


@pytest.mark.slow
def test_examples_against_a_running_server(server: Emulator) -> None:
    """One server, the examples in turn (as a user would run them), via --host/--port."""
    where = ("--host", "127.0.0.1", "--port", str(server.port))

    done = run("single_part.py", *where)
    assert done.returncode == 0, done.stdout + done.stderr
    assert_in_order(
        done.stdout,
        [f"server 127.0.0.1:{server.port}", "<- '803,8102,0,2,1,0'", "Judgement: part 1 Judge = 0"],
    )
    assert "in-process" not in done.stdout
    record = server.history[-1]
    assert (record.part_id, record.name, record.sn, record.judge) == (1, "zcl", "ABC", 0)
    assert record.customs == (10, 20, 30, 40, 50, 60, 70, 80)

    done = run("late_serial_number.py", *where)
    assert done.returncode == 0, done.stdout + done.stderr
    assert_in_order(done.stdout, ["<- '804,8103'", "<- '805,8104'", "<- '805,8004'"])
    assert server.main_view is not None and server.main_view.sn == "ert"

    done = run("switch_project.py", *where)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "every status as expected" in done.stdout
    assert server.active_project == 1

    # Continuous mode on a shared server: its three rounds land in the server's history.
    done = run("continuous_mode.py", *where)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3 round(s) measured" in done.stdout
    assert [r.round for r in server.history if r.part_id == 3] == [1, 2, 3]

    done = run("multi_robot.py", *where)
    assert done.returncode == 0, done.stdout + done.stderr
    assert {r.part_id for r in server.history} >= {4, 5, 6}

    done = run("async_cell.py", *where)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "calibration: TOP_Status 7101" in done.stdout
    assert_in_order(done.stdout, ["[robot 4] MSR_End_Measure(4) -> Judge 1", "4 robots on one"])
    assert "in-process" not in done.stdout

    done = run("error_handling.py", *where)
    assert done.returncode == 0, done.stdout + done.stderr
    assert_in_order(
        done.stdout,
        [
            "<- '802,8002'",
            "<- '800,8003'",
            "<- '801,8004'",
            "<- '802,8006'",
            "<- '802,8007'",
            "<- '802,8005'",
            "--- 8021 and -99 from a misbehaving server: skipped",
            "last_error = ConnectError: MSR_Start_Measure: connect to 127.0.0.1:",
            "7 of 7 status codes as expected",
        ],
    )
    assert server.running  # "the server is down" used another port, not this server

    done = run("calibration.py", *where, "--wait", "0")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "TOP_Status = 7101" in done.stdout
    assert len(server.calibration.reported) == 12


@pytest.mark.parametrize("script", ["single_part.py", "multi_robot.py"])
@pytest.mark.slow
def test_a_minus_99_prints_last_error(script: str) -> None:
    with socket.socket() as holder:  # bound, never listening: every connect is refused
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        done = run(script, "--port", str(port))
    assert done.returncode == 1, done.stdout + done.stderr
    assert "MSR_Status -99" in done.stdout or "MSR_Status = -99" in done.stdout
    expected = f"last_error = ConnectError: MSR_SW_PROJ: connect to 127.0.0.1:{port} failed"
    assert expected in done.stdout


# -- docs/krl-side-by-side.md ----------------------------------------------------------

# The seed's KRL call examples: the document must show each one, exactly.
SEED_CALLS = [
    'MM_Init_Socket("XML_Kuka_MSR",20,30,60)',
    "MSR_SW_PROJ(1,1,MSR_Status)",
    'MSR_Start_Measure(1,"zcl","ABC",2,10,20,30,40,50,60,70,80,MSR_Continuous_Mode,MSR_Status)',
    "MSR_Measure_Feature(1,1,MSR_Status)",
    "MSR_End_Measure(1,Judge,Failed_Count[],MSR_Status)",
    'MSR_Set_Piece_Info(1,"ert",MSR_Status)',
    'MSR_View_Piece_Data(1,"ert",MSR_Status)',
    "MM_Calib(2,1,2,0,TOP_Status)",
]


def _table_rows(markdown: str) -> list[list[str]]:
    """The cells of the first table under "## Line by line" (header and rule skipped)."""
    section = markdown.split("## Line by line", 1)[1]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    table: list[list[str]] = []
    for line in rows:
        if table and not line.startswith("| `"):
            break  # the end of the first table
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        if cells[0].startswith("`"):
            table.append(cells)
    return table


def _code(cell: str) -> str:
    match = re.fullmatch(r"`([^`]*)`", cell)
    assert match, f"not a single code span: {cell!r}"
    return match.group(1)


def test_side_by_side_shows_every_seed_call() -> None:
    rows = _table_rows(SIDE_BY_SIDE.read_text(encoding="utf-8"))
    assert sorted(_code(r[0]) for r in rows) == sorted(SEED_CALLS)
    program = re.search(r"```text\n(DEF .*?)```", SIDE_BY_SIDE.read_text(encoding="utf-8"), re.S)
    assert program is not None
    for call in SEED_CALLS:
        assert call in program.group(1), call


def test_side_by_side_wire_lines_are_what_the_library_sends(
    server: Emulator, tmp_path: Path
) -> None:
    markdown = SIDE_BY_SIDE.read_text(encoding="utf-8")
    # The document's Python program, run as a user would, against this test's server.
    # Wait_time 2 -> 0: it is not on the wire, and 13 points x 2 s is too slow here.
    code = re.search(r"```python norun\n(.*?)```", markdown, re.S)
    assert code is not None
    program = code.group(1)
    for old, new in [
        ('HOST, PORT = "127.0.0.1", 4000', f'HOST, PORT = "127.0.0.1", {server.port}'),
        ("MM_Calib(2, 1, 2, 0)", "MM_Calib(2, 1, 0, 0)"),
    ]:
        assert program.count(old) == 1, old
        program = program.replace(old, new)
    script = tmp_path / "side_by_side.py"
    script.write_text(program, encoding="utf-8")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    done = subprocess.run(
        [sys.executable, str(script)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "TOP_Status 7101" in done.stdout

    terminator = DEFAULT_PROFILE.request_terminator.decode("ascii")
    assert terminator == "\r\n"
    seen = [
        (e.request.decode("ascii") + terminator, (e.reply or b"").decode("ascii").rstrip("\r\n"))
        for e in server.exchanges
    ]
    # The table: one request and one reply per routine, in program order.
    documented = [
        (_code(r[2]).replace("\\r\\n", "\r\n"), _code(r[3]))
        for r in _table_rows(markdown)
        if re.fullmatch(r"`8\d\d,[^`]*`", r[2])
    ]
    assert [routine for routine, *_ in _table_rows(markdown)][1] == "`MSR_SW_PROJ(1,1,MSR_Status)`"
    assert documented == seen[: len(documented)]
    # The MM_Calib block: the first two exchanges, "... ten more points ...", the last.
    block = re.search(r"```text\n(.*?)```", markdown, re.S)
    assert block is not None
    lines = [line for line in block.group(1).splitlines() if line.startswith(("-> ", "<- "))]
    pairs = [
        (lines[i][3:].replace("\\r\\n", "\r\n"), lines[i + 1][3:]) for i in range(0, len(lines), 2)
    ]
    calib = seen[len(documented) :]
    assert "ten more points" in block.group(1) and len(calib) == 2 + 10 + 1
    assert pairs == [calib[0], calib[1], calib[-1]]
