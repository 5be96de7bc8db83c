"""Sphinx helpers for the mmkuka documentation (loaded by ``docs/conf.py``).

``mmkuka-help`` directive
    ``{mmkuka-help} calibrate`` inserts the ``--help`` text of ``mmkuka calibrate``
    (``{mmkuka-help}`` alone: of ``mmkuka``), generated from the command's parser, so
    the page never drifts from the program.

References to private module paths
    mmkuka's internal modules are private (``mmkuka._errors``); users see the names
    re-exported by the public packages (``mmkuka``, ``mmkuka.protocol``,
    ``mmkuka.emulator``), and only those are in the API reference. A docstring may
    still write ``:class:`~mmkuka._errors.ProtocolError``` or carry a type hint from
    a private module. Such a reference is resolved to the public name of the same
    object (``mmkuka.ProtocolError``) when that name exists. A reference to an
    existing object outside mmkuka (the standard library, attrs, lxml) is shown as
    code, not linked: the build runs offline, with no inventory of other projects'
    documentation. A private module stands for the public package around it
    (``mmkuka.emulator._faults`` -> ``mmkuka.emulator``). An mmkuka object that no
    public package exports (a private helper, a constant) is shown as code, not
    linked, and listed at the end of the build. Everything else stays unresolved, so
    that ``-n -W`` fails the build on it: a name that does not exist.
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
from typing import Any

from docutils import nodes
from docutils.nodes import Element, Node
from sphinx.addnodes import pending_xref
from sphinx.application import Sphinx
from sphinx.environment import BuildEnvironment
from sphinx.util import logging
from sphinx.util.docutils import SphinxDirective

logger = logging.getLogger(__name__)

PUBLIC_MODULES = ("mmkuka", "mmkuka.protocol", "mmkuka.emulator")
_DOCSTRING_OF = re.compile(r"docstring of ([\w.]+)")
HELP_COLUMNS = "88"  # argparse wraps to $COLUMNS: the same width on every machine


def _lookup(target: str) -> tuple[str, list[str], Any] | None:
    """``(module name, attribute path, object)`` for a dotted name, or None."""
    parts = target.split(".")
    for cut in range(len(parts), 0, -1):
        module_name = ".".join(parts[:cut])
        try:
            obj: Any = importlib.import_module(module_name)
        except ImportError:
            continue
        path = parts[cut:]
        for number, attribute in enumerate(path):
            try:
                obj = getattr(obj, attribute)
            except AttributeError:
                # An instance attribute exists only once __init__ ran: it counts when
                # the class documents it in its "Attributes:" section.
                last = number == len(path) - 1
                if last and isinstance(obj, type) and _documents(obj, attribute):
                    return module_name, path, None
                return None
        return module_name, path, obj
    return None


def _documents(cls: type, attribute: str) -> bool:
    doc = inspect.getdoc(cls) or ""
    section = doc.split("Attributes:", 1)[1] if "Attributes:" in doc else ""
    return re.search(rf"^\s+{re.escape(attribute)}( \(.*\))?:", section, re.M) is not None


def public_name(target: str) -> str | None:
    """The public dotted name of the mmkuka object ``target`` names, if it has one.

    ``mmkuka._errors.ProtocolError`` -> ``mmkuka.ProtocolError``;
    ``mmkuka.emulator._server.Emulator.inject`` -> ``mmkuka.emulator.Emulator.inject``.
    Of several public packages exporting the object, the one that holds its module
    wins (``mmkuka.protocol.WireProfile`` rather than ``mmkuka.WireProfile``).
    """
    found = _lookup(target)
    if found is None:
        return None
    module_name, path, _ = found
    if not path:  # a module: a private one stands for the public package around it
        ancestors = [m for m in PUBLIC_MODULES if module_name == m or module_name.startswith(m)]
        return max(ancestors, key=len) if ancestors else None
    head = getattr(importlib.import_module(module_name), path[0])
    home = str(getattr(head, "__module__", None) or module_name)

    def closeness(public: str) -> int:
        return len(public) if home == public or home.startswith(public + ".") else 0

    for public in sorted(PUBLIC_MODULES, key=closeness, reverse=True):
        module = importlib.import_module(public)
        for name in getattr(module, "__all__", ()):
            if getattr(module, name, None) is head:
                return ".".join([public, name, *path[1:]])
    return None


def _exists(target: str) -> bool:
    return _lookup(target) is not None


def resolve_private(
    app: Sphinx, env: BuildEnvironment, node: pending_xref, contnode: Element
) -> Node | None:
    """``missing-reference`` handler: see the module docstring."""
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"]
    candidates = [target]
    if not target.startswith("mmkuka"):  # a name relative to where it was written
        # autodoc names the object a docstring belongs to in the node's source:
        # ".../x.py:docstring of mmkuka.protocol._framing.parse_eos".
        written_in = _DOCSTRING_OF.search(str(node.source or ""))
        if written_in is not None:
            parts = written_in.group(1).split(".")
            candidates += [".".join([*parts[:cut], target]) for cut in range(len(parts), 0, -1)]
        module = node.get("py:module")
        if module:
            candidates.append(f"{module}.{target}")
            # The documented class's own module (mmkuka.protocol.Field lives in _fields).
            owner = _lookup(f"{module}.{node.get('py:class')}") if node.get("py:class") else None
            home = getattr(owner[2], "__module__", None) if owner is not None else None
            if home:
                candidates.append(f"{home}.{target}")
    domain = env.get_domain("py")
    for candidate in candidates:
        public = public_name(candidate) if candidate.startswith("mmkuka") else None
        if public is not None and public != candidate:
            for reftype in (node["reftype"], "obj", "mod"):
                resolved = domain.resolve_xref(
                    env, node["refdoc"], app.builder, reftype, public, node, contnode
                )
                if resolved is not None:
                    return resolved
    for candidate in candidates:
        if _exists(candidate):
            if candidate.startswith("mmkuka"):
                UNLINKED.setdefault(candidate, node.get("refdoc", "?"))
            return contnode
    return None


UNLINKED: dict[str, str] = {}
"""Private mmkuka objects referenced but not exported (shown as code), with a page."""


def report_unlinked(app: Sphinx, exception: BaseException | None) -> None:
    """``build-finished``: list the private objects that were shown unlinked."""
    if exception is None and UNLINKED:
        names = ", ".join(sorted(UNLINKED))
        logger.info("mmkuka_docs: %d private name(s) shown as code: %s", len(UNLINKED), names)


class MmkukaHelp(SphinxDirective):
    """``{mmkuka-help} [COMMAND [ACTION]]``: that command's ``--help``, as a literal block."""

    optional_arguments = 2

    def run(self) -> list[Node]:
        from mmkuka._cli import build_parser

        previous = os.environ.get("COLUMNS")
        os.environ["COLUMNS"] = HELP_COLUMNS
        try:
            parser = build_parser()
            for word in self.arguments:
                parser = next(
                    action.choices[word]
                    for action in parser._actions
                    if getattr(action, "choices", None) and word in action.choices
                )
            text = parser.format_help()
        finally:
            if previous is None:
                del os.environ["COLUMNS"]
            else:
                os.environ["COLUMNS"] = previous
        block = nodes.literal_block(text, text)
        block["language"] = "text"
        return [block]


