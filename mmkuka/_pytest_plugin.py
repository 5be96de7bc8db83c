"""pytest plugin: a running Mech-Metrics emulator for your own robot-program tests.

Installed with mmkuka (entry point ``pytest11``: ``mmkuka``), so nothing needs
configuring. Fixtures:

``mmkuka_emulator``
    A started :class:`~mmkuka.emulator.Emulator` on a free loopback port, stopped
    after the test. The built-in cell unless the test is marked
    ``@pytest.mark.mmkuka_cell(CELL, profile=PROFILE)`` (CELL: a bundled cell's name
    such as ``"teaching"``, a path, a :class:`~mmkuka.emulator.Cell`, or None;
    PROFILE optional)::

        import mmkuka

        def test_cycle(mmkuka_emulator):
            mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5,
                                  host=mmkuka_emulator.host, port=mmkuka_emulator.port)
            assert mmkuka.MSR_Start_Measure(1, "part", "", 1).MSR_Status == 8100
            assert mmkuka_emulator.open_tasks[1].name == "part"

        @pytest.mark.mmkuka_cell("teaching")  # part 1 of the teaching cell is NG
        def test_ng_part(mmkuka_emulator): ...

``mmkuka_emulator_factory``
    A function taking the :class:`~mmkuka.emulator.Emulator` arguments (``cell``,
    ``profile``, ``log``, ``idle_timeout`` ...) and returning a started emulator;
    every emulator it made is stopped after the test. For several servers or
    settings the marker cannot express::

        def test_two_cells(mmkuka_emulator_factory):
            a = mmkuka_emulator_factory(cell="a.toml")
            b = mmkuka_emulator_factory(cell="b.toml", idle_timeout=2.0)

Without the entry point (e.g. running from a source checkout that is not
installed), enable it with ``-p mmkuka._pytest_plugin`` or
``pytest_plugins = ["mmkuka._pytest_plugin"]`` in your top-level ``conftest.py``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

from mmkuka.emulator._server import Emulator

__all__ = ["mmkuka_emulator", "mmkuka_emulator_factory"]


def pytest_configure(config: pytest.Config) -> None:
    """Register the ``mmkuka_cell`` marker (so ``--strict-markers`` accepts it)."""
    config.addinivalue_line(
        "markers",
        "mmkuka_cell(cell, profile=None): the cell (path or Cell) and wire profile of the "
        "mmkuka_emulator fixture",
    )


@pytest.fixture
def mmkuka_emulator_factory() -> Iterator[Callable[..., Emulator]]:
    """Make started emulators (``factory(**Emulator_kwargs)``); all stopped at teardown."""
    made: list[Emulator] = []

    def factory(**kwargs: Any) -> Emulator:
        kwargs.setdefault("host", "127.0.0.1")
        kwargs.setdefault("port", 0)
        emulator = Emulator(**kwargs)
        emulator.start()
        made.append(emulator)
        return emulator

    try:
        yield factory
    finally:
        for emulator in reversed(made):
            emulator.stop()


@pytest.fixture
def mmkuka_emulator(
    request: pytest.FixtureRequest, mmkuka_emulator_factory: Callable[..., Emulator]
) -> Emulator:
    """A started emulator on a free loopback port (cell from ``@pytest.mark.mmkuka_cell``)."""
    marker = request.node.get_closest_marker("mmkuka_cell")
    kwargs: dict[str, Any] = {}
    if marker is not None:
        kwargs["cell"] = marker.args[0] if marker.args else marker.kwargs.get("cell")
        if "profile" in marker.kwargs:
            kwargs["profile"] = marker.kwargs["profile"]
    return mmkuka_emulator_factory(**kwargs)
