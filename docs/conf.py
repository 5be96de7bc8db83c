"""Sphinx configuration of the mmkuka documentation.

Build (what CI runs; warnings are errors, broken cross-references included)::

    pip install ".[docs]"
    sphinx-build -W --keep-going -n -b html docs docs/_build/html

Pages are Markdown (MyST); the API reference is generated from the docstrings
(autodoc + napoleon, Google style). ``_ext/mmkuka_docs.py`` adds two things: the
``mmkuka-help`` directive (a command's ``--help``, from the parser itself) and the
rule that resolves references to a private module path to the public name.
"""

from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS / "_ext"))

import mmkuka  # noqa: E402  (the installed package: what users get)

project = "mmkuka"
author = "mmkuka developers"
copyright = "mmkuka developers"
release = mmkuka.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "myst_parser",
    "mmkuka_docs",
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "_ext"]

# Nitpicky (-n) turns every unresolved reference into a warning, and -W into an error.
nitpicky = True
# Transcripts in console blocks hold quotes the shell lexer cannot pair; shown plain.
suppress_warnings = ["misc.highlighting_failure"]

myst_heading_anchors = 3
myst_enable_extensions = ["deflist"]

autodoc_member_order = "groupwise"  # functions, then classes, then exceptions
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_class_signature = "mixed"

napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True  # "Attributes:" as fields of their class, not objects of their own
napoleon_use_rtype = False
napoleon_attr_annotations = False  # the types are in the signatures; no private paths

html_theme = "furo"
html_title = f"mmkuka {release}"
html_static_path: list[str] = []
