"""Issue 6 item 2: no leaks. 10,000 routine calls over the fast fault paths and every
slow (deadline-bound) path 20 times leave no extra file descriptor, no extra thread,
and flat memory. Run with ``-s`` to see the figures; ``benchmarks/leaks.py`` runs the
same workload at any size.

File descriptors are counted in ``/proc/self/fd``; threads both as Python threads and
as OS threads (psutil); memory as RSS (psutil), after a warm-up round so that imports,
caches and allocator pools already exist. The scripted servers live in this process:
they are started before the first measurement and idle at every measurement.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator

import attrs
import pytest
from leakutil import FAST_SCRIPTS, SLOW_PATHS, Usage, usage
from scripted_server import HOST, ReadLine, ScriptedServer, Send, Silence, Trickle, full_backlog

from mmkuka._client import Client
from mmkuka._config import EkiConfig, bundled_config_path, load_config
from mmkuka._errors import InvalidArgument
from mmkuka._krl import KrlSession


def session_for(config: EkiConfig, time_out: float) -> KrlSession:
    return KrlSession(Client(config, timeout=time_out), alive_flag=20, recv_flag=30,
                      time_out=time_out)  # fmt: skip


@attrs.frozen
class Figures:
    fast_calls: int
    slow_calls: int
    before: Usage
    after: Usage
    seconds: float
    statuses: dict[str, int]

    def report(self) -> str:
        growth = (self.after.rss - self.before.rss) / 2**20
        statuses = ", ".join(f"{k}: {v}" for k, v in sorted(self.statuses.items()))
        return (
            f"{self.fast_calls} fast + {self.slow_calls} slow routine calls in "
            f"{self.seconds:.1f} s\n  fast results: {statuses}\n"
            f"  before: {self.before}\n  after:  {self.after}\n"
            f"  RSS growth {growth:+.2f} MiB"
        )


@contextlib.contextmanager
def workload(
    time_out: float, tally: collections.Counter[str]
) -> Iterator[tuple[Callable[[int], None], Callable[[int], None]]]:
    """Servers and sessions for the run; yields (fast(n), slow(each)).

    ``tally`` counts the statuses of the fast calls.
    """
    base = load_config(bundled_config_path()).with_server(HOST, 1)
    with contextlib.ExitStack() as stack:
        fast_server = stack.enter_context(
            ScriptedServer(*FAST_SCRIPTS, threaded=False, cycle=True, keep_logs=50)
        )
        slow_servers = {
            "silent": [ReadLine(), Silence()],
            "trickle": [ReadLine(), Trickle(b"803,8102,1,0,0,0\r\n", time_out)],
            "unterminated": [ReadLine(), Send(b"803,8102,1"), Silence()],
        }
        servers = [fast_server] + [
            stack.enter_context(ScriptedServer(script, keep_logs=50))
            for script in slow_servers.values()
        ]
        ports = {name: server.port for name, server in zip(slow_servers, servers[1:], strict=True)}
        ports["connect timeout"] = stack.enter_context(full_backlog())
        refusing = ScriptedServer(listen_delay=3600)
        refusing.stop()  # its port now refuses
        ports["refused until deadline"] = refusing.port
        fast = session_for(attrs.evolve(base, port=fast_server.port, buffsize_limit=64), 2)
        refused_fast = session_for(attrs.evolve(base, port=refusing.port,
                                                connect_timeout_s=0.001), 2)  # fmt: skip
        slow = {n: session_for(attrs.evolve(base, port=p), time_out) for n, p in ports.items()}
        routines: list[Callable[[], object]] = [
            lambda: fast.MSR_SW_PROJ(1, 1),
            lambda: fast.MSR_Start_Measure(1, "P1", "S1", 2, 1, 2, 3, 4, 5, 6, 7, 8),
            lambda: fast.MSR_Measure_Feature(1, 7),
            lambda: fast.MSR_End_Measure(1),
            lambda: fast.MSR_Set_Piece_Info(1, "S1"),
            lambda: fast.MSR_View_Piece_Data(1, "S1"),
            lambda: refused_fast.MSR_End_Measure(1),  # refused, no time to retry
        ]

        def run_fast(count: int) -> None:
            for i in range(count):
                if i % 10 == 9:
                    with contextlib.suppress(InvalidArgument):
                        fast.MSR_Set_Piece_Info(1, "a,b\r\n803,1")  # refused, nothing sent
                    tally["InvalidArgument"] += 1
                    continue
                out = routines[i % len(routines)]()
                status = out if isinstance(out, int) else out[-1]  # type: ignore[index]
                tally[str(status)] += 1
            fast_server.wait_idle()

        def run_slow(each: int) -> None:
            def worker(name: str) -> None:
                for _ in range(each):
                    assert slow[name].MSR_End_Measure(1)[2] == -99, slow[name].last_error

            threads = [threading.Thread(target=worker, args=(n,)) for n in SLOW_PATHS]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(60)
            for server in servers:
                server.wait_idle()

        yield run_fast, run_slow


def leak_run(fast_calls: int, slow_each: int, time_out: float = 0.05) -> Figures:
    """The issue 6 workload; returns the figures measured around it."""
    tally: collections.Counter[str] = collections.Counter()
    with workload(time_out, tally) as (run_fast, run_slow):
        run_fast(500)  # warm-up: imports, caches, allocator pools
        run_slow(2)
        tally.clear()
        before = usage()
        start = time.monotonic()
        run_fast(fast_calls)
        run_slow(slow_each)
        seconds = time.monotonic() - start
        after = usage()
    return Figures(fast_calls, slow_each * len(SLOW_PATHS), before, after, seconds, dict(tally))


@pytest.mark.slow
def test_no_leaks_after_10000_calls(monkeypatch: pytest.MonkeyPatch) -> None:
    # pytest keeps every log record it captures; with 10,000 warnings that would be
    # pytest's memory, not ours. The records are still made, then dropped.
    monkeypatch.setattr(logging.getLogger("mmkuka"), "propagate", False)
    figures = leak_run(fast_calls=10_000, slow_each=20)
    print("\nleaks:", figures.report())
    assert figures.statuses["-99"] > 5000 and figures.statuses["InvalidArgument"] == 1000
    assert figures.after.fds == figures.before.fds
    assert figures.after.threads == figures.before.threads
    assert figures.after.os_threads == figures.before.os_threads
    assert figures.after.rss - figures.before.rss < 8 * 2**20  # flat: well under 1 KiB/call
