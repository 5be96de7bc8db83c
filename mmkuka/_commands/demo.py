"""``mmkuka demo``: one complete measurement cycle against an in-process emulator.

The emulator starts on a free loopback port; the cycle runs through the KRL-named
functions exactly as a KUKA program calls them (``MM_Init_Socket``, ``MSR_SW_PROJ``,
``MSR_Start_Measure`` with an empty SN, one ``MSR_Measure_Feature`` per feature,
``MSR_Set_Piece_Info``, ``MSR_End_Measure``, looping back while the part is in
continuous mode, then ``MSR_View_Piece_Data``). Each call is printed with its request
and reply lines, OUT values and time, then the part's judgement item by item.

Exit status: 0 when every status was the success code (an NG part is still a
successful cycle), 1 when one was not, 2 when the setup failed. Output is ASCII only.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

from mmkuka import _krl as krl
from mmkuka._commands._common import fail
from mmkuka._config import DEFAULT_CONFIG_NAME, bundled_config_path
from mmkuka._errors import ConfigError, InvalidArgument
from mmkuka._status import describe
from mmkuka.emulator._cell import bundled_cell_names
from mmkuka.emulator._server import Emulator
from mmkuka.protocol.codec import WireCodec

__all__ = ["REPORTS_LOGGERS", "register", "run"]

REPORTS_LOGGERS = ("mmkuka.krl",)
"""Every call's status and reason is printed by the demo itself (see :mod:`mmkuka._cli`)."""

DEMO_NAME = "demo"
DEMO_SN = "SN0001"
# The flags of the bundled XML_Kuka_MSR.xml (<ALIVE Set_Flag>, RECEIVE Set_Flag).
ALIVE_FLAG = 20
RECV_FLAG = 30
TIME_OUT_S = 5
# The seed's example customs: the vendor says 1..8, its own example passes 10..80.
CUSTOMS = (10, 20, 30, 40, 50, 60, 70, 80)


def register(subparsers: Any) -> None:
    """Add the ``demo`` sub-command."""
    parser = subparsers.add_parser(
        "demo",
        help="run one complete KRL measurement cycle against a built-in emulator",
        description="Start the emulator on a free loopback port and run a full "
        "measurement cycle through the KRL functions, printing every call, the wire "
        "lines, the OUT values and the final judgement.",
    )
    parser.add_argument(
        "--cell",
        metavar="NAME|FILE",
        help=f"a bundled cell ({', '.join(bundled_cell_names())}) or a cell file "
        "(default: built-in)",
    )
    parser.add_argument("--profile", metavar="FILE", help="wire profile override (TOML)")
    parser.add_argument(
        "--part-id", type=int, default=1, metavar="N", help="part ID to measure (default 1)"
    )
    parser.add_argument(
        "--name", help=f"Piece_Name (default: the part's pinned name or {DEMO_NAME!r})"
    )
    parser.add_argument("--sn", default=DEMO_SN, help=f"Piece_SN given by 804 (default {DEMO_SN})")
    parser.add_argument(
        "--max-rounds",
        type=int,
        default=10,
        metavar="N",
        help="most continuous-mode rounds to run (default 10)",
    )
    parser.add_argument("--log", metavar="FILE", help="emulator JSON Lines log")
    parser.set_defaults(func=run)


def _show(data: bytes | None) -> str:
    if data is None:
        return "(nothing)"
    text = data.decode("latin-1")
    return text.replace("\r", "\\r").replace("\n", "\\n")


def _arg(value: object) -> str:
    return f'"{value}"' if isinstance(value, str) else str(value)


