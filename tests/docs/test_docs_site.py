"""The documentation site's structure (the build itself runs in CI: sphinx-build -W -n).

* every page under docs/ is reachable from the index through the toctrees, so that a
  page dropped in is never left out of the navigation;
* no page, README or public docstring sends the user to a document they do not have
  (the project's internal notes, issue numbers, paths of the development machines).
"""

from __future__ import annotations

import fnmatch
import inspect
import re
from pathlib import Path

from test_docstrings import collect

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"

_TOCTREE = re.compile(r"^```\{toctree\}[^\n]*\n(.*?)^```", re.M | re.S)


def pages() -> set[str]:
    """Every page as Sphinx names it (path under docs/ without .md)."""
    return {
        p.relative_to(DOCS).with_suffix("").as_posix()
        for p in DOCS.rglob("*.md")
        if not ({"_build", "_ext"} & set(p.relative_to(DOCS).parts))
    }


def toctree_entries(page: str, known: set[str]) -> set[str]:
    """The pages one page's toctrees list (globs expanded like Sphinx: * stays in a folder)."""
    text = (DOCS / f"{page}.md").read_text(encoding="utf-8")
    folder = page.rsplit("/", 1)[0] + "/" if "/" in page else ""
    found: set[str] = set()
    for body in _TOCTREE.findall(text):
        glob = ":glob:" in body
        for line in body.splitlines():
            entry = line.strip()
            if not entry or entry.startswith(":"):
                continue
            entry = re.sub(r"^.*<(.+)>$", r"\1", entry)  # "Title <page>"
            target = entry[1:] if entry.startswith("/") else folder + entry
            if glob and any(c in target for c in "*?["):
                regex = fnmatch.translate(target).replace(".*", "[^/]*")
                found |= {p for p in known if re.fullmatch(regex, p) and p != page}
            else:
                found.add(target)
    return found


def test_every_page_is_in_the_navigation() -> None:
    known = pages()
    assert "index" in known
    reached, todo = {"index"}, ["index"]
    while todo:
        for entry in toctree_entries(todo.pop(), known):
            assert entry in known, f"a toctree lists {entry!r}, which is not a page"
            if entry not in reached:
                reached.add(entry)
                todo.append(entry)
    assert known - reached == set(), "pages no toctree reaches"


# What only the project's developers have: internal notes, issue numbers, machine paths.
FOREIGN = re.compile(r"(?<![\w-])(protocol|design)\.md|\bissues? \d+|/work/|\bshared/", re.I)


def user_texts() -> list[tuple[str, str]]:
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md", ROOT / "BENCHMARKS.md"]
    files += sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)
    files += sorted((ROOT / "examples").glob("*.py"))
    texts = [(str(p.relative_to(ROOT)), p.read_text(encoding="utf-8")) for p in files]
    _, docs = collect()
    texts += [(name, inspect.cleandoc(doc)) for name, doc in docs.items()]
    return texts


def test_no_reference_to_what_a_user_does_not_have() -> None:
    found = [
        f"{where}: {match.group(0)!r}"
        for where, text in user_texts()
        for match in FOREIGN.finditer(text)
    ]
    assert found == []
