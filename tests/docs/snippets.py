"""Finding the code blocks of the README and the documentation, and the rules to run them.

The conventions (``docs/development.md`` states them for authors):

``python`` blocks
    Run in a fresh namespace (``__name__ == "__main__"``), in a temporary working
    directory. An emulator is listening for the block where ``mmkuka emulator``
    listens by default, 127.0.0.1:4000: connections the block opens to that address
    reach an in-process :class:`mmkuka.emulator.Emulator` with the built-in cell (the
    test runs it on a free port; nothing binds port 4000). A block may start its own
    emulator instead. Words after ``python`` in the fence line:

    * ``cell=NAME``: that emulator serves the bundled cell NAME (as
      ``mmkuka emulator --cell NAME``);
    * ``norun``: compiled, not run: a skeleton that needs your own robot or cell, or
      a program another test runs with checks of its own (the program of
      ``docs/krl-side-by-side.md``, run by ``test_examples.py`` with a short
      ``Wait_time`` and its wire lines compared to the page's table);
    * ``pytest``: a block of test functions, run by pytest in a subprocess as a
      user's suite (the mmkuka pytest plugin loaded).

    A ``text output`` block right after a Python block is what it must print, exactly.

``bash`` / ``console`` / ``shell`` / ``sh`` blocks
    Each line whose command starts with ``mmkuka`` (after an optional ``$``) runs as a
    subprocess through bash, in the block's temporary directory, with the same
    emulator at 127.0.0.1:4000 and connections beyond loopback refused. It must exit 0,
    or with the status a trailing comment names (``# exit 2``). Not run: ``mmkuka
    emulator`` and ``mmkuka proxy`` (they serve until Ctrl-C; the tests' emulator
    stands in for the first), and lines with a ``<placeholder>`` or an address beyond
    this machine (they need a real cell). Other commands (``pip``, ``python``,
    ``pytest``, ``git``) are not run here: the README's install and test commands are
    what ``.ci/run`` runs.

``toml`` and ``json`` blocks
    Must parse.
"""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Iterator
from pathlib import Path

import attrs

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
SHELLS = frozenset({"bash", "console", "shell", "sh"})
EMULATOR_ADDRESS = ("127.0.0.1", 4000)  # where `mmkuka emulator` listens by default

_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})(?P<info>[^`]*)$")
_EXIT = re.compile(r"#\s*exit\s+(\d+)\s*$")
_ADDRESS = re.compile(r"\b(\d{1,3}(?:\.\d{1,3}){3})\b")


RUN_IN_ORDER = {
    # Pages whose blocks build on each other (a file one command writes, the next reads):
    # their own test runs every block in order, with the same checks.
    DOCS / "real-cell-workflow.md": "tests/docs/test_real_cell_workflow.py",
}


def documents() -> list[Path]:
    """The files whose code blocks run here: the README and every docs page but those
    of :data:`RUN_IN_ORDER`, which their own tests run."""
    pages = sorted(
        p for p in DOCS.rglob("*.md") if "_build" not in p.parts and p not in RUN_IN_ORDER
    )
    return [ROOT / "README.md", ROOT / "BENCHMARKS.md", *pages]


def like_a_checkout(directory: Path) -> None:
    """Make ``directory`` look like the top of a checkout for the docs' relative paths
    (``examples/krl/single_part.src``): a link to the examples folder."""
    (directory / "examples").symlink_to(ROOT / "examples", target_is_directory=True)


@attrs.frozen
class Block:
    """One fenced code block."""

    path: Path
    line: int  # of the opening fence, from 1
    language: str
    words: tuple[str, ...]
    code: str
    output: str | None = None  # the "text output" block that follows, if any

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    def option(self, key: str) -> str | None:
        for word in self.words:
            if word.startswith(f"{key}="):
                return word.split("=", 1)[1]
        return None


def blocks(path: Path) -> Iterator[Block]:
    """Every fenced block of a Markdown file (indented fences in lists included)."""
    lines = path.read_text(encoding="utf-8").splitlines()
    number = 0
    while number < len(lines):
        match = _FENCE.match(lines[number])
        if match is None or not match["info"].strip() or match["info"].strip().startswith("{"):
            number += 1  # no language (or a MyST directive): not code to run
            continue
        indent, fence = match["indent"], match["fence"]
        language, *words = match["info"].split()
        body: list[str] = []
        end = number + 1
        while end < len(lines) and lines[end].strip() != fence:
            text = lines[end]
            body.append(text[len(indent) :] if text.startswith(indent) else text.lstrip())
            end += 1
        yield Block(path, number + 1, language.lower(), tuple(words), "\n".join(body) + "\n")
        number = end + 1


def all_blocks(*languages: str) -> list[Block]:
    """The blocks of these languages; a Python block carries the output block after it."""
    wanted = set(languages)
    found: list[Block] = []
    for path in documents():
        previous: Block | None = None
        for block in blocks(path):
            if block.language == "text" and "output" in block.words and previous is not None:
                if previous.language == "python" and found and found[-1] is previous:
                    found[-1] = previous = attrs.evolve(previous, output=block.code)
                continue
            if block.language in wanted:
                found.append(block)
            previous = block
    return found


@attrs.frozen
class Command:
    """One shell line of a block, and whether (and how) it runs."""

    text: str
    exit_status: int
    skip: str | None  # why it is not run


def commands(block: Block) -> list[Command]:
    """The ``mmkuka`` lines of a shell block (continuation lines joined)."""
    joined: list[str] = []
    for raw in block.code.splitlines():
        line = raw.strip()
        if joined and joined[-1].endswith("\\"):
            joined[-1] = joined[-1][:-1] + " " + line
        else:
            joined.append(line)
    found: list[Command] = []
    for line in joined:
        text = line[1:].strip() if line.startswith("$") else line
        if not re.match(r"mmkuka(\s|$)", text):
            continue
        match = _EXIT.search(text)
        status = int(match[1]) if match else 0
        words = text.split()
        skip = None
        if len(words) > 1 and words[1] in ("emulator", "proxy") and "--help" not in words:
            skip = f"mmkuka {words[1]} serves until Ctrl-C"
        elif re.search(r"<[^>]+>", text.split("#", 1)[0]):
            skip = "a placeholder: needs a real cell"
        elif any(not ipaddress.ip_address(a).is_loopback for a in _ADDRESS.findall(text)):
            skip = "an address beyond this machine: needs a real cell"
        found.append(Command(text, status, skip))
    return found
