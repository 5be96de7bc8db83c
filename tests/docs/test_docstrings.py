"""Every public name of mmkuka has a docstring, in one style (Google: Args/Returns/Raises).

Public means: a module whose dotted name has no part starting with ``_``; in it, the
names of ``__all__`` (or, without ``__all__``, the names not starting with ``_`` that
the module defines); in a public class, the methods and properties it defines whose
names do not start with ``_`` (dunder methods excluded). A method that overrides a
documented one may inherit its docstring (``inspect.getdoc``), as Sphinx does.
Data (constants, type aliases, enum members, attrs fields) is documented in its
owner's docstring and not checked here.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import types
import typing
from collections.abc import Iterator

import pytest

import mmkuka

# reST / numpydoc spellings: the project writes Google-style sections instead.
_FOREIGN_STYLE = [
    re.compile(r"^\s*:(param|type|returns?|rtype|raises?)\b", re.M),
    re.compile(r"^\s*(Parameters|Returns|Raises|Yields|Attributes)\n\s*-{3,}\s*$", re.M),
    re.compile(r"^\s*(Arguments|Params|Parameters|Return|Raise|Yield|Throws):\s*$", re.M),
]


def public_modules() -> Iterator[types.ModuleType]:
    """mmkuka and every submodule without a private component."""
    yield mmkuka
    for info in pkgutil.walk_packages(mmkuka.__path__, "mmkuka."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            yield importlib.import_module(info.name)


def public_names(module: types.ModuleType) -> list[str]:
    """``__all__``, else what the module defines under a public name."""
    names = getattr(module, "__all__", None)
    if names is not None:
        return list(names)
    return [
        name
        for name, value in vars(module).items()
        if not name.startswith("_") and getattr(value, "__module__", None) == module.__name__
    ]


def _own_class_doc(cls: type) -> str | None:
    doc = vars(cls).get("__doc__")
    if not doc or not doc.strip():
        return None
    # typing.NamedTuple and collections.namedtuple write "Name(field, ...)" when the
    # class has none of its own.
    if issubclass(cls, tuple) and re.fullmatch(rf"{cls.__name__}\(.*\)", doc.strip()):
        return None
    return doc


def _member_doc(cls: type, name: str, member: object) -> str | None:
    if isinstance(member, (staticmethod, classmethod)):
        return inspect.getdoc(member.__func__)
    if isinstance(member, property):
        return inspect.getdoc(member)
    return inspect.getdoc(getattr(cls, name))


def _is_routine(member: object) -> bool:
    return inspect.isfunction(member) or isinstance(member, (staticmethod, classmethod, property))


def collect() -> tuple[list[str], dict[str, str]]:
    """Return (names lacking a docstring, qualified name -> docstring) over the API."""
    missing: list[str] = []
    docs: dict[str, str] = {}
    seen: set[int] = set()
    for module in public_modules():
        if not inspect.getdoc(module):
            missing.append(f"{module.__name__} (module)")
        else:
            docs[module.__name__] = inspect.getdoc(module) or ""
        for name in public_names(module):
            obj = getattr(module, name)
            if id(obj) in seen or not callable(obj) or typing.get_origin(obj) is not None:
                continue  # data or a type alias, or already checked
            seen.add(id(obj))
            # Named where it is defined (mmkuka re-exports names from its modules).
            qualname = getattr(obj, "__qualname__", name)
            where = f"{getattr(obj, '__module__', None) or module.__name__}.{qualname}"
            if inspect.isclass(obj):
                doc = _own_class_doc(obj)
                if doc is None:
                    missing.append(where)
                else:
                    docs[where] = doc
                for attr, member in vars(obj).items():
                    if attr.startswith("_") or not _is_routine(member):
                        continue
                    doc = _member_doc(obj, attr, member)
                    if not doc:
                        missing.append(f"{where}.{attr}")
                    else:
                        docs[f"{where}.{attr}"] = doc
            else:
                doc = inspect.getdoc(obj)
                if not doc:
                    missing.append(where)
                else:
                    docs[where] = doc
    return missing, docs


MISSING, DOCS = collect()


def test_the_walk_sees_the_api() -> None:
    # A guard against a walk that silently checks nothing.
    assert "mmkuka._krl.KrlSession.MSR_Start_Measure" in DOCS
    assert "mmkuka._client.Client.start_measure" in DOCS
    assert "mmkuka.emulator._server.Emulator.inject" in DOCS
    assert len(DOCS) > 150  # the public surface: what mmkuka, .protocol and .emulator export


def test_every_public_name_has_a_docstring() -> None:
    assert MISSING == [], "public names without a docstring:\n" + "\n".join(MISSING)


@pytest.mark.parametrize("pattern", _FOREIGN_STYLE, ids=lambda p: p.pattern[:30])
def test_one_docstring_style(pattern: re.Pattern[str]) -> None:
    offenders = [name for name, doc in DOCS.items() if pattern.search(doc)]
    assert offenders == [], f"not Google style ({pattern.pattern}): {offenders}"
