"""A faithful Mech-Metrics server: run a whole KUKA program against it, no IPC needed.

Start it from Python (tests, teaching)::

    from mmkuka.emulator import Emulator

    with Emulator() as emulator:          # built-in cell, free loopback port
        ...                               # connect to emulator.host, emulator.port
        emulator.history                  # finished parts, item values, judgements
        emulator.exchanges                # every request and reply, timestamped

or from a shell: ``mmkuka emulator --cell teaching`` (127.0.0.1:4000). A cell is a
TOML file or the name of one that ships with mmkuka (:func:`bundled_cell_names`).

* :mod:`mmkuka.emulator._cell` — the cell file (projects, parts, features, items);
* :mod:`mmkuka.emulator._state` — the state machine and its rules;
* :mod:`mmkuka.emulator._faults` — fault injection;
* :mod:`mmkuka.emulator._calibration` — the 701 point list;
* :mod:`mmkuka.emulator._history` — the history file (``history_file=``, ``--history``);
* :mod:`mmkuka.emulator._replay` — replaying a captured trace (``replay=``, ``--replay``);
* :mod:`mmkuka.emulator._server` — the asyncio server.
"""

from mmkuka.emulator._cell import (
    Cell,
    Feature,
    Item,
    Part,
    RandomDeviation,
    bundled_cell_names,
    cell_from_mapping,
    default_cell,
    load_cell,
)
from mmkuka.emulator._faults import FAULT_KINDS, Fault, FaultPlan, fault_from_mapping
from mmkuka.emulator._replay import ReplayBook, ReplayReport, load_replay
from mmkuka.emulator._server import Emulator, RecordedExchange
from mmkuka.emulator._state import CellState, ItemResult, PartRecord, TaskView

__all__ = [
    "FAULT_KINDS",
    "Cell",
    "CellState",
    "Emulator",
    "Fault",
    "FaultPlan",
    "Feature",
    "Item",
    "ItemResult",
    "Part",
    "PartRecord",
    "RandomDeviation",
    "RecordedExchange",
    "ReplayBook",
    "ReplayReport",
    "TaskView",
    "bundled_cell_names",
    "cell_from_mapping",
    "default_cell",
    "fault_from_mapping",
    "load_cell",
    "load_replay",
]
