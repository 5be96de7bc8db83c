"""The ``mmkuka`` command line: one sub-command per module in :mod:`mmkuka._commands`.

Behaves like its neighbours (pip, git, pytest):

* ``-v``/``-q`` work before or after the sub-command (``mmkuka -v demo`` and
  ``mmkuka demo -v`` are the same); each ``-v`` shows more of mmkuka's log (info, then
  debug with the raw wire bytes), each ``-q`` less (errors only).
* ``mmkuka`` alone, or a command that needs an action given none (``mmkuka profile``),
  prints its help and exits 0.
* A misspelt command or option is a usage error (exit 2) that shows the usage of the
  command it was given to and the closest spelling (``did you mean 'demo'?``).
* Help texts are plain text: docstring markup is removed (:func:`_commands._common.plain`).

At the default verbosity the terminal shows mmkuka's warnings and errors as
``mmkuka COMMAND: WARNING: ...``, except those of the loggers a command reports itself
(its module's ``REPORTS_LOGGERS``): every failure is printed once.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import logging
import sys
from collections.abc import Iterator, Sequence
from typing import Any, NoReturn

from mmkuka._commands._common import fail, plain
from mmkuka._errors import ConfigError, InvalidArgument

__all__ = ["build_parser", "main"]

# Each module has register(subparsers) that adds its parser with set_defaults(func=run),
# where run(args) -> int is the exit status.
COMMAND_MODULES = ("demo", "emulator", "calibrate", "send", "proxy", "profile", "run")

_PARSER_ATTR = "_mmkuka_parser"  # the deepest (sub-)parser that parsed the command line


def _version() -> str:
    from mmkuka import __version__

    return __version__


def _suggestion(word: str, candidates: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose help is plain text and whose commands suggest spellings."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.register("action", "parsers", _Commands)

    def add_subparsers(self, **kwargs: Any) -> Any:
        kwargs.setdefault("parser_class", _Parser)
        return super().add_subparsers(**kwargs)

    def _check_value(self, action: argparse.Action, value: Any) -> None:
        # Where argparse refuses an unknown sub-command; say which one was meant.
        if isinstance(action, argparse._SubParsersAction) and value not in action.choices:
            choices = list(action.choices)
            self.error(
                f"unknown command {value!r}{_suggestion(value, choices)}; "
                f"commands: {', '.join(choices)}"
            )
        super()._check_value(action, value)

    def format_help(self) -> str:
        return plain(super().format_help())

    def format_usage(self) -> str:
        return plain(super().format_usage())


class _Commands(argparse._SubParsersAction):  # type: ignore[type-arg]
    """Sub-command dispatch that remembers which parser took the command line."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        super().__call__(parser, namespace, values, option_string)
        if not hasattr(namespace, _PARSER_ATTR):  # a nested command already set its own
            setattr(namespace, _PARSER_ATTR, self.choices[values[0]])


def _add_verbosity(parser: argparse.ArgumentParser, *, default: Any) -> None:
    taken = parser._option_string_actions
    group = parser.add_argument_group("output") if default is argparse.SUPPRESS else parser
    for short, long, help_text in (
        ("-v", "--verbose", "show more of mmkuka's log (-v info, -vv debug with wire bytes)"),
        ("-q", "--quiet", "show less (-q: errors only)"),
    ):
        # A command may use a long name for its own purpose (proxy --quiet); it keeps it.
        strings = [s for s in (short, long) if s not in taken]
        if strings:
            dest = "verbose" if short == "-v" else "quiet"
            group.add_argument(
                *strings, action="count", dest=f"log_{dest}", default=default, help=help_text
            )


def _walk(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):  # aliases share a parser
                yield sub
                yield from _walk(sub)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (every sub-command registered)."""
    parser = _Parser(
        prog="mmkuka",
        description="KUKA stand-in for the Mech-Mind Inline Measurement System.",
        epilog="Run 'mmkuka COMMAND --help' for a command's options.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    _add_verbosity(parser, default=0)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"mmkuka._commands.{name}").register(subparsers)
    for sub in _walk(parser):
        # Defaults suppressed: a sub-command's options must not reset the top level's.
        _add_verbosity(sub, default=argparse.SUPPRESS)
    return parser


def _unrecognized(parser: argparse.ArgumentParser, extras: list[str]) -> NoReturn:
    options = [s for s in parser._option_string_actions if s.startswith("--")]
    hints = [
        _suggestion(word.split("=", 1)[0], options).strip()
        for word in extras
        if word.startswith("--")
    ]
    hint = " " + " ".join(h for h in hints if h) if any(hints) else ""
    parser.error(f"unrecognized arguments: {' '.join(extras)}{hint}")


class _TerminalFormatter(logging.Formatter):
    def __init__(self, command: str) -> None:
        super().__init__()
        self.prefix = f"mmkuka {command}" if command else "mmkuka"

    def format(self, record: logging.LogRecord) -> str:
        return f"{self.prefix}: {record.levelname}: {record.getMessage()}"


def _log_handler(args: argparse.Namespace) -> tuple[logging.Handler, int]:
    """The terminal log handler for this command line, and the level to log at."""
    verbosity = getattr(args, "log_verbose", 0) - getattr(args, "log_quiet", 0)
    level = {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO}.get(
        max(-2, min(verbosity, 2)), logging.DEBUG if verbosity > 0 else logging.CRITICAL
    )
    handler = logging.StreamHandler(sys.stderr)
    if verbosity > 0:
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    else:
        handler.setFormatter(_TerminalFormatter(getattr(args, "command", "") or ""))
        module = sys.modules.get(getattr(getattr(args, "func", None), "__module__", ""))
        reported = tuple(getattr(module, "REPORTS_LOGGERS", ()))
        if reported:
            handler.addFilter(
                lambda r: r.levelno >= logging.ERROR or not r.name.startswith(reported)
            )
    return handler, level


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mmkuka`` console script; returns the exit status."""
    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    chosen: argparse.ArgumentParser = getattr(args, _PARSER_ATTR, parser)
    if extras:
        _unrecognized(chosen, extras)
    if getattr(args, "func", None) is None:  # no command, or a command without its action
        chosen.print_help()
        return 0
    handler, level = _log_handler(args)
    logger = logging.getLogger("mmkuka")
    previous = logger.level
    logger.setLevel(level)
    logger.addHandler(handler)
    try:
        return int(args.func(args))
    except (ConfigError, InvalidArgument) as exc:  # a command that missed one: no traceback
        return fail(args.command, exc)
    except KeyboardInterrupt:
        return 130
    finally:  # main() may run again in the same process (tests, snippets)
        logger.removeHandler(handler)
        logger.setLevel(previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
