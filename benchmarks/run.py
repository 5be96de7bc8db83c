"""mmkuka against the raw-socket floor, side by side in one run (issues 7 and 12).

    PYTHONPATH=. python benchmarks/run.py             # the full run (about 8 minutes)
    PYTHONPATH=. python benchmarks/run.py --quick     # under 30 s
    PYTHONPATH=. python benchmarks/run.py --iterations 20000 --cycles 20 --json out.json
    PYTHONPATH=. python benchmarks/run.py --sections emulator   # the emulator's only

The client sections (issue 7) share one minimal server; the emulator sections (issue
12: its own cost against a bare ``asyncio.Protocol`` server on each event loop, its
fairness under pipelining clients, the 99-part cell, its memory with the caps full)
each start fresh servers, in A/B rounds where they compare, with TIME_WAIT sockets
drained before each round.

Everything runs on 127.0.0.1. Placement, so that no server shares the client's GIL:

* the minimal raw-socket server, the bare ``asyncio.Protocol`` server and the emulator
  (``mmkuka emulator --port 0``, the real command line) each run in their own process
  (``benchmarks/servers.py``), stopped on every path (also Ctrl-C); they exit on their
  own if this process dies (their stdin closes);
* every client (the raw-socket baseline, the Client and KRL layers, the 99 cell
  threads) runs in this process; ``import mmkuka`` is timed in fresh subprocesses;
* ``--placement split`` (default): this process is pinned to one CPU and the servers
  to another, as robot and IPC are two machines, and so that the scheduler cannot put
  one server next to the client and the other not (that alone moves a loopback round
  trip between ~15 and ~85 µs on a 2-CPU VM). ``shared`` pins everything to one CPU
  (the CPU-cost view: every µs of Python shows), ``os`` pins nothing.

The baseline client is the leanest timed one: ``socket()``, ``settimeout``,
``connect`` to the address (no name lookup), ``TCP_NODELAY``, ``sendall``, ``recv``
until LF, ``close``. The minimal server answers ``802,8101\r\n`` to every line.

Each comparison is a pair of call functions measured in *interleaved* batches (A B,
B A, A B, ...; ``BATCH`` calls each) so that machine drift (other jobs, frequency
changes) falls on both sides alike; the ratio is taken between the two medians of the
same pair. Latency is per call, ``time.perf_counter_ns`` around the call, garbage
collection left on.

Exit status: 0 when every section ran (targets missed are reported as MISS, not as a
failure, unless ``--strict``); 1 when a section failed or a call got a wrong answer.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import platform
import re
import select
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if (ROOT / "mmkuka" / "__init__.py").is_file():
    sys.path.insert(0, str(ROOT))  # benchmark the checkout this script lives in

HOST = "127.0.0.1"  # loopback only, always
REQUEST = b"802,1,1\r\n"
REPLY = b"802,8101\r\n"
XML_NAME = "XML_Kuka_MSR"
ALIVE_FLAG, RECV_FLAG = 20, 30  # the bundled XML's flags
TIME_OUT = 5.0  # seconds per call (MM_Init_Socket's Time_Out)
CELL_TIME_OUT = 10.0  # per call in the 99-thread cell (a loaded 2-core machine)
BATCH = 50  # calls per interleaved batch
PARTS = 99
FEATURES = 10  # ten 802 per cycle

# Targets of issue 7 §2.
# Targets (ratio to the raw-socket client on the same server, same run).
KRL_PER_COMMAND_MAX = 1.10  # a KRL routine, a connection per command
CLIENT_PERSISTENT_MAX = 1.15  # the Client on one persistent connection
PER_COMMAND_MAX = 1.25  # the others (Client per-command, KRL persistent: not tightened)
AIO_PER_COMMAND_MAX = 1.15  # AsyncClient against the minimal asyncio client
PERSISTENT_MAX = 1.5
EMULATOR_MAX = 2.0
WEB_MAX = 1.10  # issue 14: a web page open costs the emulator at most 10 %
IMPORT_MAX_MS = 150.0
# Targets of issue 12 (the emulator service).
EMULATOR_VS_BARE_MAX = 1.15
UVLOOP_PER_COMMAND_MAX = 1.5
UVLOOP_PERSISTENT_MAX = 1.2
FAIRNESS_P99_MAX_MS = 50.0
CELL_BEFORE = "340–575 cycles/s before issue 12"
RSS_GROWTH_MAX = 1 << 20  # bytes: "flat"


class BenchError(Exception):
    """A call got a wrong answer, or a server misbehaved: the run is not valid."""


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    paths = [str(ROOT), *filter(None, env.get("PYTHONPATH", "").split(os.pathsep))]
    env["PYTHONPATH"] = os.pathsep.join(paths)
    return env


def config_dir() -> str | None:
    """Where the bundled XML is (the checkout), else let the library find it."""
    return str(ROOT) if (ROOT / f"{XML_NAME}.xml").is_file() else None


# ------------------------------------------------------------------------ servers


class Server:
    """A server of ``benchmarks/servers.py`` in its own process; always stopped."""

    def __init__(
        self, kind: str, *args: str, cpus: set[int] | None = None, root: Path | None = None
    ) -> None:
        self.kind = kind
        self.args = args
        self.cpus = cpus
        self.root = root  # another checkout whose mmkuka the server imports (before/after)
        self.port = 0
        self.web_port = 0  # with --web: the web view's port
        self._proc: subprocess.Popen[bytes] | None = None
        self._errors = tempfile.TemporaryFile()  # noqa: SIM115 - closed by stop()

    @property
    def address(self) -> tuple[str, int]:
        return (HOST, self.port)

    def start(self, timeout: float = 30.0) -> Server:
        pin = ["--cpus", ",".join(map(str, sorted(self.cpus)))] if self.cpus else []
        cmd = [sys.executable, str(HERE / "servers.py"), *pin, self.kind, *self.args]
        env = child_env()
        if self.root is not None:
            env["PYTHONPATH"] = str(self.root)
        self._proc = proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._errors, env=env,
        )  # fmt: skip
        assert proc.stdout is not None
        fd = proc.stdout.fileno()
        seen = b""
        deadline = time.monotonic() + timeout
        for _ in range(1000):  # bounded: a line arrives in a few reads
            match = re.search(rb"listening on ([0-9.]+):(\d+)\s", seen)
            web = re.search(rb"web view: http://[0-9.]+:(\d+)/", seen)
            if match and "--web" in self.args and not web:
                match = None  # the web view's line comes next
            elif web:
                self.web_port = int(web.group(1))
            if match:
                if match.group(1).decode() != HOST:
                    raise BenchError(f"{self.kind} server bound {match.group(1)!r}, not {HOST}")
                self.port = int(match.group(2))
                return self
            remaining = deadline - time.monotonic()
            if remaining <= 0 or proc.poll() is not None:
                break
            readable, _, _ = select.select([fd], [], [], remaining)
            if readable:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                seen += chunk
        self.stop()
        raise BenchError(f"{self.kind} server did not start: {seen!r} {self.stderr()}")

    def _proc_file(self, name: str) -> str:
        """The server process's ``/proc/PID/NAME``; empty when there is none (not Linux)."""
        proc = self._proc
        if proc is None:
            return ""
        try:
            with open(f"/proc/{proc.pid}/{name}", encoding="ascii") as file:
                return file.read()
        except OSError:
            return ""

    def rss(self) -> int:
        """Resident memory of the server process, bytes (0 where /proc is missing)."""
        for row in self._proc_file("status").splitlines():
            if row.startswith("VmRSS:"):
                return int(row.split()[1]) * 1024
        return 0

    def cpu_seconds(self) -> float:
        """CPU time (user + system) used by the server process so far."""
        fields = self._proc_file("stat").rsplit(")", 1)[-1].split()
        if len(fields) < 13:  # not Linux: no server CPU figures
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stderr(self) -> str:
        self._errors.seek(0)
        return self._errors.read()[-2000:].decode("utf-8", "replace")

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.communicate(timeout=10)  # closes stdin: the server's watchdog fires
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate(timeout=10)
        finally:
            self._errors.close()

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def write_cell(path: Path) -> None:
    """A cell of 99 parts with features 1..10 each, every part in project 1."""
    lines = ['name = "bench-99-parts"', "projects = [1]", "active_project = 1", ""]
    for part in range(1, PARTS + 1):
        lines += [f"[parts.{part}]", "rounds = 1"]
        for feature in range(1, FEATURES + 1):
            lines += [
                f"[[parts.{part}.features.{feature}.items]]",
                'name = "size"', "nominal = 10.0", "tol1 = 0.1", "tol2 = 0.2", "tol3 = 0.3",
            ]  # fmt: skip
    path.write_text("\n".join(lines) + "\n", encoding="ascii")


