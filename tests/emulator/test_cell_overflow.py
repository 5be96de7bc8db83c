"""Cell values whose arithmetic would overflow are refused when the cell is loaded.

Before: ``nominal = 1.7e308`` with ``deviation = 1.7e308`` loaded; 803 then judged the
part with ``value = inf``, the history file could not store it, the connection was
dropped (-99 on the robot) while the task was closed in memory: robot and history
disagreed. Now every number of an item must lie within +-``MAX_ITEM_VALUE``, so that
``nominal + deviation`` (or a random draw) is always a finite number the history stores.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from netutil import ask

from mmkuka._errors import ConfigError
from mmkuka.emulator import Emulator, cell_from_mapping, load_cell
from mmkuka.emulator._cell import MAX_ITEM_VALUE

HOST = "127.0.0.1"


def item(**values: Any) -> dict[str, Any]:
    base: dict[str, Any] = {"name": "d", "nominal": 1.0, "tol1": 0.1, "tol2": 0.2, "tol3": 0.3}
    base.update(values)
    return base


def cell_with(entry: dict[str, Any]) -> dict[str, Any]:
    return {"parts": {"1": {"features": {"1": {"items": [entry]}}}}}


@pytest.mark.parametrize(
    ("values", "key"),
    [
        ({"nominal": 1.7e308, "deviation": 1.7e308}, "nominal"),
        ({"nominal": 1.0, "deviation": 1.7e308}, "deviation"),
        ({"nominal": -1.7e308}, "nominal"),
        ({"nominal": 1.0, "random": {"sigma": 1e308}}, "random.sigma"),
        ({"nominal": 1.0, "random": {"sigma": 1.0, "mean": 1.7e308}}, "random.mean"),
        ({"tol1": 0.1, "tol2": 0.2, "tol3": 1e300}, "tol3"),
    ],
)
def test_an_item_value_beyond_the_limit_is_refused_at_load(
    tmp_path: Path, values: dict[str, Any], key: str
) -> None:
    with pytest.raises(ConfigError) as excinfo:
        cell_from_mapping(cell_with(item(**values)), source="big.toml")
    message = str(excinfo.value)
    assert message.startswith("big.toml: [parts.1].features.1 items[0]"), message
    assert key in message and "1e+12" in message


def test_the_toml_file_of_the_issue_is_refused_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "overflow.toml"
    path.write_text(
        "[parts.1.features.1]\n[[parts.1.features.1.items]]\n"
        'name = "x"\nnominal = 1.7e308\ndeviation = 1.7e308\ntol1 = 1\ntol2 = 2\ntol3 = 3\n'
    )
    with pytest.raises(ConfigError, match=r"overflow\.toml: .*nominal"):
        load_cell(path)
    with pytest.raises(ConfigError, match=r"overflow\.toml"):
        Emulator(path)


@pytest.mark.parametrize(
    "values",
    [
        {"nominal": MAX_ITEM_VALUE, "deviation": MAX_ITEM_VALUE},
        {"nominal": -MAX_ITEM_VALUE, "deviation": -MAX_ITEM_VALUE},
        {"nominal": MAX_ITEM_VALUE, "random": {"sigma": MAX_ITEM_VALUE, "mean": MAX_ITEM_VALUE}},
    ],
    ids=["fixed-max", "fixed-min", "random-max"],
)
def test_at_the_limit_the_robot_and_the_history_file_agree(
    tmp_path: Path, values: dict[str, Any]
) -> None:
    cell = cell_from_mapping(cell_with(item(**values)), source="edge.toml")
    history = tmp_path / "history.jsonl"
    with Emulator(cell, host=HOST, history_file=history) as emulator:
        assert ask(emulator.port, b"801,1,edge,SN1,1,0,0,0,0,0,0,0,0") == b"801,8100,0"
        assert ask(emulator.port, b"802,1,1") == b"802,8101"
        reply = ask(emulator.port, b"803,1")
        assert reply.startswith(b"803,8102,")
        assert ask(emulator.port, b"805,1,SN1") == b"805,8104"
    lines = history.read_text().splitlines()
    assert len(lines) == 1
    saved = json.loads(lines[0])
    judge, fc1, fc2, fc3 = (int(v) for v in reply.split(b",")[2:])
    assert (saved["judge"], saved["failed_count"]) == (judge, [fc1, fc2, fc3])
    assert all(abs(i["value"]) < float("inf") for i in saved["items"])