def check_public_surface(app: Sphinx, env: BuildEnvironment) -> None:
    """``env-check-consistency``: every name a public package exports is documented.

    A name may be documented under a more specific public package (``mmkuka``
    re-exports ``WireProfile``, documented as ``mmkuka.protocol.WireProfile``).
    """
    documented = set(env.get_domain("py").objects)  # type: ignore[attr-defined]
    for module_name in PUBLIC_MODULES:
        module = importlib.import_module(module_name)
        for name in getattr(module, "__all__", ()):
            if name.startswith("__"):
                continue
            full = f"{module_name}.{name}"
            if full not in documented and public_name(full) not in documented:
                logger.warning(
                    "mmkuka_docs: %s is public (in %s.__all__) but not in the API reference",
                    full,
                    module_name,
                )


def drop_object_base(
    app: Sphinx, name: str, obj: object, options: dict[str, Any], bases: list[type]
) -> None:
    """``autodoc-process-bases``: "Bases: object" tells a reader nothing."""
    if bases == [object]:
        bases.clear()


def setup(app: Sphinx) -> dict[str, Any]:
    app.connect("missing-reference", resolve_private)
    app.connect("build-finished", report_unlinked)
    app.connect("env-check-consistency", check_public_surface)
    app.connect("autodoc-process-bases", drop_object_base)
    app.add_directive("mmkuka-help", MmkukaHelp)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