# ------------------------------------------------------------------- call functions

Call = Callable[[], None]


def _read_reply(sock: socket.socket) -> bytes:
    data = sock.recv(256)
    for _ in range(64):  # bounded; one recv is the rule on loopback
        if not data or data.endswith(b"\n"):
            break
        more = sock.recv(256)
        if not more:
            break
        data += more
    return data


def raw_connect(address: tuple[str, int]) -> socket.socket:
    """The leanest timed connect: no name lookup, no retry, Nagle off."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.settimeout(TIME_OUT)
        sock.connect(address)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except BaseException:
        sock.close()
        raise
    return sock


def raw_per_command(address: tuple[str, int]) -> Call:
    """The floor: connect, send one line, read one line, close (the KUKA way)."""

    def call() -> None:
        sock = raw_connect(address)
        try:
            sock.sendall(REQUEST)
            reply = _read_reply(sock)
        finally:
            sock.close()
        if reply != REPLY:
            raise BenchError(f"raw client got {reply!r} from {address}")

    return call


class RawPersistent:
    """The floor on one connection: send one line, read one line."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.sock = raw_connect(address)

    def __call__(self) -> None:
        self.sock.sendall(REQUEST)
        reply = _read_reply(self.sock)
        if reply != REPLY:
            raise BenchError(f"raw client got {reply!r} from {self.address}")

    def close(self) -> None:
        self.sock.close()


def raw_exchange(address: tuple[str, int], line: bytes) -> bytes:
    with raw_connect(address) as sock:
        sock.sendall(line)
        return _read_reply(sock)


@contextlib.contextmanager
def krl_session(address: tuple[str, int], persistent: bool) -> Iterator[Any]:
    from mmkuka import MM_Init_Socket

    session = MM_Init_Socket(
        XML_NAME, ALIVE_FLAG, RECV_FLAG, TIME_OUT, host=address[0], port=address[1],
        config_dir=config_dir(), persistent=persistent,
    )  # fmt: skip
    try:
        yield session
    finally:
        session.close()


def krl_call(session: Any) -> Call:
    measure = session.MSR_Measure_Feature

    def call() -> None:
        status = measure(1, 1)
        if status != 8101:
            raise BenchError(f"MSR_Measure_Feature -> {status} ({session.last_error})")

    return call


@contextlib.contextmanager
def client(address: tuple[str, int], persistent: bool) -> Iterator[Any]:
    from mmkuka import Client

    with Client(
        XML_NAME, host=address[0], port=address[1], timeout=TIME_OUT, persistent=persistent,
        config_dir=config_dir(),
    ) as made:  # fmt: skip
        yield made


def client_call(made: Any) -> Call:
    measure = made.measure_feature

    def call() -> None:
        measure(1, 1)  # raises on anything but 8101

    return call


# ------------------------------------------------------------------------ sampling


class Side:
    """One side of a pair: the call, and what was measured while it ran.

    Attributes:
        ns: latency of every kept call.
        cpu_ns: CPU time of this (the client) thread over the kept calls.
        server_cpu_s: CPU time of ``server``'s process over the kept calls.
    """

    def __init__(self, fn: Call, server: Server | None = None) -> None:
        self.fn = fn
        self.server = server
        self.ns: list[int] = []
        self.cpu_ns = 0
        self.server_cpu_s = 0.0

    def run(self, count: int, keep: bool = True) -> None:
        fn, clock, out = self.fn, time.perf_counter_ns, self.ns
        server_before = self.server.cpu_seconds() if self.server is not None else 0.0
        cpu_before = time.thread_time_ns()
        if keep:
            for _ in range(count):
                start = clock()
                fn()
                out.append(clock() - start)
        else:
            for _ in range(count):
                fn()
        if keep:
            self.cpu_ns += time.thread_time_ns() - cpu_before
            if self.server is not None:
                self.server_cpu_s += self.server.cpu_seconds() - server_before

    def cpu_us(self) -> float:
        """Client CPU per call, µs."""
        return self.cpu_ns / max(1, len(self.ns)) / 1000

    def server_cpu_us(self) -> float:
        """Server CPU per call, µs (tick-based accounting: a long run is needed)."""
        return self.server_cpu_s / max(1, len(self.ns)) * 1e6


def interleaved(a: Side, b: Side, calls: int, budget_s: float) -> tuple[Side, Side]:
    """Measure ``a`` and ``b`` in alternating batches (A B, B A, ...) of ``BATCH`` calls."""
    gc.collect()
    a.run(BATCH, keep=False)  # warm-up
    b.run(BATCH, keep=False)
    deadline = time.monotonic() + budget_s
    for n in range(max(2, math.ceil(calls / BATCH))):
        # Neither side is always the one that runs right after the other.
        first, second = (a, b) if n % 2 == 0 else (b, a)
        first.run(BATCH)
        second.run(BATCH)
        if time.monotonic() > deadline:
            break
    return a, b


def median(values: Sequence[float]) -> float:
    return float(statistics.median(values))


def p99(values: Sequence[float]) -> float:
    ordered = sorted(values)
    return float(ordered[max(0, math.ceil(0.99 * len(ordered)) - 1)])


def us(ns: float) -> str:
    return f"{ns / 1000:.1f} µs"


def ms(ns: float) -> str:
    return f"{ns / 1e6:.2f} ms"


# --------------------------------------------------------------------------- table


class Table:
    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []
        self.failed = False

    def add(
        self,
        label: str,
        measured: str,
        baseline: str = "—",
        ratio: str = "—",
        target: str = "—",
        ok: bool | None = None,
        **data: Any,
    ) -> None:
        result = "—" if ok is None else ("PASS" if ok else "MISS")
        self.rows.append(
            dict(row=label, measured=measured, baseline=baseline, ratio=ratio, target=target,
                 result=result, data=data)
        )  # fmt: skip

    def error(self, label: str, exc: BaseException) -> None:
        self.failed = True
        self.rows.append(
            dict(row=label, measured=f"{type(exc).__name__}: {exc}"[:200], baseline="—",
                 ratio="—", target="—", result="ERROR", data={})
        )  # fmt: skip

    def render(self) -> str:
        heads = ["row", "measured", "baseline", "ratio", "target", "result"]
        cells = [[str(r[h]) for h in heads] for r in self.rows]
        widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]

        def line(values: Sequence[str]) -> str:
            return "| " + " | ".join(v.ljust(w) for v, w in zip(values, widths, strict=True)) + " |"

        rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
        return "\n".join([line(heads), rule, *(line(c) for c in cells)])


def add_pair(
    table: Table,
    label: str,
    base: Side,
    cand: Side,
    limit: float,
    server_side: bool = False,
    base_label: str | None = None,
) -> None:
    """A row comparing ``cand`` with ``base``; CPU per call of the client or the server."""
    bm, bp, cm, cp = median(base.ns), p99(base.ns), median(cand.ns), p99(cand.ns)
    ratio = cm / bm
    if server_side:
        cpu, base_cpu = cand.server_cpu_us(), base.server_cpu_us()
        what = "server CPU"
    else:
        cpu, base_cpu = cand.cpu_us(), base.cpu_us()
        what = "client CPU"
    if base_label is None:
        base_label = "minimal server" if server_side else "baseline"
    table.add(
        label,
        f"median {us(cm)}, p99 {us(cp)}; {what} {cpu:.0f} µs/call (n={len(cand.ns)})",
        f"{base_label} {us(bm)}, p99 {us(bp)}; {what} {base_cpu:.0f} µs",
        f"{ratio:.2f}× (p99 {cp / bp:.2f}×)",
        f"≤ {limit:g}×",
        ratio <= limit,
        median_us=cm / 1000, p99_us=cp / 1000, baseline_median_us=bm / 1000,
        baseline_p99_us=bp / 1000, ratio_median=ratio, calls=len(cand.ns),
        cpu_us=cpu, baseline_cpu_us=base_cpu, cpu_of="server" if server_side else "client",
    )  # fmt: skip


