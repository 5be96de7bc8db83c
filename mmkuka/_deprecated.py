"""Old module paths (``mmkuka.client``, ``mmkuka.krl`` ...) kept importable for one release.

0.2 made the internal modules private (``mmkuka._client``); the names users import
are re-exported by :mod:`mmkuka`, :mod:`mmkuka.protocol` and :mod:`mmkuka.emulator`.
Importing an old path still works, gives the new module and warns once with
:class:`DeprecationWarning`. One finder serves every old path, so there is no shim file
per module.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings
from collections.abc import Sequence

__all__ = ["MOVED", "install"]

MOVED: dict[str, str] = {
    **{
        f"mmkuka.{name}": f"mmkuka._{name}"
        for name in (
            "calibration",
            "cli",
            "client",
            "commands",
            "config",
            "errors",
            "krl",
            "proxy",
            "pytest_plugin",
            "status",
            "trace",
            "transport",
        )
    },
    "mmkuka.protocol.fields": "mmkuka.protocol._fields",
    "mmkuka.protocol.framing": "mmkuka.protocol._framing",
    **{
        f"mmkuka.emulator.{name}": f"mmkuka.emulator._{name}"
        for name in ("calibration", "cell", "faults", "history", "server", "state")
    },
}
"""Old module path -> the module that replaced it."""


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, old: str, new: str) -> None:
        self._old, self._new = old, new

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        warnings.warn(
            f"{self._old} is deprecated and will be removed in mmkuka 0.3; import the "
            f"names from {self._old.rsplit('.', 1)[0]} instead (its module is {self._new})",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(self._new)

    def exec_module(self, module: types.ModuleType) -> None:
        """Nothing to run: the new module is already imported."""


class _MovedModuleFinder(importlib.abc.MetaPathFinder):
    def find_spec(
        self,
        fullname: str,
        path: Sequence[str] | None,
        target: types.ModuleType | None = None,
    ) -> importlib.machinery.ModuleSpec | None:
        new = MOVED.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(fullname, new))


def install() -> None:
    """Put the finder on :data:`sys.meta_path` (once)."""
    if not any(isinstance(f, _MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedModuleFinder())