class _Cycle:
    """Runs and prints the KRL calls; remembers whether every status was a success."""

    def __init__(self, emulator: Emulator, session: krl.KrlSession) -> None:
        self.emulator = emulator
        self.session = session
        self.calls = 0
        self.failed: list[str] = []
        self.wire_s = 0.0

    def call(self, routine: str, function: Callable[..., Any], *args: object) -> Any:
        self.calls += 1
        print(f"[{self.calls:2d}] {routine}({', '.join(_arg(a) for a in args)})")
        start = time.perf_counter()
        out = function(*args)
        elapsed = time.perf_counter() - start
        self.wire_s += elapsed
        exchange = self.session.client.last_exchange
        if exchange is not None and exchange.routine == routine:
            print(f"     -> {_show(exchange.request)}")
            print(f"     <- {_show(exchange.reply)}")
        status = out if isinstance(out, int) else out.MSR_Status
        if isinstance(out, krl.StartMeasureOut):
            values = f"MSR_Continuous_Mode = {out.MSR_Continuous_Mode}, "
        elif isinstance(out, krl.EndMeasureOut):
            counts = ", ".join(str(c) for c in out.Failed_Count)
            values = f"Judge = {out.Judge}, Failed_Count[1..3] = [{counts}], "
        else:
            values = ""
        print(f"     {values}MSR_Status = {status} ({describe(status)})  [{elapsed * 1000:.1f} ms]")
        if status != self.emulator.profile[routine].success:
            reason = self.session.last_error
            print(f"     FAILED: {reason}")
            self.failed.append(f"{routine}: {status}")
        return out

    @property
    def ok(self) -> bool:
        return not self.failed


# Which option gave each KRL parameter the demo passes, for messages.
_OPTION_OF = {"RobotID": "--part-id", "Robot_Id": "--part-id", "Robot_ID": "--part-id",
              "Piece_Name": "--name", "Piece_SN": "--sn", "Piece_Sn": "--sn"}  # fmt: skip


def _check_calls(emulator: Emulator, part_id: int, name: str, sn: str) -> None:
    """Check every argument the cycle will pass, before the emulator starts.

    Raises:
        InvalidArgument: naming the option (``--sn``), the value and the rule.
    """
    codec = WireCodec(emulator.profile)
    customs = {f"Custom_int{n}": c for n, c in enumerate(CUSTOMS, 1)}
    calls = [
        ("MSR_Start_Measure",
         {"RobotID": part_id, "Piece_Name": name, "Piece_SN": "", "Qc_Mode": 1, **customs}),
        ("MSR_Set_Piece_Info", {"Robot_Id": part_id, "Piece_Sn": sn}),
        ("MSR_View_Piece_Data", {"Robot_Id": part_id, "Piece_Sn": sn}),
    ]  # fmt: skip
    for routine, args in calls:
        try:
            codec.validate(routine, args)
        except InvalidArgument as exc:
            parameter = exc.parameter.rsplit(".", 1)[-1]
            option = _OPTION_OF.get(parameter, parameter)
            rule = f"{exc.rule} ({routine} {parameter})"
            raise InvalidArgument(option, exc.value, rule) from None