# ------------------------------------------------------------------------ sections


def section(table: Table, label: str) -> Callable[[Callable[[], None]], None]:
    """Run a section; a failure becomes an ERROR row and the run goes on."""

    def run(body: Callable[[], None]) -> None:
        log(f"-- {label}")
        try:
            body()
        except Exception as exc:
            table.error(label, exc)

    return run


def startup(table: Table, runs: int) -> float:
    """Time ``import mmkuka`` in fresh processes; returns the first ``MM_Init_Socket``."""
    code = (
        "import time; t0 = time.perf_counter(); import mmkuka; t1 = time.perf_counter(); "
        "mmkuka.MM_Init_Socket('XML_Kuka_MSR', 20, 30, 5, host='127.0.0.1', port=4000, "
        f"config_dir={config_dir()!r}); t2 = time.perf_counter(); print(t1 - t0, t2 - t1)"
    )
    cache = tempfile.mkdtemp(prefix="mmkuka-bench-pyc-")
    try:
        env = child_env()
        # Measure what an installed package does: byte code compiled once and cached
        # (in a private cache, so nothing is written to the checkout or the venv).
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = cache
        imports: list[float] = []
        inits: list[float] = []
        for n in range(runs + 1):
            done = subprocess.run(
                [sys.executable, "-c", code], env=env, capture_output=True, text=True,
                timeout=60, check=True,
            )  # fmt: skip
            first, second = (float(v) for v in done.stdout.split())
            if n:  # run 0 fills the byte-code cache
                imports.append(first * 1e9)
                inits.append(second * 1e9)
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    im = median(imports)
    table.add(
        "import mmkuka",
        f"median {ms(im)} of {runs} fresh processes (max {ms(max(imports))})",
        target=f"< {IMPORT_MAX_MS:g} ms",
        ok=im / 1e6 < IMPORT_MAX_MS,
        median_ms=im / 1e6, runs_ms=[v / 1e6 for v in imports],
    )  # fmt: skip
    return median(inits)


def init_socket(table: Table, address: tuple[str, int], runs: int, first_ns: float) -> None:
    from mmkuka import MM_Init_Socket

    samples: list[int] = []
    for _ in range(runs):
        start = time.perf_counter_ns()
        session = MM_Init_Socket(
            XML_NAME, ALIVE_FLAG, RECV_FLAG, TIME_OUT, host=address[0], port=address[1],
            config_dir=config_dir(),
        )  # fmt: skip
        samples.append(time.perf_counter_ns() - start)
        session.close()
    first = f"first call in a fresh process {ms(first_ns)}; " if first_ns else ""
    table.add(
        "MM_Init_Socket",
        f"{first}then median {ms(median(samples))}, p99 {ms(p99(samples))} (n={runs})",
        target="none set (info)",
        first_ms=first_ns / 1e6, median_ms=median(samples) / 1e6, p99_ms=p99(samples) / 1e6,
    )  # fmt: skip


Result = tuple[str, "Side", "Side", float]  # (row label, baseline, candidate, target)


def layer_pairs(address: tuple[str, int], calls: int, budget: float) -> list[Result]:
    """KRL and Client, per-command and persistent, each against the raw client."""
    results: list[Result] = []
    for persistent in (False, True):
        mode = "persistent" if persistent else "per-command"
        for layer in ("KRL", "Client"):
            if persistent:
                limit = CLIENT_PERSISTENT_MAX if layer == "Client" else PERSISTENT_MAX
            else:
                limit = KRL_PER_COMMAND_MAX if layer == "KRL" else PER_COMMAND_MAX
            log(f"   {layer} {mode} vs baseline")
            with contextlib.ExitStack() as stack:
                if persistent:
                    raw = RawPersistent(address)
                    stack.callback(raw.close)
                    base = Side(raw)
                else:
                    base = Side(raw_per_command(address))
                if layer == "KRL":
                    cand = Side(krl_call(stack.enter_context(krl_session(address, persistent))))
                else:
                    cand = Side(client_call(stack.enter_context(client(address, persistent))))
                interleaved(base, cand, calls, budget)
            results.append((f"{layer} {mode}", base, cand, limit))
    return results


def client_round(address: tuple[str, int], calls: int, budget: float) -> list[Result]:
    """One round of the client comparisons, sync and asyncio, in this process."""
    return layer_pairs(address, calls, budget) + aio_pairs(address, calls, budget)


def client_round_in_process(address: tuple[str, int], calls: int, budget: float) -> list[Result]:
    """:func:`client_round` in a fresh Python process (its own imports, heap and
    caches, so that one process's memory layout does not weigh on every round); it
    inherits this process's CPU placement."""
    command = [sys.executable, str(Path(__file__).resolve()), "--client-round",
               f"{address[0]}:{address[1]}", "--iterations", str(calls),
               "--pair-budget", str(budget)]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=16 * budget + 120)
    sys.stderr.write(done.stderr)  # its progress lines
    if done.returncode != 0:
        raise BenchError(f"a client round failed (exit {done.returncode})")
    results: list[Result] = []
    for row in json.loads(done.stdout):
        base, cand = Side(lambda: None), Side(lambda: None)
        for side, measured in ((base, row["base"]), (cand, row["cand"])):
            side.ns, side.cpu_ns = measured["ns"], measured["cpu_ns"]
        results.append((row["label"], base, cand, row["limit"]))
    return results


def client_rounds(
    table: Table,
    cpus: set[int] | None,
    calls: int,
    rounds: int,
    budget: float,
    tw: tuple[int, float],
) -> None:
    """The client layers (sync and asyncio) against their floors: A/B pairs in rounds,
    each in a fresh client process against a fresh minimal server process, TIME_WAIT
    settled first; the median of the per-round ratios reported."""
    groups: dict[str, Rounds] = {}
    floors: dict[str, list[Side]] = {}
    waits: list[int | None] = []
    for number in range(rounds):
        waits.append(settle_time_wait(*tw))
        log(f"   round {number + 1}/{rounds} (TIME_WAIT {waits[-1]})")
        with Server("minimal", cpus=cpus) as minimal:
            results = client_round_in_process(minimal.address, calls, budget)
        for label, base, cand, limit in results:
            floor = "aio baseline" if label.startswith("aio") else "baseline"
            mode = "persistent" if label.endswith("persistent") else "per-command"
            floors.setdefault(f"{floor} {mode}", []).append(base)
            groups.setdefault(label, Rounds(label, floor, limit, cpu_of="client")).add(base, cand)
    for label, sides in floors.items():
        ns = [t for side in sides for t in side.ns]
        cpu = median([side.cpu_us() for side in sides])
        asyncio_floor = label.startswith("aio")
        table.add(
            label,
            f"median {us(median(ns))}, p99 {us(p99(ns))}; client CPU {cpu:.0f} µs/call "
            f"(n={len(ns)}, {len(sides)} pairs)",
            target="the floor: minimal asyncio client ↔ minimal server" if asyncio_floor
            else "the floor: raw client ↔ minimal server",
            median_us=median(ns) / 1000, p99_us=p99(ns) / 1000, calls=len(ns), cpu_us=cpu,
        )  # fmt: skip
    for group in groups.values():
        group.report(table, waits)


def server_pair(
    base_server: Server, cand_server: Server, persistent: bool, calls: int, budget: float
) -> tuple[Side, Side]:
    """The raw client against two servers, interleaved; their server CPU recorded."""
    with contextlib.ExitStack() as stack:
        if persistent:
            raw_base = RawPersistent(base_server.address)
            stack.callback(raw_base.close)
            raw_cand = RawPersistent(cand_server.address)
            stack.callback(raw_cand.close)
            base, cand = Side(raw_base, base_server), Side(raw_cand, cand_server)
        else:
            base = Side(raw_per_command(base_server.address), base_server)
            cand = Side(raw_per_command(cand_server.address), cand_server)
        return interleaved(base, cand, calls, budget)


