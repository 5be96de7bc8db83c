"""The emulator's strict mode: refuse calls that break the vendor's calling rules.

Off by default (a lenient Mech-Metrics, as before). On (``Emulator(strict=True)``,
``strict = true`` in the cell file, ``mmkuka emulator --strict``):

* 803 on a task in which no feature was measured answers ``803,8005`` (measurement
  task not started) and leaves the task open; nothing goes to the history;
* 805 for a part ID whose measurement task is open answers ``805,8002``; once the task
  is closed (803, or aborted) 805 answers as usual.

Exact reply bytes on 127.0.0.1; every wait bounded.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from netutil import ask, mmkuka_server

from mmkuka._errors import ConfigError
from mmkuka.emulator import Emulator, cell_from_mapping, default_cell, load_cell

HOST = "127.0.0.1"
START = b"801,1,zcl,SN1,1,0,0,0,0,0,0,0,0"
STRICT_CELL = (
    "strict = true\n[parts.1.features.1]\n[[parts.1.features.1.items]]\n"
    'name = "d"\ntol1 = 0.1\ntol2 = 0.2\ntol3 = 0.3\n'
)


def finished_part(port: int, sn: bytes = b"SN1") -> None:
    assert ask(port, START.replace(b"SN1", sn)) == b"801,8100,0"
    assert ask(port, b"802,1,1") == b"802,8101"
    assert ask(port, b"803,1") == b"803,8102,1,0,0,0"


# -- the default stays lenient -----------------------------------------------------------


def test_default_is_lenient_803_with_nothing_measured_judges_ok() -> None:
    with Emulator(host=HOST) as emulator:
        assert emulator.strict is False
        assert ask(emulator.port, START) == b"801,8100,0"
        assert ask(emulator.port, b"803,1") == b"803,8102,1,0,0,0"
        assert len(emulator.history) == 1


def test_default_is_lenient_805_during_a_measurement_answers_8104() -> None:
    with Emulator(host=HOST) as emulator:
        finished_part(emulator.port)
        assert ask(emulator.port, START.replace(b"SN1", b"SN2")) == b"801,8100,0"
        assert ask(emulator.port, b"805,1,SN1") == b"805,8104"


# -- strict: 803 with nothing measured ---------------------------------------------------


def test_strict_803_with_no_feature_measured_answers_8005_and_keeps_the_task() -> None:
    with Emulator(host=HOST, strict=True) as emulator:
        assert emulator.strict is True
        assert ask(emulator.port, START) == b"801,8100,0"
        assert ask(emulator.port, b"803,1") == b"803,8005"
        assert emulator.history == []  # nothing judged, nothing stored
        assert list(emulator.open_tasks) == [1]  # the robot may still measure
        assert ask(emulator.port, b"802,1,1") == b"802,8101"
        assert ask(emulator.port, b"803,1") == b"803,8102,1,0,0,0"
        assert [r.judge for r in emulator.history] == [1]


def test_strict_803_after_only_failing_802s_answers_8005() -> None:
    # A feature whose 802 answers an error status measured nothing.
    cell = cell_from_mapping(
        {"parts": {"1": {"features": {"1": {"status": 8007, "items": [
            {"name": "d", "tol1": 0.1, "tol2": 0.2, "tol3": 0.3}]}}}}},
        source="failing.toml",
    )  # fmt: skip
    with Emulator(cell, host=HOST, strict=True) as emulator:
        assert ask(emulator.port, START) == b"801,8100,0"
        assert ask(emulator.port, b"802,1,1") == b"802,8007"
        assert ask(emulator.port, b"803,1") == b"803,8005"


def test_strict_803_without_a_task_still_answers_8005() -> None:
    with Emulator(host=HOST, strict=True) as emulator:
        assert ask(emulator.port, b"803,1") == b"803,8005"


# -- strict: 805 while a measurement is in progress --------------------------------------


def test_strict_805_while_the_part_is_being_measured_answers_8002() -> None:
    with Emulator(host=HOST, strict=True) as emulator:
        finished_part(emulator.port)
        assert ask(emulator.port, b"805,1,SN1") == b"805,8104"  # nothing in progress
        assert ask(emulator.port, START.replace(b"SN1", b"SN2")) == b"801,8100,0"
        assert ask(emulator.port, b"805,1,SN1") == b"805,8002"
        assert ask(emulator.port, b"805,1,NOPE") == b"805,8002"  # refused before the lookup
        assert emulator.main_view is not None and emulator.main_view.sn == "SN1"
        assert ask(emulator.port, b"802,1,1") == b"802,8101"
        assert ask(emulator.port, b"803,1") == b"803,8102,1,0,0,0"
        assert ask(emulator.port, b"805,1,SN2") == b"805,8104"


def test_strict_805_for_another_part_id_is_answered() -> None:
    with Emulator(host=HOST, strict=True) as emulator:
        assert ask(emulator.port, b"801,2,other,SN9,1,0,0,0,0,0,0,0,0") == b"801,8100,0"
        assert ask(emulator.port, b"802,2,1") == b"802,8101"
        assert ask(emulator.port, b"803,2") == b"803,8102,1,0,0,0"
        assert ask(emulator.port, START) == b"801,8100,0"  # part 1 in progress
        assert ask(emulator.port, b"805,2,SN9") == b"805,8104"


# -- where it is set ---------------------------------------------------------------------


def test_strict_from_the_cell_file_and_the_python_override(tmp_path: Path) -> None:
    path = tmp_path / "strict.toml"
    path.write_text(STRICT_CELL)
    assert load_cell(path).strict is True
    assert default_cell().strict is False
    with Emulator(path, host=HOST) as emulator:
        assert emulator.strict is True
        assert ask(emulator.port, START) == b"801,8100,0"
        assert ask(emulator.port, b"803,1") == b"803,8005"
    with Emulator(path, host=HOST, strict=False) as emulator:  # the argument wins
        assert ask(emulator.port, START) == b"801,8100,0"
        assert ask(emulator.port, b"803,1") == b"803,8102,1,0,0,0"


@pytest.mark.parametrize("value", ["1", '"yes"', "[]"])
def test_strict_in_a_cell_must_be_a_boolean(tmp_path: Path, value: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(f"strict = {value}\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: strict: .* must be true or false"):
        load_cell(path)


def test_emulator_strict_must_be_a_boolean_or_none() -> None:
    with pytest.raises(ValueError, match="strict"):
        Emulator(host=HOST, strict=1)  # type: ignore[arg-type]


def test_cli_strict_flag_and_no_strict(tmp_path: Path) -> None:
    cell = tmp_path / "strict.toml"
    cell.write_text(STRICT_CELL)
    for flags, expected in (
        (["--strict"], b"803,8005"),
        (["--cell", str(cell)], b"803,8005"),
        (["--cell", str(cell), "--no-strict"], b"803,8102,1,0,0,0"),
        ([], b"803,8102,1,0,0,0"),
    ):
        with mmkuka_server("emulator", "--port", "0", *flags) as (proc, port):
            assert proc.stdout is not None
            banner = proc.stdout.readline().decode()
            assert ("; strict mode" in banner) is (expected == b"803,8005"), (flags, banner)
            assert ask(port, START) == b"801,8100,0"
            assert ask(port, b"803,1") == expected, flags
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
