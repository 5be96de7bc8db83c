"""mmkuka against the raw-socket floor, side by side in one run (issue 7).

    PYTHONPATH=. python benchmarks/run.py             # the full run (about a minute)
    PYTHONPATH=. python benchmarks/run.py --quick     # under 30 s
    PYTHONPATH=. python benchmarks/run.py --iterations 20000 --cycles 20 --json out.json

Everything runs on 127.0.0.1. Placement, so that no server shares the client's GIL:

* the minimal raw-socket server and the emulator (``mmkuka emulator --port 0``, the
  real command line) each run in their own process (``benchmarks/servers.py``), started
  once and stopped on every path (also Ctrl-C); they exit on their own if this process
  dies (their stdin closes);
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
PER_COMMAND_MAX = 1.25
AIO_PER_COMMAND_MAX = 1.15  # issue 13: AsyncClient against the minimal asyncio client
PERSISTENT_MAX = 1.5
EMULATOR_MAX = 2.0
WEB_MAX = 1.10  # issue 14: a web page open costs the emulator at most 10 %
IMPORT_MAX_MS = 150.0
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

    def __init__(self, kind: str, *args: str, cpus: set[int] | None = None) -> None:
        self.kind = kind
        self.args = args
        self.cpus = cpus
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
        self._proc = proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._errors,
            env=child_env(),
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

    def cpu_seconds(self) -> float:
        """CPU time (user + system) used by the server process so far."""
        proc = self._proc
        if proc is None:
            return 0.0
        try:
            with open(f"/proc/{proc.pid}/stat", encoding="ascii") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):  # not Linux: no server CPU figures
            return 0.0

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


def layer_pairs(table: Table, address: tuple[str, int], calls: int, budget: float) -> None:
    pooled = {False: Side(raw_per_command(address)), True: Side(raw_per_command(address))}
    results: list[tuple[str, Side, Side, float]] = []
    for persistent in (False, True):
        mode = "persistent" if persistent else "per-command"
        limit = PERSISTENT_MAX if persistent else PER_COMMAND_MAX
        for layer in ("KRL", "Client"):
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
            pooled[persistent].ns += base.ns
            pooled[persistent].cpu_ns += base.cpu_ns
            results.append((f"{layer} {mode}", base, cand, limit))
    for persistent in (False, True):
        mode = "persistent" if persistent else "per-command"
        side = pooled[persistent]
        table.add(
            f"baseline {mode}",
            f"median {us(median(side.ns))}, p99 {us(p99(side.ns))}; "
            f"client CPU {side.cpu_us():.0f} µs/call (n={len(side.ns)})",
            target="the floor: raw client ↔ minimal server",
            median_us=median(side.ns) / 1000, p99_us=p99(side.ns) / 1000, calls=len(side.ns),
            cpu_us=side.cpu_us(),
        )  # fmt: skip
    for label, base, cand, limit in results:
        add_pair(table, label, base, cand, limit)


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


def emulator_pairs(
    table: Table, minimal: Server, emulator: Server, calls: int, budget: float
) -> None:
    # Part 1 needs an open task for 802 to answer 8101, as on the minimal server.
    opened = raw_exchange(emulator.address, b"801,1,bench,,1,0,0,0,0,0,0,0,0\r\n")
    if not opened.startswith(b"801,8100,"):
        raise BenchError(f"emulator answered {opened!r} to 801")
    try:
        for persistent in (False, True):
            mode = "persistent" if persistent else "per-command"
            log(f"   raw client: emulator vs minimal server, {mode}")
            base, cand = server_pair(minimal, emulator, persistent, calls, budget)
            add_pair(table, f"emulator {mode}", base, cand, EMULATOR_MAX, server_side=True)
    finally:
        closed = raw_exchange(emulator.address, b"803,1\r\n")
        if not closed.startswith(b"803,8102,"):
            raise BenchError(f"emulator answered {closed!r} to 803")


# A page that keeps up (issue 14): reads its event stream until stdin closes, then
# prints the bytes, updates and log entries it received. Its own process, so that it
# shares no GIL with the timed client.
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


def cell(table: Table, emulator: tuple[str, int], cycles: int) -> None:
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
    cell_row(table, f"cell {PARTS} parts × {cycles} cycles", latencies, errors,
             sum(done_cycles), wall, cycles)  # fmt: skip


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
        f"{total / wall:.1f} cycles/s ({len(every) / wall:.0f} commands/s); per command "
        f"p50 {ms(median(every))}, p99 {ms(p99(every))}; {len(errors)} errors",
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


def aio_pairs(table: Table, address: tuple[str, int], calls: int, budget: float) -> None:
    """AsyncClient and the async KRL session against the minimal asyncio client."""
    from mmkuka.aio import AsyncClient, MM_Init_Socket

    async def body() -> None:
        pooled = {False: AsyncSide(araw_per_command(address)),
                  True: AsyncSide(araw_per_command(address))}  # fmt: skip
        results: list[tuple[str, Side, Side, float]] = []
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
                pooled[persistent].ns += base.ns
                pooled[persistent].cpu_ns += base.cpu_ns
                limit = AIO_PER_COMMAND_MAX if not persistent else PERSISTENT_MAX
                results.append((f"aio {layer} {mode}", base, cand, limit))
        for persistent in (False, True):
            mode = "persistent" if persistent else "per-command"
            side = pooled[persistent]
            table.add(
                f"aio baseline {mode}",
                f"median {us(median(side.ns))}, p99 {us(p99(side.ns))}; "
                f"client CPU {side.cpu_us():.0f} µs/call (n={len(side.ns)})",
                target="the floor: minimal asyncio client ↔ minimal server",
                median_us=median(side.ns) / 1000, p99_us=p99(side.ns) / 1000,
                calls=len(side.ns), cpu_us=side.cpu_us(),
            )  # fmt: skip
        for label, base, cand, limit in results:
            add_pair(table, label, base, cand, limit)

    asyncio.run(body())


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
        help="calls per side of each pair (default 5000, quick 1000)",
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
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")
    args = parser.parse_args(argv)  # fmt: skip
    if args.iterations is not None and not 1 <= args.iterations <= 10_000_000:
        parser.error("--iterations must be 1..10000000")
    if args.cycles is not None and not 1 <= args.cycles <= 100_000:
        parser.error("--cycles must be 1..100000")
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

    section(table, "import mmkuka")(startup_section)
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="mmkuka-bench-")))
        write_cell(tmp / "cell99.toml")
        minimal = stack.enter_context(Server("minimal", cpus=server_cpus))
        emulator = stack.enter_context(
            Server("emulator", "--cell", str(tmp / "cell99.toml"), cpus=server_cpus)
        )
        section(table, "MM_Init_Socket")(
            lambda: init_socket(table, minimal.address, init_runs, first_init)
        )
        section(table, "KRL / Client vs baseline")(
            lambda: layer_pairs(table, minimal.address, calls, budget)
        )
        section(table, "asyncio: AsyncClient / KRL vs the asyncio baseline")(
            lambda: aio_pairs(table, minimal.address, calls, budget)
        )
        section(table, "emulator vs minimal server")(
            lambda: emulator_pairs(table, minimal, emulator, calls, budget)
        )
        section(table, "cell")(lambda: cell(table, emulator.address, cycles))
        section(table, "cell, asyncio")(lambda: aio_cell(table, emulator.address, cycles))
        section(table, "web view cost")(
            lambda: web_view_cost(table, tmp / "cell99.toml", calls, budget, server_cpus)
        )
        section(table, "RSS")(lambda: memory(table, minimal.address, small, large))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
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
    order = ["baseline", "KRL", "Client", "aio", "emulator", "web", "cell", "import", "MM_Init",
             "RSS"]  # fmt: skip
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
        "\nratio: median of the row / median of its baseline, both from the same interleaved "
        "run (p99 ratio for information); targets from issue 7."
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