SSE_READER = r"""
import socket, sys, threading, time
sock = socket.create_connection(("127.0.0.1", int(sys.argv[1])), timeout=30)
sock.sendall(b"GET /events HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
stop = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
got = updates = entries = 0
sock.settimeout(0.25)
deadline = time.monotonic() + 1800
while not stop.is_set() and time.monotonic() < deadline:
    try:
        chunk = sock.recv(1 << 20)
    except TimeoutError:
        continue
    if not chunk:
        break
    got += len(chunk)
    updates += chunk.count(b"event: update")
    entries += chunk.count(b'"seq":')
print(got, updates, entries, flush=True)
"""


def web_page_open(port: int, timeout: float = 10.0) -> bool:
    """True once the web view counts an open page (its /api/state lists it)."""
    import http.client

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:  # bounded
        conn = http.client.HTTPConnection(HOST, port, timeout=5)
        try:
            conn.request("GET", "/api/state")
            if json.loads(conn.getresponse().read())["pages"]:
                return True
        except (OSError, ValueError, KeyError):
            pass
        finally:
            conn.close()
        time.sleep(0.05)
    return False


def web_view_cost(
    table: Table, cell_file: Path, calls: int, budget: float, cpus: set[int] | None
) -> None:
    """The emulator with ``--web`` and a page streaming, against the same without."""
    import importlib.util

    if importlib.util.find_spec("aiohttp") is None:
        table.add("web view", 'skipped: aiohttp is not installed (pip install "mmkuka[web]")')
        return
    with contextlib.ExitStack() as stack:
        plain = stack.enter_context(Server("emulator", "--cell", str(cell_file), cpus=cpus))
        web = stack.enter_context(
            Server("emulator", "--cell", str(cell_file), "--web", f"{HOST}:0", cpus=cpus)
        )
        for server in (plain, web):  # part 1's task open, as in emulator_pairs
            if not raw_exchange(server.address, b"801,1,bench,,1,0,0,0,0,0,0,0,0\r\n").startswith(
                b"801,8100,"
            ):
                raise BenchError(f"{server.kind} did not open a task")
        reader = subprocess.Popen(
            [sys.executable, "-c", SSE_READER, str(web.web_port)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        stack.callback(lambda: reader.poll() is None and reader.kill())
        if not web_page_open(web.web_port):
            raise BenchError("the benchmark's page did not connect to the web view")
        for persistent in (False, True):
            mode = "persistent" if persistent else "per-command"
            log(f"   emulator with a web page open vs without, {mode}")
            base, cand = server_pair(plain, web, persistent, calls, budget)
            add_pair(table, f"web view {mode}", base, cand, WEB_MAX, True, "no --web")
        assert reader.stdin is not None
        out, _ = reader.communicate("", timeout=30)
        got, updates, entries = (int(v) for v in out.split())
        if not updates or not entries:
            raise BenchError(f"the page received no updates ({got} bytes)")
        table.add(
            "web view page",
            f"streamed {got / 2**20:.1f} MiB: {updates} updates, {entries} log entries",
            target="the log streamed during the run (info)",
            bytes=got, updates=updates, entries=entries,
        )  # fmt: skip


# ----------------------------------------------------- the emulator service (issue 12)
#
# Each section starts its own servers, fresh, so that nothing one section left behind
# (a server's heap, TIME_WAIT sockets, a warmed cache) weighs on another.


def time_wait() -> int | None:
    """Sockets in TIME_WAIT on this machine (``/proc/net/sockstat``), None if unknown."""
    try:
        with open("/proc/net/sockstat", encoding="ascii") as stat:
            for row in stat:
                if row.startswith("TCP:"):
                    fields = row.split()
                    return int(fields[fields.index("tw") + 1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def settle_time_wait(cap: int, wait_s: float) -> int | None:
    """Wait (at most ``wait_s``) until at most ``cap`` sockets are in TIME_WAIT.

    Thousands of them (left by the per-command pairs) slow every later connect and
    accept: the same code measured 1.26x with 83,000 and 1.11x with none. Returns the
    count when the wait ended.
    """
    deadline = time.monotonic() + wait_s
    count = time_wait()
    while count is not None and count > cap and time.monotonic() < deadline:
        time.sleep(0.5)
        count = time_wait()
    return count


def event_loops(emulator_root: Path | None) -> list[str]:
    """The loops to measure: asyncio's, and uvloop's when it is installed (and the
    emulator measured is this checkout's: an older one has no ``--loop``)."""
    if emulator_root is not None:
        return ["asyncio"]
    try:
        import uvloop  # noqa: F401
    except ImportError:
        return ["asyncio"]
    return ["asyncio", "uvloop"]


def emulator_server(
    cell_file: Path, loop: str, cpus: set[int] | None, root: Path | None, *extra: str
) -> Server:
    knows_loops = root is None or "--loop" in (
        root / "mmkuka" / "_commands" / "emulator.py"
    ).read_text(encoding="utf-8", errors="replace")
    loop_args = ("--loop", loop) if knows_loops else ()  # an older checkout: asyncio only
    return Server("emulator", "--cell", str(cell_file), *loop_args, *extra, cpus=cpus, root=root)


def open_bench_task(emulator: Server) -> None:
    """Part 1 needs an open task for 802 to answer 8101, as on the minimal server."""
    opened = raw_exchange(emulator.address, b"801,1,bench,,1,0,0,0,0,0,0,0,0\r\n")
    if not opened.startswith(b"801,8100,"):
        raise BenchError(f"emulator answered {opened!r} to 801")


def pair(base_server: Server, cand_server: Server, persistent: bool, calls: int,
         budget: float) -> tuple[Side, Side]:  # fmt: skip
    """The raw client against two servers, interleaved."""
    with contextlib.ExitStack() as stack:
        if persistent:
            a, b = RawPersistent(base_server.address), RawPersistent(cand_server.address)
            stack.callback(a.close)
            stack.callback(b.close)
            base, cand = Side(a, base_server), Side(b, cand_server)
        else:
            base = Side(raw_per_command(base_server.address), base_server)
            cand = Side(raw_per_command(cand_server.address), cand_server)
        interleaved(base, cand, calls, budget)
    return base, cand


class Rounds:
    """One comparison measured over several rounds, each with fresh server processes."""

    def __init__(
        self, label: str, base_label: str, limit: float | None, cpu_of: str = "server"
    ) -> None:
        self.label = label
        self.base_label = base_label
        self.limit = limit
        self.cpu_of = cpu_of  # whose CPU per call the row shows: "server" or "client"
        self.pairs: list[tuple[Side, Side]] = []

    def add(self, base: Side, cand: Side) -> None:
        self.pairs.append((base, cand))

    def report(self, table: Table, time_waits: list[int | None]) -> None:
        ratios = [median(c.ns) / median(b.ns) for b, c in self.pairs]
        ratio = median(ratios)
        cand = median([median(c.ns) for _, c in self.pairs])
        base = median([median(b.ns) for b, _ in self.pairs])
        client = self.cpu_of == "client"
        cand_cpu = median([c.cpu_us() if client else c.server_cpu_us() for _, c in self.pairs])
        base_cpu = median([b.cpu_us() if client else b.server_cpu_us() for b, _ in self.pairs])
        calls = sum(len(c.ns) for _, c in self.pairs)
        spread = f"{min(ratios):.2f}–{max(ratios):.2f}" if len(ratios) > 1 else "one round"
        table.add(
            self.label,
            f"median {us(cand)}; {self.cpu_of} CPU {cand_cpu:.0f} µs/call "
            f"(n={calls}, {len(ratios)} round{'s' if len(ratios) > 1 else ''})",
            f"{self.base_label} {us(base)}; {self.cpu_of} CPU {base_cpu:.0f} µs",
            f"{ratio:.2f}× (rounds {spread})",
            f"≤ {self.limit:g}×" if self.limit is not None else "none set (info)",
            None if self.limit is None else ratio <= self.limit,
            ratio_median=ratio, ratios=ratios, median_us=cand / 1000,
            baseline_median_us=base / 1000, cpu_us=cand_cpu, baseline_cpu_us=base_cpu,
            calls=calls, time_wait=time_waits, cpu_of=self.cpu_of,
        )  # fmt: skip


def emulator_rounds(
    table: Table,
    cell_file: Path,
    cpus: set[int] | None,
    loop: str,
    calls: int,
    rounds: int,
    budget: float,
    tw: tuple[int, float],
    root: Path | None = None,
) -> None:
    """The emulator against a bare ``asyncio.Protocol`` server on the same loop (its own
    cost) and against the minimal ``selectors`` server; A/B pairs in fresh processes,
    the median of the per-round ratios reported."""
    per_command_max, persistent_max = (
        (UVLOOP_PER_COMMAND_MAX, UVLOOP_PERSISTENT_MAX) if loop == "uvloop"
        else (EMULATOR_MAX, EMULATOR_MAX)
    )  # fmt: skip
    modes = ("per-command", "persistent")
    vs_bare = {m: Rounds(f"emulator {m} ({loop}) vs bare", f"bare {loop}",
                         EMULATOR_VS_BARE_MAX) for m in modes}  # fmt: skip
    vs_minimal = {
        "per-command": Rounds(f"emulator per-command ({loop}) vs minimal", "minimal server",
                              per_command_max),
        "persistent": Rounds(f"emulator persistent ({loop}) vs minimal", "minimal server",
                             persistent_max),
    }  # fmt: skip
    bare_minimal = {m: Rounds(f"bare asyncio.Protocol {m} ({loop}) vs minimal",
                              "minimal server", None) for m in modes}  # fmt: skip
    waits: list[int | None] = []
    for number in range(rounds):
        waits.append(settle_time_wait(*tw))
        log(f"   {loop} round {number + 1}/{rounds} (TIME_WAIT {waits[-1]})")
        with contextlib.ExitStack() as stack:
            minimal = stack.enter_context(Server("minimal", cpus=cpus))
            bare = stack.enter_context(Server("bare", "--loop", loop, cpus=cpus))
            emulator = stack.enter_context(emulator_server(cell_file, loop, cpus, root))
            open_bench_task(emulator)
            for mode in modes:
                persistent = mode == "persistent"
                vs_bare[mode].add(*pair(bare, emulator, persistent, calls, budget))
                vs_minimal[mode].add(*pair(minimal, emulator, persistent, calls, budget))
                bare_minimal[mode].add(*pair(minimal, bare, persistent, calls, budget))
    for group in (vs_bare, vs_minimal, bare_minimal):
        for mode in modes:
            group[mode].report(table, waits)


class Flood:
    """Clients pipelining one request line as fast as the emulator takes it.

    In a child process of its own (the flooders are other machines: they must not
    share the robot's GIL), one thread, non-blocking sockets: each client sends
    ``size`` bytes of ``805,2,NOSUCH`` (answered 8004, no state changed); the first
    ``readers`` of them read their replies, the others never do (the emulator must
    pause them). :attr:`sent` and :attr:`replies` are live counters.
    """

    LINE = b"805,2,NOSUCH\r\n"

    def __init__(self, address: tuple[str, int], clients: int, size: int, readers: int) -> None:
        import multiprocessing

        context = multiprocessing.get_context("fork")
        self.address = address
        self.clients = clients
        self.readers = readers
        self.size = size
        self._sent = context.Value("q", 0)
        self._replies = context.Value("q", 0)
        self._stop = context.Event()
        self._started = context.Event()
        self._errors = context.Queue()
        self._proc = context.Process(target=self._run, name="flood", daemon=True)
        self.errors: list[str] = []

    @property
    def sent(self) -> int:
        return int(self._sent.value)

    @property
    def replies(self) -> int:
        return int(self._replies.value)

    def __enter__(self) -> Flood:
        self._proc.start()
        if not self._started.wait(30):
            self.__exit__()
            raise BenchError("flood clients did not connect")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._proc.join(30)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(10)
        while not self._errors.empty():
            self.errors.append(self._errors.get())

    def _run(self) -> None:
        import selectors

        data = memoryview(self.LINE * (self.size // len(self.LINE)))
        selector = selectors.DefaultSelector()
        socks: list[socket.socket] = []
        offsets: dict[socket.socket, int] = {}
        try:
            for n in range(self.clients):
                sock = raw_connect(self.address)
                sock.setblocking(False)
                socks.append(sock)
                offsets[sock] = 0
                events = selectors.EVENT_WRITE | (selectors.EVENT_READ if n < self.readers else 0)
                selector.register(sock, events)
            self._started.set()
            total = len(data)
            deadline = time.monotonic() + 600  # bounded whatever happens
            while not self._stop.is_set() and time.monotonic() < deadline:
                for key, mask in selector.select(timeout=0.05):
                    sock = key.fileobj
                    assert isinstance(sock, socket.socket)
                    if mask & selectors.EVENT_READ:
                        with contextlib.suppress(BlockingIOError):
                            self._replies.value += sock.recv(1 << 20).count(b"\n")
                    if mask & selectors.EVENT_WRITE and offsets[sock] < total:
                        with contextlib.suppress(BlockingIOError):
                            done = sock.send(data[offsets[sock] : offsets[sock] + 65536])
                            offsets[sock] += done
                            self._sent.value += done
                        if offsets[sock] >= total:
                            if key.events & selectors.EVENT_READ:
                                selector.modify(sock, selectors.EVENT_READ)
                            else:
                                selector.unregister(sock)
        except OSError as exc:
            self._errors.put(f"{type(exc).__name__}: {exc}")
        finally:
            self._started.set()
            selector.close()
            for sock in socks:
                sock.close()


def emulator_fairness(
    table: Table,
    cell_file: Path,
    cpus: set[int] | None,
    loop: str,
    cycles: int,
    clients: int = 20,
    size: int = 4 << 20,
    root: Path | None = None,
) -> None:
    """A robot's KRL cycles while ``clients`` clients pipeline ``size`` bytes each."""
    from mmkuka import MM_Init_Socket

    with emulator_server(cell_file, loop, cpus, root) as emulator:
        session = MM_Init_Socket(
            XML_NAME, ALIVE_FLAG, RECV_FLAG, TIME_OUT, host=HOST, port=emulator.port,
            config_dir=config_dir(),
        )  # fmt: skip
        latencies: list[int] = []
        statuses: list[int] = []
        clock = time.perf_counter_ns
        with Flood(emulator.address, clients, size, readers=clients // 2) as flood:
            time.sleep(0.2)  # the flood is under way
            began = flood.sent
            for n in range(cycles):
                features = range(1, FEATURES + 1)
                calls: list[Callable[[], int]] = [
                    lambda n=n: session.MSR_Start_Measure(1, "fair", f"F{n}", 1).MSR_Status,
                    *[lambda f=f: session.MSR_Measure_Feature(1, f) for f in features],
                    lambda: session.MSR_End_Measure(1).MSR_Status,
                ]
                for call in calls:
                    start = clock()
                    statuses.append(call())
                    latencies.append(clock() - start)
            during = flood.sent - began
        session.close()
    failed = sum(1 for s in statuses if s == -99)
    wrong = sum(1 for s in statuses if s not in (8100, 8101, 8102, -99))
    worst = p99(latencies)
    table.add(
        f"fairness ({loop}): robot under {clients} pipelining clients",
        f"per command p50 {ms(median(latencies))}, p99 {ms(worst)}, max "
        f"{ms(max(latencies))} (n={len(latencies)}); -99: {failed}, other errors: {wrong}; "
        f"{during / 2**20:.1f} MiB flooded meanwhile, {flood.replies} replies read",
        target=f"p99 < {FAIRNESS_P99_MAX_MS:g} ms, no -99",
        ok=worst / 1e6 < FAIRNESS_P99_MAX_MS and not failed and not wrong,
        p50_ms=median(latencies) / 1e6, p99_ms=worst / 1e6, max_ms=max(latencies) / 1e6,
        minus_99=failed, wrong=wrong, flood_mib=during / 2**20, flood_replies=flood.replies,
        flood_errors=flood.errors[:3],
    )  # fmt: skip
    if wrong:
        table.failed = True


def pipeline_cycles(address: tuple[str, int], first: int, count: int) -> int:
    """Run ``count`` full cycles (801, ten 802, 803) on one pipelined connection, part
    IDs in turn; returns the replies that were not a success."""
    lines: list[bytes] = []
    for n in range(first, first + count):
        part = n % PARTS + 1
        lines.append(b"801,%d,bench,M%d,1,0,0,0,0,0,0,0,0\r\n" % (part, n))
        lines += [b"802,%d,%d\r\n" % (part, f) for f in range(1, FEATURES + 1)]
        lines.append(b"803,%d\r\n" % part)
    expected = len(lines)
    got = bytearray()
    with raw_connect(address) as sock:
        sock.settimeout(60)

        def read() -> None:
            with contextlib.suppress(OSError):
                while got.count(b"\n") < expected:  # bounded by the timeout
                    chunk = sock.recv(1 << 20)
                    if not chunk:
                        return
                    got.extend(chunk)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        sock.sendall(b"".join(lines))
        reader.join(120)
    replies = bytes(got).split(b"\r\n")[:-1]
    return (
        sum(1 for r in replies if not r.split(b",")[1].startswith(b"81")) + expected - len(replies)
    )


def emulator_memory(
    table: Table, cell_file: Path, cpus: set[int] | None, cycles: int, root: Path | None = None
) -> None:
    """The emulator's RSS with its default caps full, and bytes per history record.

    100,000 exchanges are about 8,300 cycles (12 requests each): past that point the
    exchange log is full and holds steady, so the growth from there to ``cycles`` is
    the history's alone.
    """
    full_log = math.ceil(100_000 / (FEATURES + 2)) + 1
    cycles = max(cycles, full_log + 1000)
    chunk = 2000
    with Server("emulator", "--cell", str(cell_file), cpus=cpus, root=root) as emulator:
        started = emulator.rss()
        errors = done = 0
        marks: dict[int, int] = {}
        began = time.perf_counter()
        for target in (full_log, cycles):
            while done < target:
                step = min(chunk, target - done)
                errors += pipeline_cycles(emulator.address, done, step)
                done += step
            time.sleep(0.2)
            marks[target] = emulator.rss()
        wall = time.perf_counter() - began
    per_record = (marks[cycles] - marks[full_log]) / (cycles - full_log)
    table.add(
        "emulator RSS (exchange log full + history)",
        f"start {started / 2**20:.1f} MiB; exchange log full ({full_log:,} cycles) "
        f"{marks[full_log] / 2**20:.1f} MiB; {cycles:,} history records "
        f"{marks[cycles] / 2**20:.1f} MiB: {per_record:.0f} B per history record "
        f"(10 items each); {errors} errors; {cycles * (FEATURES + 2) / wall:.0f} requests/s",
        target="≤ 768 B per record (half of ~1.5 KiB)",
        ok=per_record <= 768 and not errors,
        rss_start=started, rss_log_full=marks[full_log], rss_end=marks[cycles],
        cycles=cycles, bytes_per_record=per_record, errors=errors,
    )  # fmt: skip
    if errors:
        table.failed = True


def cell(table: Table, emulator: tuple[str, int], cycles: int, loop: str = "") -> None:
    from mmkuka import Client, KrlSession, load_config

    config = load_config(XML_NAME, config_dir=config_dir())

    def robot_session() -> KrlSession:  # one session per robot, as the README says
        made = Client(config, host=emulator[0], port=emulator[1], timeout=CELL_TIME_OUT)
        return KrlSession(made, alive_flag=ALIVE_FLAG, recv_flag=RECV_FLAG, time_out=CELL_TIME_OUT)

    sessions = {part: robot_session() for part in range(1, PARTS + 1)}
    latencies: list[list[int]] = [[] for _ in range(PARTS + 1)]
    errors: list[str] = []
    done_cycles = [0] * (PARTS + 1)
    barrier = threading.Barrier(PARTS + 1)
    hard_deadline = time.monotonic() + 60.0 + cycles * 12 * CELL_TIME_OUT

    def robot(part: int) -> None:
        session, lat = sessions[part], latencies[part]
        clock = time.perf_counter_ns
        try:
            barrier.wait(timeout=30)
            for n in range(cycles):
                if time.monotonic() > hard_deadline:
                    errors.append(f"part {part}: out of time")
                    return
                start = clock()
                _, status = session.MSR_Start_Measure(part, "bench", f"P{part}C{n}", 1)
                lat.append(clock() - start)
                if status != 8100:
                    errors.append(f"part {part} 801 -> {status} ({session.last_error})")
                for feature in range(1, FEATURES + 1):
                    start = clock()
                    status = session.MSR_Measure_Feature(part, feature)
                    lat.append(clock() - start)
                    if status != 8101:
                        errors.append(f"part {part} 802 -> {status} ({session.last_error})")
                start = clock()
                _, _, status = session.MSR_End_Measure(part)
                lat.append(clock() - start)
                if status != 8102:
                    errors.append(f"part {part} 803 -> {status} ({session.last_error})")
                done_cycles[part] += 1
        except Exception as exc:
            errors.append(f"part {part}: {type(exc).__name__}: {exc}")

    threads = [
        threading.Thread(target=robot, args=(part,), name=f"robot-{part}", daemon=True)
        for part in range(1, PARTS + 1)
    ]
    for thread in threads:
        thread.start()
    barrier.wait(timeout=30)
    start = time.perf_counter()
    for thread in threads:
        thread.join(max(0.0, hard_deadline - time.monotonic()))
    wall = time.perf_counter() - start
    if any(thread.is_alive() for thread in threads):
        errors.append("threads still running at the deadline")
    for session in sessions.values():
        session.close()
    label = f"cell {PARTS} parts × {cycles} cycles" + (f" ({loop})" if loop else "")
    cell_row(table, label, latencies, errors, sum(done_cycles), wall, cycles)


def cell_row(
    table: Table,
    label: str,
    latencies: list[list[int]],
    errors: list[str],
    total: int,
    wall: float,
    cycles: int,
) -> None:
    """The row of a 99-part cell run: cycles/s, per-command p50/p99, errors."""
    every = [v for part in latencies for v in part]
    if not every:
        raise BenchError(f"no command completed: {errors[:3]}")
    table.add(
        label,
        f"{total / wall:.1f} cycles/s ({len(every) / wall:.0f} commands/s; {CELL_BEFORE}); "
        f"per command p50 {ms(median(every))}, p99 {ms(p99(every))}; {len(errors)} errors",
        target="0 errors",
        ok=not errors and total == PARTS * cycles,
        cycles=total, wall_s=wall, cycles_per_s=total / wall, commands=len(every),
        p50_ms=median(every) / 1e6, p99_ms=p99(every) / 1e6, errors=len(errors),
        first_errors=errors[:5],
    )  # fmt: skip
    if errors:
        table.failed = True  # a wrong answer is a bug, not a slow machine


# ------------------------------------------------------------------- asyncio (issue 13)

AsyncCall = Callable[[], Awaitable[None]]


class AsyncSide(Side):
    """A side whose call is a coroutine function, measured on the running loop."""

    def __init__(self, fn: AsyncCall, server: Server | None = None) -> None:
        super().__init__(lambda: None, server)
        self.afn = fn

    async def arun(self, count: int, keep: bool = True) -> None:
        fn, clock, out = self.afn, time.perf_counter_ns, self.ns
        cpu_before = time.thread_time_ns()
        if keep:
            for _ in range(count):
                start = clock()
                await fn()
                out.append(clock() - start)
            self.cpu_ns += time.thread_time_ns() - cpu_before
        else:
            for _ in range(count):
                await fn()


async def ainterleaved(a: AsyncSide, b: AsyncSide, calls: int, budget_s: float) -> None:
    """:func:`interleaved` on the event loop: alternating batches of ``BATCH`` calls."""
    gc.collect()
    await a.arun(BATCH, keep=False)  # warm-up
    await b.arun(BATCH, keep=False)
    deadline = time.monotonic() + budget_s
    for n in range(max(2, math.ceil(calls / BATCH))):
        first, second = (a, b) if n % 2 == 0 else (b, a)
        await first.arun(BATCH)
        await second.arun(BATCH)
        if time.monotonic() > deadline:
            break


def _check(reply: bytes, address: tuple[str, int]) -> None:
    if reply != REPLY:
        raise BenchError(f"asyncio raw client got {reply!r} from {address}")


async def _aread_reply(loop: asyncio.AbstractEventLoop, sock: socket.socket) -> bytes:
    data = await loop.sock_recv(sock, 256)
    for _ in range(64):  # bounded; one recv is the rule on loopback
        if not data or data.endswith(b"\n"):
            break
        more = await loop.sock_recv(sock, 256)
        if not more:
            break
        data += more
    return data


def araw_per_command(address: tuple[str, int]) -> AsyncCall:
    """The asyncio floor: the leanest timed client, ``loop.sock_*`` on a non-blocking
    socket and one timer for the whole call (as ``settimeout`` is the sync floor's)."""
    loop = asyncio.get_running_loop()

    async def call() -> None:
        task = asyncio.current_task()
        assert task is not None
        timer = loop.call_at(loop.time() + TIME_OUT, task.cancel)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setblocking(False)
            await loop.sock_connect(sock, address)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            await loop.sock_sendall(sock, REQUEST)
            reply = await _aread_reply(loop, sock)
        finally:
            timer.cancel()
            sock.close()
        _check(reply, address)

    return call


class ARawPersistent:
    """The asyncio floor on one connection: send one line, read one line, timed."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.sock = raw_connect(address)
        self.sock.setblocking(False)

    async def __call__(self) -> None:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        timer = loop.call_at(loop.time() + TIME_OUT, task.cancel)
        try:
            await loop.sock_sendall(self.sock, REQUEST)
            reply = await _aread_reply(loop, self.sock)
        finally:
            timer.cancel()
        _check(reply, self.address)

    def close(self) -> None:
        self.sock.close()


def aio_pairs(address: tuple[str, int], calls: int, budget: float) -> list[Result]:
    """AsyncClient and the async KRL session against the minimal asyncio client."""
    from mmkuka.aio import AsyncClient, MM_Init_Socket

    async def body() -> list[Result]:
        results: list[Result] = []
        for persistent in (False, True):
            mode = "persistent" if persistent else "per-command"
            for layer in ("AsyncClient", "KRL"):
                log(f"   aio {layer} {mode} vs the asyncio baseline")
                raw = ARawPersistent(address) if persistent else None
                base = AsyncSide(raw if raw is not None else araw_per_command(address))
                client = AsyncClient(
                    XML_NAME, host=address[0], port=address[1], timeout=TIME_OUT,
                    persistent=persistent, config_dir=config_dir(),
                )  # fmt: skip
                session = await MM_Init_Socket(
                    XML_NAME, ALIVE_FLAG, RECV_FLAG, TIME_OUT, host=address[0],
                    port=address[1], config_dir=config_dir(), persistent=persistent,
                    install=False,
                )  # fmt: skip
                if layer == "AsyncClient":

                    async def cand_call(measure: Any = client.measure_feature) -> None:
                        await measure(1, 1)  # raises on anything but 8101

                else:

                    async def cand_call(session: Any = session) -> None:
                        status = await session.MSR_Measure_Feature(1, 1)
                        if status != 8101:
                            raise BenchError(f"aio MSR_Measure_Feature -> {status} "
                                             f"({session.last_error})")  # fmt: skip

                cand = AsyncSide(cand_call)
                try:
                    await ainterleaved(base, cand, calls, budget)
                finally:
                    await client.close()
                    await session.close()
                    if raw is not None:
                        raw.close()
                limit = AIO_PER_COMMAND_MAX if not persistent else PERSISTENT_MAX
                results.append((f"aio {layer} {mode}", base, cand, limit))
        return results

    return asyncio.run(body())


def aio_cell(table: Table, emulator: tuple[str, int], cycles: int) -> None:
    """The cell of :func:`cell` (99 part IDs, full cycles, per-command) from one loop."""
    from mmkuka import load_config
    from mmkuka.aio import AsyncClient, AsyncKrlSession

    config = load_config(XML_NAME, config_dir=config_dir())
    latencies: list[list[int]] = [[] for _ in range(PARTS + 1)]
    errors: list[str] = []
    done_cycles = [0] * (PARTS + 1)
    limit_s = 60.0 + cycles * 12 * CELL_TIME_OUT

    async def robot(part: int) -> None:
        made = AsyncClient(config, host=emulator[0], port=emulator[1], timeout=CELL_TIME_OUT)
        session = AsyncKrlSession(made, alive_flag=ALIVE_FLAG, recv_flag=RECV_FLAG,
                                  time_out=CELL_TIME_OUT)  # fmt: skip
        lat, clock = latencies[part], time.perf_counter_ns
        try:
            for n in range(cycles):
                start = clock()
                _, status = await session.MSR_Start_Measure(part, "bench", f"P{part}C{n}", 1)
                lat.append(clock() - start)
                if status != 8100:
                    errors.append(f"part {part} 801 -> {status} ({session.last_error})")
                for feature in range(1, FEATURES + 1):
                    start = clock()
                    status = await session.MSR_Measure_Feature(part, feature)
                    lat.append(clock() - start)
                    if status != 8101:
                        errors.append(f"part {part} 802 -> {status} ({session.last_error})")
                start = clock()
                _, _, status = await session.MSR_End_Measure(part)
                lat.append(clock() - start)
                if status != 8102:
                    errors.append(f"part {part} 803 -> {status} ({session.last_error})")
                done_cycles[part] += 1
        except Exception as exc:
            errors.append(f"part {part}: {type(exc).__name__}: {exc}")
        finally:
            await session.close()

    async def body() -> float:
        start = time.perf_counter()
        await asyncio.wait_for(
            asyncio.gather(*(robot(part) for part in range(1, PARTS + 1))), limit_s
        )
        return time.perf_counter() - start

    wall = asyncio.run(body())
    cell_row(table, f"cell {PARTS} parts × {cycles} cycles, one asyncio loop", latencies,
             errors, sum(done_cycles), wall, cycles)  # fmt: skip


def rss() -> int:
    gc.collect()
    try:
        import psutil
    except ImportError:  # pragma: no cover - psutil is in the test extra
        with open("/proc/self/statm", encoding="ascii") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    return int(psutil.Process().memory_info().rss)


def memory(table: Table, address: tuple[str, int], small: int, large: int) -> None:
    """RSS after ``small`` and after ``large`` KRL calls (half per-command, half persistent)."""
    with krl_session(address, False) as once, krl_session(address, True) as kept:
        calls = (krl_call(once), krl_call(kept))
        done, marks = 0, {}
        for mark in (small, large):
            for n in range(math.ceil((mark - done) / BATCH)):  # bounded by the mark
                call = calls[n % 2]
                for _ in range(BATCH):
                    call()
            done = mark
            marks[mark] = rss()
    growth = marks[large] - marks[small]
    table.add(
        f"RSS after {large:,} calls vs {small:,}",
        f"{marks[large] / 2**20:.1f} vs {marks[small] / 2**20:.1f} MiB "
        f"({growth / 2**20:+.2f} MiB, {growth / (large - small):+.1f} B/call)",
        target=f"flat: < {RSS_GROWTH_MAX / 2**20:g} MiB",
        ok=growth < RSS_GROWTH_MAX,
        rss_small=marks[small], rss_large=marks[large], growth_bytes=growth,
    )  # fmt: skip


# ---------------------------------------------------------------------------- main


def machine() -> dict[str, Any]:
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as info:
        for row in info:
            if row.startswith("model name"):
                model = row.split(":", 1)[1].strip()
                break
    load = os.getloadavg() if hasattr(os, "getloadavg") else (0.0, 0.0, 0.0)
    return {
        "cpus": os.cpu_count(),
        "cpu": model,
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "load": [round(v, 2) for v in load],
    }


def place(kind: str) -> tuple[set[int] | None, str]:
    """Pin this process (every client thread inherits it); returns the servers' CPUs."""
    if kind == "os" or not hasattr(os, "sched_setaffinity"):
        return None, "not pinned: clients and servers where the OS puts them"
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[0]})
    if kind == "split" and len(cpus) >= 2:
        return {cpus[1]}, f"clients pinned to CPU {cpus[0]}, servers to CPU {cpus[1]}"
    return {cpus[0]}, f"clients and servers all pinned to CPU {cpus[0]}"


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a short run (< 30 s)")
    parser.add_argument(
        "--iterations",
        type=int,
        metavar="N",
        help="calls per side of each client pair, split over the rounds (default 5000, quick 1000)",
    )
    parser.add_argument(
        "--cycles",
        type=int,
        metavar="N",
        help="cycles per part in the 99-part cell (default 10, quick 2)",
    )
    parser.add_argument(
        "--placement",
        choices=("split", "shared", "os"),
        default="split",
        help="split (default): clients on one CPU, servers on another; "
        "shared: all on one CPU (the CPU-cost view); os: not pinned",
    )
    parser.add_argument(
        "--sections",
        type=lambda text: set(text.split(",")),
        default={"client", "emulator"},
        metavar="LIST",
        help="which sections to run: client, emulator, or client,emulator (default)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        metavar="N",
        help="A/B rounds of the client and emulator comparisons, each with fresh server "
        "processes and TIME_WAIT settled first (default 3, quick 1)",
    )
    parser.add_argument(
        "--emulator-calls",
        type=int,
        metavar="N",
        help="calls per side of each emulator pair per round (default 2000, quick 300)",
    )
    parser.add_argument(
        "--fairness-cycles",
        type=int,
        metavar="N",
        help="robot cycles under the pipelining flood (default 10, quick 2)",
    )
    parser.add_argument(
        "--memory-cycles",
        type=int,
        metavar="N",
        help="cycles for the emulator memory section (default 100000: the history full; "
        "quick 10000)",
    )
    parser.add_argument(
        "--time-wait-cap",
        type=int,
        default=15_000,
        metavar="N",
        help="before each emulator section and round wait (up to 65 s; not in --quick) until "
        "at most N sockets are in TIME_WAIT (default 15000)",
    )
    parser.add_argument(
        "--emulator-from",
        metavar="CHECKOUT",
        help="measure the emulator of another checkout (a before/after comparison; "
        "standard loop only)",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")
    # One round of the client comparisons in a fresh process (what client_rounds starts).
    parser.add_argument("--client-round", metavar="HOST:PORT", help=argparse.SUPPRESS)
    parser.add_argument("--pair-budget", type=float, default=120.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)  # fmt: skip
    if args.iterations is not None and not 1 <= args.iterations <= 10_000_000:
        parser.error("--iterations must be 1..10000000")
    if args.cycles is not None and not 1 <= args.cycles <= 100_000:
        parser.error("--cycles must be 1..100000")
    if not args.sections or not args.sections <= {"client", "emulator"}:
        parser.error("--sections takes client, emulator or both, comma-separated")
    return args


def run_all(args: argparse.Namespace, table: Table, server_cpus: set[int] | None) -> None:
    quick = args.quick
    calls = args.iterations or (1000 if quick else 5000)
    cycles = args.cycles or (2 if quick else 10)
    budget = 2.0 if quick else 120.0  # seconds per pair, a bound on a wedged machine
    small, large = (1_000, 10_000) if quick else (1_000, 100_000)
    import_runs, init_runs = (3, 20) if quick else (9, 200)
    first_init = 0.0

    def startup_section() -> None:
        nonlocal first_init
        first_init = startup(table, import_runs)

    if "client" in args.sections:
        section(table, "import mmkuka")(startup_section)
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="mmkuka-bench-")))
        cell_file = tmp / "cell99.toml"
        write_cell(cell_file)
        if "client" in args.sections:
            with Server("minimal", cpus=server_cpus) as minimal:
                section(table, "MM_Init_Socket")(
                    lambda: init_socket(table, minimal.address, init_runs, first_init)
                )
                section(table, "RSS")(lambda: memory(table, minimal.address, small, large))
            rounds = args.rounds or (1 if quick else 3)
            per_round = max(1000, calls // rounds)
            tw = (args.time_wait_cap, 0.0 if quick else 65.0)
            section(table, "KRL / Client / asyncio vs their floors")(
                lambda: client_rounds(table, server_cpus, per_round, rounds, budget, tw)
            )
        if "emulator" in args.sections:
            emulator_sections(args, table, server_cpus, cell_file, cycles, budget)


def emulator_sections(
    args: argparse.Namespace,
    table: Table,
    cpus: set[int] | None,
    cell_file: Path,
    cycles: int,
    budget: float,
) -> None:
    """Issue 12: the emulator's own cost, its fairness, the 99-part cell, its memory."""
    quick = args.quick
    root = Path(args.emulator_from).resolve() if args.emulator_from else None
    loops = event_loops(root)
    rounds = args.rounds or (1 if quick else 3)
    calls = args.emulator_calls or (300 if quick else 2000)
    tw = (args.time_wait_cap, 0.0 if quick else 65.0)

    def settled(body: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            log(f"   TIME_WAIT sockets: {settle_time_wait(*tw)}")
            body()

        return run

    for loop in loops:
        section(table, f"emulator vs bare and minimal servers ({loop})")(
            lambda loop=loop: emulator_rounds(
                table, cell_file, cpus, loop, calls, rounds, budget, tw, root
            )
        )
    for loop in loops:

        def run_cell(loop: str = loop) -> None:
            with emulator_server(cell_file, loop, cpus, root) as emulator:
                cell(table, emulator.address, cycles, loop)

        section(table, f"cell ({loop})")(settled(run_cell))
    for loop in loops:
        section(table, f"fairness ({loop})")(
            settled(
                lambda loop=loop: emulator_fairness(
                    table,
                    cell_file,
                    cpus,
                    loop,
                    args.fairness_cycles or (2 if quick else 10),
                    root=root,
                )
            )
        )
    for loop in loops:

        def run_aio_cell(loop: str = loop) -> None:
            with emulator_server(cell_file, loop, cpus, root) as emulator:
                aio_cell(table, emulator.address, cycles)

        section(table, f"cell, asyncio ({loop})")(settled(run_aio_cell))
    section(table, "web view cost")(
        settled(lambda: web_view_cost(table, cell_file, calls, budget, cpus))
    )
    memory_cycles = args.memory_cycles or (10_000 if quick else 100_000)
    section(table, "emulator memory")(
        lambda: emulator_memory(table, cell_file, cpus, memory_cycles, root)
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.client_round:  # a child of client_rounds: measure, print JSON, exit
        host, port = args.client_round.rsplit(":", 1)
        results = client_round((host, int(port)), args.iterations or 1000, args.pair_budget)
        print(json.dumps([
            {"label": label, "limit": limit,
             "base": {"ns": base.ns, "cpu_ns": base.cpu_ns},
             "cand": {"ns": cand.ns, "cpu_ns": cand.cpu_ns}}
            for label, base, cand, limit in results
        ]))  # fmt: skip
        return 0
    began = time.monotonic()
    info = machine()
    server_cpus, info["placement"] = place(args.placement)
    table = Table()
    try:
        run_all(args, table, server_cpus)  # servers are stopped on every way out
    except BenchError as exc:  # a server did not start
        table.error("servers", exc)
    except KeyboardInterrupt:
        log("interrupted; servers stopped")
        return 130
    elapsed = time.monotonic() - began
    info["load_after"] = [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else []
    order = ["baseline", "KRL", "Client", "aio", "emulator", "bare", "fairness", "web", "cell",
             "import", "MM_Init", "RSS"]  # fmt: skip
    table.rows.sort(key=lambda r: next((i for i, p in enumerate(order)
                                        if str(r["row"]).startswith(p)), len(order)))  # fmt: skip
    calls = args.iterations or (1000 if args.quick else 5000)
    cycles = args.cycles or (2 if args.quick else 10)
    print(
        f"mmkuka benchmarks ({'quick' if args.quick else 'full'} run, {elapsed:.1f} s; "
        f"{calls} calls per side of each pair, {cycles} cycles per part)\n"
        f"machine: {info['cpus']} CPUs, {info['cpu']}, {info['implementation']} "
        f"{info['python']}, {info['platform']}\n"
        f"placement: {info['placement']}; load average {info['load']} -> {info['load_after']}\n"
    )
    print(table.render())
    print(
        "\nratio: a row's median over its baseline's, each pair interleaved; with rounds, "
        "the median of the per-round ratios (each round a fresh server process, TIME_WAIT "
        "settled first); p99 ratios for information."
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"machine": info, "quick": args.quick, "calls": calls, "cycles": cycles,
                        "elapsed_s": elapsed, "rows": table.rows}, indent=2, ensure_ascii=False)
            + "\n", encoding="utf-8",
        )  # fmt: skip
    missed = any(r["result"] == "MISS" for r in table.rows)
    return 1 if table.failed or (args.strict and missed) else 0


if __name__ == "__main__":
    sys.exit(main())
