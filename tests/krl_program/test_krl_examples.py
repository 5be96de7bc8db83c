"""The KRL teaching programs (examples/krl/*.src) put on the wire what the Python
examples of the same scenario put there.

Each Python example is run in this process with ``--host 127.0.0.1 --port P``
against an emulator of its own; each KRL program runs against another, fresh one;
the request lines the two emulators received are compared.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator
from types import ModuleType

import attrs
import pytest
from krl_testing import EXAMPLES, KRL_EXAMPLES, ROOT, TEACHING_CELL

from mmkuka.emulator import Cell, Emulator, load_cell
from mmkuka.krl_program import Outcome, run

# The teaching cell without its reply delays (50 ms per feature): they show overlap in
# multi_robot.py, and change nothing on the wire.
QUICK_CELL: Cell = attrs.evolve(load_cell(TEACHING_CELL), delays={})

# KRL program -> (Python example, its extra arguments, the emulator's cell)
TWINS: dict[str, tuple[str, tuple[str, ...], Cell | None]] = {
    "single_part.src": ("single_part.py", (), QUICK_CELL),
    "late_serial_number.src": ("late_serial_number.py", (), QUICK_CELL),
    "continuous_mode.src": ("continuous_mode.py", (), QUICK_CELL),
    "switch_project.src": ("switch_project.py", (), QUICK_CELL),
    "error_handling.src": ("error_handling.py", (), QUICK_CELL),
    "calibration.src": ("calibration.py", ("--wait", "0"), None),
    "several_parts.src": ("multi_robot.py", (), QUICK_CELL),
}


def load_example(name: str, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    monkeypatch.syspath_prepend(str(EXAMPLES))  # the examples import their _common
    spec = importlib.util.spec_from_file_location(f"example_{name[:-3]}", EXAMPLES / name)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def python_requests(
    name: str, args: tuple[str, ...], cell: Cell | None, monkeypatch: pytest.MonkeyPatch
) -> tuple[list[bytes], int]:
    module = load_example(name, monkeypatch)
    if name == "error_handling.py":
        monkeypatch.setattr(module, "TIME_OUT", 0.2)  # its "server is down" case: 0.2 s
    with Emulator(cell=cell) as emulator:
        status = module.main(["--host", "127.0.0.1", "--port", str(emulator.port), *args])
        return [e.request for e in emulator.exchanges], status


def krl_requests(program: str, cell: Cell | None, **kwargs: object) -> tuple[list[bytes], Outcome]:
    with Emulator(cell=cell) as emulator:
        result = run(KRL_EXAMPLES / program, host=emulator.host, port=emulator.port, sleep=None,
                     **kwargs)  # type: ignore[arg-type]  # fmt: skip
        assert result.error is None, result.error
        return [e.request for e in emulator.exchanges], result.outcome


@pytest.fixture(autouse=True)
def _quiet(capsys: pytest.CaptureFixture[str]) -> Iterator[None]:
    yield
    capsys.readouterr()  # the Python examples print a lot; not what is compared here


@pytest.mark.parametrize("program", sorted(set(TWINS) - {"several_parts.src"}))
def test_the_krl_program_sends_what_the_python_example_sends(
    program: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    script, args, cell = TWINS[program]
    expected, status = python_requests(script, args, cell, monkeypatch)
    assert status == 0
    if program == "error_handling.src":
        # A hand-made line sent on a raw socket: a KRL program cannot send it (mmkuka
        # refuses Index_Num 0 before sending; see the comment in the program).
        expected.remove(b"802,1,0")
    seen, outcome = krl_requests(program, cell)
    assert outcome is Outcome.END
    assert seen == expected
    assert len(seen) >= 5


def test_several_parts_sends_what_the_three_robots_send(monkeypatch: pytest.MonkeyPatch) -> None:
    expected, status = python_requests("multi_robot.py", (), QUICK_CELL, monkeypatch)
    assert status == 0
    seen, outcome = krl_requests("several_parts.src", QUICK_CELL)
    assert outcome is Outcome.END
    # The robots run in parallel threads; one controller measures the parts in turn.
    # The project switch comes first in both; each part's own lines are in the same order.
    assert seen[0] == expected[0] == b"800,4,1"
    for part in (b"4", b"5", b"6"):
        mine = [r for r in seen if r.split(b",")[1] == part]
        assert mine == [r for r in expected if r.split(b",")[1] == part]
    assert sorted(seen) == sorted(expected) and len(seen) == 14


def test_the_round_limit_cuts_the_series_short_in_both(monkeypatch: pytest.MonkeyPatch) -> None:
    expected, status = python_requests("continuous_mode.py", ("--max-rounds", "2"), QUICK_CELL,
                                       monkeypatch)  # fmt: skip
    assert status == 1
    seen, outcome = krl_requests("continuous_mode.src", QUICK_CELL, settings=["Max_Rounds=2"])
    assert outcome is Outcome.HALT  # "the server still asks for more rounds"
    assert seen == expected and seen.count(b"803,3") == 2


def test_retries_on_minus_99_resend_the_same_line() -> None:
    with Emulator(cell=QUICK_CELL) as emulator:
        emulator.inject("MSR_Start_Measure", "close", count=1)
        result = run(KRL_EXAMPLES / "error_handling.src", host=emulator.host, port=emulator.port,
                     sleep=None)  # fmt: skip
        requests = [e.request for e in emulator.exchanges]
    assert result.outcome is Outcome.END, result.reason
    # The first 801 (part 42) met the closed connection (-99) and was sent again.
    assert requests[2:4] == [b"801,42,zcl,E0001,1,0,0,0,0,0,0,0,0"] * 2
    texts = [m.text for m in result.messages]
    retry = texts.index("communication error (-99): retrying")
    assert texts[retry + 1] == "8004 part not found: the part ID is not in the active project"


def test_every_krl_example_has_its_twin_and_is_in_the_side_by_side_page() -> None:
    programs = {p.name for p in KRL_EXAMPLES.glob("*.src")}
    assert programs == set(TWINS)
    page = (ROOT / "docs" / "krl-side-by-side.md").read_text(encoding="utf-8")
    for program, (script, _, _) in TWINS.items():
        assert f"`examples/krl/{program}`" in page, program
        assert f"`examples/{script}`" in page, script
