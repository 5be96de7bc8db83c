"""``mmkuka run PROGRAM.src``: run a KRL program against the emulator or a real server.

The program (and the ``.dat`` beside it) is parsed and checked first; a syntax error
or a construct mmkuka run does not execute is refused before anything is sent. Then
each executed line is shown with its number, each Mech-Mind routine with its request
and reply lines and OUT values, each motion and message, and a summary at the end.

Exit status: 0 the program reached END; 1 HALT; 2 refused before running (syntax,
unsupported construct, bad option, unusable XML or cell); 3 a runtime error stopped
it; 4 ``--max-steps`` reached; 130 stopped by Ctrl-C (or ``q`` at the ``--step``
prompt). docs/krl-runner.md is the guide.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

from mmkuka import ConfigError, describe
from mmkuka.krl_program import (
    DEFAULT_MAX_STEPS,
    DEFAULT_WAIT_TIMEOUT,
    EXIT_REFUSED,
    CalibrationEvent,
    Event,
    KrlError,
    LineEvent,
    MessageEvent,
    MotionEvent,
    PendingAction,
    Program,
    RoutineEvent,
    RunResult,
    SessionEvent,
    parse,
)
from mmkuka.krl_program import run as run_program

__all__ = ["register", "run"]

_INDENT = " " * 8


def register(subparsers: Any) -> None:
    """Add the ``run`` sub-command to ``subparsers``."""
    parser = subparsers.add_parser(
        "run",
        help="run a KRL program (.src/.dat) against the emulator or a real server",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    parser.add_argument("program", metavar="PROGRAM.src", help="the KRL program")
    parser.add_argument(
        "--xml",
        metavar="FILE",
        help="EthernetKRL XML to load instead of the one MM_Init_Socket names",
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--host", help="server address (default: the XML's <IP>)")
    where.add_argument(
        "--emulator", action="store_true", help="start the built-in emulator in this process"
    )
    parser.add_argument("--port", type=int, help="server port (default: the XML's <PORT>)")
    parser.add_argument("--cell", metavar="FILE", help="the emulator's cell file (with --emulator)")
    parser.add_argument("--profile", metavar="FILE", help="wire profile override (TOML)")
    parser.add_argument(
        "--step", action="store_true", help="wait for Enter before each motion or routine"
    )
    parser.add_argument("--trace", metavar="FILE", help="append a JSON Lines trace of the wire")
    parser.add_argument(
        "--max-steps",
        type=int,
        default=DEFAULT_MAX_STEPS,
        metavar="N",
        help="stop after N statements; 0 = no limit (default: %(default)s)",
    )
    parser.add_argument(
        "--wait-timeout",
        type=float,
        default=DEFAULT_WAIT_TIMEOUT,
        metavar="SECONDS",
        help="how long a false WAIT FOR waits before stopping the run (default: %(default)s)",
    )
    parser.add_argument(
        "--no-wait", action="store_true", help="WAIT SEC and MM_Calib's Wait_time take no time"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="ASSIGNMENT",
        dest="settings",
        help="set a signal or .dat variable before the start, e.g. '$IN[3]=TRUE' (repeatable)",
    )
    parser.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="do not show each line, only routines and the summary",
    )
    parser.set_defaults(func=run)


def _show(data: bytes | None) -> str:
    if data is None:
        return "(nothing)"
    return data.decode("latin-1").replace("\r", "\\r").replace("\n", "\\n")


class _Printer:
    """Prints the events of a run as the pendant's step view would show them."""

    def __init__(self, program: Program, quiet: bool) -> None:
        self.main = program.main.name
        self.quiet = quiet

    def __call__(self, event: Event) -> None:
        if isinstance(event, LineEvent):
            if not self.quiet:
                where = "" if event.routine == self.main else f"[{event.routine}] "
                print(f"{event.line:5d}  {where}{event.text}", flush=True)
        elif isinstance(event, SessionEvent):
            print(f"{_INDENT}loaded {event.xml}; Time_Out {event.time_out:g} s")
            where = f"{event.host}:{event.port} ({event.origin})"
            print(f"{_INDENT}connecting to {where} for each routine")
        elif isinstance(event, RoutineEvent):
            call = event.call
            if call.status is None:
                return
            if call.request is not None:
                print(f"{_INDENT}-> {_show(call.request)}")
                print(f"{_INDENT}<- {_show(call.reply)}")
            outs = ", ".join(
                f"{n}[1..3] = {list(v)}" if isinstance(v, tuple) else f"{n} = {v}"
                for n, v in call.outputs
            )
            print(f"{_INDENT}{outs} ({describe(call.status)})  [{call.seconds * 1000:.1f} ms]")
            if call.error is not None and call.status == -99:  # a server code says it all
                print(f"{_INDENT}reason: {call.error}")
        elif isinstance(event, MotionEvent):
            motion = event.motion
            reached = "" if motion.reached else "  NOT reached"
            options = f" {' '.join(motion.options)}" if motion.options else ""
            print(f"{_INDENT}robot: {motion.kind} to {motion.target}{options}{reached}")
        elif isinstance(event, CalibrationEvent):
            step = event.step
            label = "end pose " if step.final else f"point {step.n:2d}"
            result = "reached" if step.reached else "NOT reached"
            print(f"{_INDENT}{label}: {step.kind.name} to {step.target} {result}")
        elif isinstance(event, MessageEvent):
            message = event.message
            number = f" #{message.number}" if message.number is not None else ""
            module = f" ({message.module}{number})" if message.module or number else ""
            print(f"{_INDENT}[{message.routine}]{module} {message.text}")