def _cycle(emulator: Emulator, args: argparse.Namespace) -> int:
    cell = emulator.cell
    part = cell.parts.get(args.part_id)
    if part is None:
        return fail(
            "demo",
            f"--part-id {args.part_id}: not a part of the cell {cell.source} "
            f"(parts: {sorted(cell.parts) or 'none'})",
        )
    projects = [p for p in cell.projects if part.in_project(p)]
    project = cell.active_project if cell.active_project in projects else projects[0]
    name = args.name or part.name or DEMO_NAME
    features = sorted(part.features)
    try:
        _check_calls(emulator, part.part_id, name, args.sn)
    except InvalidArgument as exc:
        return fail("demo", exc)
    emulator.start()
    print(
        f"mmkuka demo: emulator on {emulator.host}:{emulator.port} "
        f"(cell {cell.source}, profile {emulator.profile.source})"
    )
    print(
        f"part ID {part.part_id}, features {features or 'none'}, project {project}, "
        f"{part.rounds} round(s)"
    )
    print()
    print(
        f'MM_Init_Socket("{DEFAULT_CONFIG_NAME}", {ALIVE_FLAG}, {RECV_FLAG}, {TIME_OUT_S}, '
        f'host="{emulator.host}", port={emulator.port})'
    )
    # The bundled XML, whatever the current directory holds: the demo must run anywhere.
    session = krl.MM_Init_Socket(
        DEFAULT_CONFIG_NAME,
        ALIVE_FLAG,
        RECV_FLAG,
        TIME_OUT_S,
        host=emulator.host,
        port=emulator.port,
        config_dir=bundled_config_path().parent,
        profile=emulator.profile,
    )
    print(f"     loaded {session.client.config.source}; Time_Out = {TIME_OUT_S} s")
    cycle = _Cycle(emulator, session)
    start = time.perf_counter()
    try:
        _run_calls(cycle, part.part_id, project, name, features, args)
    finally:
        session.close()
    total = time.perf_counter() - start
    print()
    finished = [r for r in emulator.history if r.part_id == part.part_id and not r.aborted]
    if finished:
        record = finished[-1]
        verdict = "OK" if record.judge == 1 else "NG"
        fc = ", ".join(str(c) for c in record.failed_count)
        print(
            f'Judgement: part {record.part_id} "{record.name}" SN "{record.sn}": {verdict} '
            f"(Judge {record.judge}), Failed_Count[1..3] = [{fc}], round {record.round}"
        )
        for item in record.items:
            tol = "/".join(f"{t:g}" for t in item.tolerances)
            band = "in tolerance" if not item.beyond else f"beyond tol{item.beyond}"
            print(
                f"  feature {item.feature:3d}  {item.name:<20} nominal {item.nominal:11.4f}  "
                f"value {item.value:11.4f}  deviation {item.deviation:+.4f}  "
                f"tol {tol}  {band}"
            )
    if cycle.ok:
        print(
            f"demo OK: {cycle.calls} KRL call(s), every status a success, "
            f"{total * 1000:.1f} ms in all ({cycle.wire_s * 1000:.1f} ms in the calls)"
        )
        return 0
    print(f"demo FAILED: {len(cycle.failed)} call(s) did not succeed: {'; '.join(cycle.failed)}")
    return 1


def _run_calls(
    cycle: _Cycle,
    part_id: int,
    project: int,
    name: str,
    features: list[int],
    args: argparse.Namespace,
) -> None:
    cycle.call("MSR_SW_PROJ", krl.MSR_SW_PROJ, part_id, project)
    if cycle.failed:
        return
    rounds = 0
    while True:
        rounds += 1
        start = cycle.call(
            "MSR_Start_Measure", krl.MSR_Start_Measure, part_id, name, "", 1, *CUSTOMS
        )
        if cycle.failed:
            return
        for index in features:
            cycle.call("MSR_Measure_Feature", krl.MSR_Measure_Feature, part_id, index)
        cycle.call("MSR_Set_Piece_Info", krl.MSR_Set_Piece_Info, part_id, args.sn)
        cycle.call("MSR_End_Measure", krl.MSR_End_Measure, part_id)
        if cycle.failed:
            return
        if start.MSR_Continuous_Mode == 0:
            break
        if rounds >= args.max_rounds:
            print(f"     (continuous mode: stopping after --max-rounds {args.max_rounds})")
            break
        print("     (continuous mode: back to MSR_Start_Measure)")
    cycle.call("MSR_View_Piece_Data", krl.MSR_View_Piece_Data, part_id, args.sn)


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns 0 on success, 1 if a status was not a success, 2 on bad setup."""
    if args.max_rounds < 1:
        return fail("demo", f"--max-rounds {args.max_rounds}: must be >= 1")
    try:
        emulator = Emulator(args.cell, profile=args.profile, log=args.log)
    except (ConfigError, ValueError) as exc:
        return fail("demo", exc)
    try:
        return _cycle(emulator, args)
    except (ConfigError, OSError) as exc:  # cannot bind or log; the bundled XML broken
        return fail("demo", exc)
    finally:
        emulator.stop()
