"""The cell: what the emulated Mech-Metrics knows (projects, parts, features, items).

A cell is read from a TOML file (:func:`load_cell`) or built from a mapping
(:func:`cell_from_mapping`); :func:`default_cell` is the built-in one that makes
every example of the seed work. Cells that ship with mmkuka are named instead of a
path (:func:`load_cell`): ``"example"`` documents every key with comments,
``"teaching"`` is the cell of the teaching examples. In short::

    name = "my-cell"            # shown in logs
    seed = 0                    # mixed into every random deviation
    projects = [1, 2]           # Job IDs known to Mech-Metrics (800 switches between them)
    active_project = 1          # open at start; 0 = none (every command but 800 -> 8003)
    strict = false              # refuse calls that break the vendor's calling rules

    [parts.1]                   # part ID 1..99
    name = "bracket"            # optional pinned name: 801 with another name -> 8004
    rounds = 1                  # continuous mode: 801 answers 1 until the last round
    projects = [1]              # optional: the projects holding this part (default all)

    [parts.1.features.1]        # Index_Num 1..999
    name = "hole A"             # optional label
    status = 8007               # optional: 802 always answers this error status
    [[parts.1.features.1.items]]
    name = "diameter"
    nominal = 12.0
    tol1 = 0.05                 # tolerance bands, 0 < tol1 < tol2 < tol3
    tol2 = 0.10
    tol3 = 0.20
    deviation = 0.01            # fixed deviation from nominal, or:
    # random = { sigma = 0.03, mean = 0.0, seed = 7 }

    [delays]                    # seconds before each reply of a routine
    MSR_Measure_Feature = 0.2

    [[faults]]                  # see mmkuka.emulator._faults
    fault = "no_reply"
    command = "MSR_End_Measure"
    count = 1

    [calibration]               # 701 point list, see mmkuka.emulator._calibration
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import attrs

from mmkuka._checks import check_int, check_real, in_file
from mmkuka._errors import ConfigError
from mmkuka._toml import read_toml
from mmkuka.emulator._faults import Fault, fault_from_mapping
from mmkuka.protocol._fields import KRL_INT_MAX
from mmkuka.protocol.profile import COMMANDS

__all__ = [
    "MAX_ITEM_VALUE",
    "Cell",
    "Feature",
    "Item",
    "Part",
    "RandomDeviation",
    "bundled_cell_names",
    "cell_from_mapping",
    "default_cell",
    "load_cell",
]

MAX_CELL_BYTES = 4 * 1024 * 1024
"""A cell file larger than this is refused (it is untrusted input)."""

MAX_ITEM_VALUE = 1e12
"""Largest magnitude of any number of an item (nominal, deviation, tolerances, random
mean and sigma). Far beyond any real measurement, and small enough that
``nominal + deviation`` (or ``nominal + gauss(mean, sigma)``) is always finite: a cell
whose arithmetic could overflow to ``inf`` is refused at load, so the robot's reply and
the history (which stores only finite numbers) can never disagree."""

_MAX_ITEMS = 1000  # per feature; far more than a real feature, bounds memory
_MAX_ROUNDS = 1_000_000
_MAX_DELAY_S = 3600.0


@attrs.frozen
class RandomDeviation:
    """A seeded normal deviation: ``gauss(mean, sigma)``, reproducible.

    The random generator is seeded from the cell's ``seed``, this ``seed``, the part
    ID, the serial number, the feature, the item name and the continuous-mode round,
    so a rerun of the same cycle gives the same numbers.
    """

    sigma: float
    mean: float = 0.0
    seed: int = 0


@attrs.frozen
class Item:
    """One measurement item of a feature.

    Attributes:
        name: unique within the feature.
        nominal: the nominal value.
        tol1: the first tolerance band (``0 < tol1 < tol2 < tol3``); the item is
            *beyond tolerance n* when ``abs(value - nominal) > tol_n``.
        tol2: the second tolerance band.
        tol3: the third tolerance band.

    A cell file's numbers here are limited to +-:data:`MAX_ITEM_VALUE`.
        deviation: the fixed deviation from nominal (used when ``random`` is None).
        random: a seeded random deviation instead of the fixed one.
    """

    name: str
    nominal: float
    tol1: float
    tol2: float
    tol3: float
    deviation: float = 0.0
    random: RandomDeviation | None = None

    @property
    def tolerances(self) -> tuple[float, float, float]:
        """``(tol1, tol2, tol3)``."""
        return (self.tol1, self.tol2, self.tol3)


@attrs.frozen
class Feature:
    """A feature (Index_Num) of a part: the items one 802 measures.

    Attributes:
        index: the Index_Num, 1..999.
        name: a label for logs and the history.
        items: the measurement items.
        status: if set, 802 for this feature always answers this error status
            (e.g. 8007, Mech-MSR project run error) and records nothing.
    """

    index: int
    name: str
    items: tuple[Item, ...]
    status: int | None = None


@attrs.frozen
class Part:
    """A configured part ID.

    Attributes:
        part_id: 1..99, the Robot_Id / RobotID of the requests.
        name: the pinned Piece_Name, or None to accept any name.
        rounds: continuous-mode rounds (1 = single execution).
        projects: the projects that hold this part, or None for every project.
        features: Index_Num -> :class:`Feature`.
    """

    part_id: int
    name: str | None
    rounds: int
    projects: frozenset[int] | None
    features: Mapping[int, Feature]

    def in_project(self, project: int) -> bool:
        """True if the part exists in ``project``."""
        return self.projects is None or project in self.projects


@attrs.frozen
class Cell:
    """Everything the emulated Mech-Metrics knows.

    Attributes:
        name: a label for logs.
        seed: mixed into every random deviation.
        projects: the Job IDs known to Mech-Metrics.
        active_project: the project open at start, or None (commands need 800 first).
        parts: part ID -> :class:`Part`.
        delays: KRL routine -> seconds to wait before each of its replies.
        faults: faults armed at start (see :mod:`mmkuka.emulator._faults`).
        calibration: the raw ``[calibration]`` table, passed to
            :func:`mmkuka.emulator._calibration.calibration_settings_from_toml`.
        source: the file it came from (or ``"built-in"``), for messages.
        strict: strict mode (see :class:`~mmkuka.emulator._state.CellState`): 803 with
            no feature measured and 805 during that part's measurement are refused.
    """

    name: str
    seed: int
    projects: tuple[int, ...]
    active_project: int | None
    parts: Mapping[int, Part]
    delays: Mapping[str, float] = attrs.field(factory=lambda: MappingProxyType({}))
    faults: tuple[Fault, ...] = ()
    calibration: Mapping[str, Any] = attrs.field(factory=lambda: MappingProxyType({}))
    source: str = attrs.field(default="<mapping>", eq=False)
    strict: bool = False


# -- validation helpers ---------------------------------------------------------------


def _unknown(table: Mapping[str, Any], allowed: frozenset[str], where: str) -> None:
    unknown = set(table) - allowed
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")


def _table(value: object, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: must be a table")
    return value


def _int(value: object, where: str, lo: int, hi: int) -> int:
    return in_file(where, check_int, value, lo, hi, f"must be an integer {lo}..{hi}")


def _float(value: object, where: str) -> float:
    return in_file(where, check_real, value)


def _item_value(value: object, where: str) -> float:
    number = _float(value, where)
    if abs(number) > MAX_ITEM_VALUE:
        raise ConfigError(
            f"{where}: {value!r} must be within +-{MAX_ITEM_VALUE:g} (a larger value "
            "would overflow the emulator's arithmetic)"
        )
    return number


def _name(value: object, where: str, max_len: int) -> str:
    if not isinstance(value, str) or not 1 <= len(value) <= max_len:
        raise ConfigError(f"{where}: {value!r} must be a string of 1..{max_len} characters")
    return value


def _key_int(key: str, where: str, lo: int, hi: int, what: str) -> int:
    # TOML table keys are strings: [parts.7] gives the key "7".
    if not (key.isascii() and key.isdigit()) or not lo <= int(key) <= hi:
        raise ConfigError(f"{where}: key {key!r} must be a {what} {lo}..{hi}")
    return int(key)


def _projects(value: object, where: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: must be a non-empty list of Job IDs (integers >= 1)")
    projects = tuple(_int(v, f"{where}[{i}]", 1, KRL_INT_MAX) for i, v in enumerate(value))
    if len(set(projects)) != len(projects):
        raise ConfigError(f"{where}: a Job ID is listed twice in {list(projects)}")
    return projects


# -- sections ---------------------------------------------------------------------------

_ITEM_KEYS = frozenset({"name", "nominal", "tol1", "tol2", "tol3", "deviation", "random"})
_RANDOM_KEYS = frozenset({"sigma", "mean", "seed"})
_FEATURE_KEYS = frozenset({"name", "items", "status"})
_PART_KEYS = frozenset({"name", "rounds", "projects", "features"})
_CELL_KEYS = frozenset(
    {
        "name", "seed", "projects", "active_project", "parts", "delays", "faults",
        "calibration", "strict",
    }
)  # fmt: skip


def _item(table: Mapping[str, Any], where: str) -> Item:
    _unknown(table, _ITEM_KEYS, where)
    for key in ("name", "tol1", "tol2", "tol3"):
        if key not in table:
            raise ConfigError(f"{where}: missing key {key!r}")
    name = _name(table["name"], f"{where} name", 64)
    tol1, tol2, tol3 = (_item_value(table[k], f"{where} {k}") for k in ("tol1", "tol2", "tol3"))
    if not 0 < tol1 < tol2 < tol3:
        raise ConfigError(
            f"{where}: tolerances must satisfy 0 < tol1 < tol2 < tol3, got "
            f"tol1={tol1}, tol2={tol2}, tol3={tol3}"
        )
    random: RandomDeviation | None = None
    if "random" in table:
        if "deviation" in table:
            raise ConfigError(f"{where}: give either 'deviation' (fixed) or 'random', not both")
        spec = _table(table["random"], f"{where} random")
        _unknown(spec, _RANDOM_KEYS, f"{where} random")
        if "sigma" not in spec:
            raise ConfigError(f"{where} random: missing key 'sigma'")
        sigma = _item_value(spec["sigma"], f"{where} random.sigma")
        if sigma < 0:
            raise ConfigError(f"{where} random.sigma: {sigma!r} must be >= 0")
        random = RandomDeviation(
            sigma,
            _item_value(spec.get("mean", 0.0), f"{where} random.mean"),
            _int(spec.get("seed", 0), f"{where} random.seed", -(2**63), 2**63 - 1),
        )
    return Item(
        name,
        _item_value(table.get("nominal", 0.0), f"{where} nominal"),
        tol1,
        tol2,
        tol3,
        deviation=_item_value(table.get("deviation", 0.0), f"{where} deviation"),
        random=random,
    )


def _feature(index: int, table: Mapping[str, Any], where: str) -> Feature:
    _unknown(table, _FEATURE_KEYS, where)
    raw = table.get("items")
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{where}: needs a non-empty 'items' array ([[...items]] tables)")
    if len(raw) > _MAX_ITEMS:
        raise ConfigError(f"{where}: {len(raw)} items, at most {_MAX_ITEMS}")
    items = tuple(
        _item(_table(t, f"{where} items[{i}]"), f"{where} items[{i}]") for i, t in enumerate(raw)
    )
    names = [i.name for i in items]
    if len(set(names)) != len(names):
        raise ConfigError(f"{where}: item names must be unique, got {names}")
    status = None
    if "status" in table:
        status = _int(table["status"], f"{where} status", 1, 99999)
    name = _name(table.get("name", f"feature {index}"), f"{where} name", 64)
    return Feature(index, name, items, status)


def _part(part_id: int, table: Mapping[str, Any], where: str, projects: tuple[int, ...]) -> Part:
    _unknown(table, _PART_KEYS, where)
    name = None
    if "name" in table:
        name = table["name"]
        if not (isinstance(name, str) and name.isascii() and name.isalnum() and len(name) <= 20):
            raise ConfigError(
                f"{where} name: {name!r} must be 1..20 ASCII letters or digits "
                "(a Piece_Name the robot can send)"
            )
    rounds = _int(table.get("rounds", 1), f"{where} rounds", 1, _MAX_ROUNDS)
    in_projects: frozenset[int] | None = None
    if "projects" in table:
        listed = _projects(table["projects"], f"{where} projects")
        missing = sorted(set(listed) - set(projects))
        if missing:
            raise ConfigError(
                f"{where} projects: {missing} not in the cell's projects {list(projects)}"
            )
        in_projects = frozenset(listed)
    features_table = _table(table.get("features", {}), f"{where} features")
    features: dict[int, Feature] = {}
    for key in sorted(features_table, key=lambda k: (len(k), k)):
        f_where = f"{where}.features.{key}"
        index = _key_int(key, f"{where} features", 1, 999, "feature Index_Num")
        if index in features:
            raise ConfigError(f"{f_where}: feature {index} is given twice")
        features[index] = _feature(index, _table(features_table[key], f_where), f_where)
    return Part(part_id, name, rounds, in_projects, MappingProxyType(features))


def cell_from_mapping(data: Mapping[str, Any], *, source: str = "<mapping>") -> Cell:
    """Build a :class:`Cell` from parsed TOML (or an equivalent dict).

    Raises:
        ConfigError: naming ``source``, the key and the problem.
    """
    data = _table(data, source)
    _unknown(data, _CELL_KEYS, source)
    name = _name(data.get("name", Path(source).stem or "cell"), f"{source}: name", 200)
    seed = _int(data.get("seed", 0), f"{source}: seed", -(2**63), 2**63 - 1)
    projects = _projects(data.get("projects", [1]), f"{source}: projects")
    active: int | None = projects[0]
    if "active_project" in data:
        active = _int(data["active_project"], f"{source}: active_project", 0, KRL_INT_MAX) or None
        if active is not None and active not in projects:
            raise ConfigError(
                f"{source}: active_project {active} is not in projects {list(projects)} "
                "(use 0 for none)"
            )
    parts_table = _table(data.get("parts", {}), f"{source}: [parts]")
    parts: dict[int, Part] = {}
    for key in sorted(parts_table, key=lambda k: (len(k), k)):
        where = f"{source}: [parts.{key}]"
        part_id = _key_int(key, f"{source}: [parts]", 1, 99, "part ID")
        if part_id in parts:
            raise ConfigError(f"{where}: part {part_id} is given twice")
        parts[part_id] = _part(part_id, _table(parts_table[key], where), where, projects)
    delays: dict[str, float] = {}
    for routine, value in _table(data.get("delays", {}), f"{source}: [delays]").items():
        where = f"{source}: [delays] {routine}"
        if routine not in COMMANDS:
            raise ConfigError(f"{where}: not a KRL routine; known: {', '.join(COMMANDS)}")
        seconds = _float(value, where)
        if not 0 <= seconds <= _MAX_DELAY_S:
            raise ConfigError(f"{where}: {seconds!r} must be seconds, 0..{_MAX_DELAY_S}")
        delays[routine] = seconds
    raw_faults = data.get("faults", [])
    if not isinstance(raw_faults, list):
        raise ConfigError(f"{source}: faults must be an array of tables ([[faults]])")
    faults = tuple(
        fault_from_mapping(t, f"{source}: faults[{i}]") for i, t in enumerate(raw_faults)
    )
    calibration = _table(data.get("calibration", {}), f"{source}: [calibration]")
    strict = data.get("strict", False)
    if not isinstance(strict, bool):
        raise ConfigError(f"{source}: strict: {strict!r} must be true or false")
    return Cell(
        name,
        seed,
        projects,
        active,
        MappingProxyType(parts),
        MappingProxyType(delays),
        faults,
        MappingProxyType(dict(calibration)),
        source=source,
        strict=strict,
    )


BUILT_IN_CELL_NAME = "built-in"
"""The name of :func:`default_cell` among the bundled cell names (its ``source``)."""

_BUNDLED_CELLS_DIR = Path(__file__).with_name("cells")


def bundled_cell_names() -> tuple[str, ...]:
    """The names :func:`load_cell` accepts instead of a path, sorted.

    ``"built-in"`` is :func:`default_cell`; every other name is a TOML file shipped in
    the package (``mmkuka/emulator/cells/NAME.toml``).
    """
    shipped = sorted(p.stem for p in _BUNDLED_CELLS_DIR.glob("*.toml"))
    return (BUILT_IN_CELL_NAME, *shipped)


def _is_cell_name(value: str) -> bool:
    # A name is a bare word: no directory part and no extension. Anything else is a
    # path, so "teaching.toml" or "./teaching" is always a file of the user's.
    seps = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    return bool(value) and "." not in value and not any(sep in value for sep in seps)


def load_cell(path: str | os.PathLike[str] | Cell | None) -> Cell:
    """Load a cell by name or from a file.

    Args:
        path: ``None`` or ``"built-in"`` for :func:`default_cell`; the name of a cell
            that ships with mmkuka (a bare word such as ``"teaching"`` or
            ``"example"``, see :func:`bundled_cell_names`); a path to a TOML cell file
            (a :class:`os.PathLike`, or a string with a directory part or a dot, e.g.
            ``"my_cell.toml"`` or ``"./cell"``); or a :class:`Cell`, returned as is.

    Returns:
        The cell; its ``source`` is the file read, or ``"built-in"``.

    Raises:
        ConfigError: an unknown cell name (the message lists the bundled ones), an
            unreadable or oversize file, invalid TOML, or any rule of
            :func:`cell_from_mapping`.
    """
    if path is None:
        return default_cell()
    if isinstance(path, Cell):
        return path
    source = os.fspath(path)
    if isinstance(path, str) and _is_cell_name(path):  # a Path is always a file
        if source == BUILT_IN_CELL_NAME:
            return default_cell()
        bundled = _BUNDLED_CELLS_DIR / f"{source}.toml"
        if not bundled.is_file():
            raise ConfigError(
                f"cell {source!r}: not a bundled cell (bundled: "
                f"{', '.join(bundled_cell_names())}); a cell file is named by its path, "
                f"e.g. {source}.toml or ./{source}"
            )
        source = str(bundled)
    data = read_toml(source, what="cell file", max_bytes=MAX_CELL_BYTES)
    return cell_from_mapping(data, source=source)


def _default_features(count: int) -> dict[str, Any]:
    # One or two items per feature, fixed deviations well inside tol1: the default
    # cell judges every part OK, so the demo's output is the same on every run.
    features: dict[str, Any] = {}
    for index in range(1, count + 1):
        items = [
            {
                "name": f"F{index}_distance",
                "nominal": 10.0 * index,
                "tol1": 0.05,
                "tol2": 0.10,
                "tol3": 0.20,
                "deviation": round(0.01 * (index % 3), 3),
            },
        ]
        if index % 2:
            items.append(
                {
                    "name": f"F{index}_flatness",
                    "nominal": 0.0,
                    "tol1": 0.02,
                    "tol2": 0.04,
                    "tol3": 0.08,
                    "deviation": 0.005,
                }
            )
        features[str(index)] = {"name": f"feature {index}", "items": items}
    return features


_DEFAULT_CELL = cell_from_mapping(
    {
        "name": "built-in",
        "projects": [1, 2],
        "active_project": 1,
        "parts": {
            "1": {"features": _default_features(3)},
            "2": {"features": _default_features(5)},
        },
    },
    source=BUILT_IN_CELL_NAME,
)


def default_cell() -> Cell:
    """The built-in cell: projects 1 and 2 (1 active), part 1 with features 1..3,
    part 2 with features 1..5, any part name accepted, every part judged OK."""
    return _DEFAULT_CELL