def _ask(action: PendingAction) -> bool:
    try:
        answer = input(
            f"  step: line {action.line} ({action.kind}): {action.text}  [Enter = run, q = stop] "
        )
    except EOFError:
        print()
        return False
    return answer.strip().lower() not in ("q", "quit", "stop")


@contextlib.contextmanager
def _ctrl_c(stop: threading.Event) -> Iterator[None]:
    """The first Ctrl-C asks the program to stop between statements; the second interrupts."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        print(
            "\n(Ctrl-C: stopping before the next statement; Ctrl-C again to interrupt)",
            file=sys.stderr,
        )

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _summary(result: RunResult) -> None:
    print()
    took = f"{result.steps} step(s) in {result.seconds:.2f} s"
    print(f"--- {result.reason} (exit {result.exit_code}): {took}")
    routines = list(result.calls)
    if routines:
        print(f"routines: {len(routines)} call(s)")
        counts = Counter(c.routine for c in routines)
        for name in dict.fromkeys(c.routine for c in routines):
            statuses = Counter(
                c.status for c in routines if c.routine == name and c.status is not None
            )
            shown = ", ".join(f"{s} x{n}" for s, n in statuses.items())
            print(f"  {name:<20} {counts[name]:3d}  {shown}".rstrip())
    program_moves = [m for m in result.motions if m.source == "program"]
    calib_moves = len(result.motions) - len(program_moves)
    if result.motions:
        kinds = Counter(m.kind for m in program_moves)
        shown = ", ".join(f"{k} {n}" for k, n in kinds.items())
        extra = f"; MM_Calib moves {calib_moves}" if calib_moves else ""
        print(f"motions: {len(program_moves)}{f' ({shown})' if shown else ''}{extra}")
    if result.messages:
        print(f"messages: {len(result.messages)}")


def run(args: argparse.Namespace) -> int:
    """Run the program; returns the exit status."""
    if args.cell and not args.emulator:
        print("mmkuka run: --cell needs --emulator", file=sys.stderr)
        return EXIT_REFUSED
    if args.max_steps < 0 or not 0 <= args.wait_timeout <= 3600:
        print("mmkuka run: --max-steps must be >= 0 and --wait-timeout 0..3600 s", file=sys.stderr)
        return EXIT_REFUSED
    try:
        program = parse(args.program)
    except KrlError as exc:
        print(f"mmkuka run: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    dat = f" (+ {Path(program.dat_path).name})" if program.dat_path else ""
    print(
        f"mmkuka run: {program.path}{dat}: {program.main.name}, {len(program.routines)} routine(s)"
    )
    for warning in program.warnings:
        print(warning, file=sys.stderr)
    with contextlib.ExitStack() as stack:
        host, port, origin = args.host, args.port, None
        if args.emulator:
            from mmkuka.emulator import Emulator  # only when asked: a real cell needs none of it

            try:
                emulator = stack.enter_context(Emulator(args.cell, profile=args.profile))
            except (ConfigError, ValueError, OSError) as exc:
                print(f"mmkuka run: emulator: {exc}", file=sys.stderr)
                return EXIT_REFUSED
            host, port, origin = emulator.host, emulator.port, "in-process emulator"
            cell = args.cell or "built-in cell"
            print(f"in-process emulator on {host}:{port} ({cell})")
        stop = threading.Event()
        stack.enter_context(_ctrl_c(stop))
        try:
            result = run_program(
                program, host=host, port=port, origin=origin, xml=args.xml, profile=args.profile,
                settings=args.settings, trace=args.trace,
                max_steps=args.max_steps or None, wait_timeout=args.wait_timeout,
                sleep=None if args.no_wait else time.sleep, stop=stop,
                observer=_Printer(program, args.quiet), before=_ask if args.step else None,
            )  # fmt: skip
        except (KrlError, ConfigError, ValueError) as exc:
            print(f"mmkuka run: {exc}", file=sys.stderr)
            return EXIT_REFUSED
    _summary(result)
    if result.error is not None:
        print(f"mmkuka run: {result.error}", file=sys.stderr)
    return result.exit_code
