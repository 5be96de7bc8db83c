"""99 part IDs measured at once: every reply exact, state kept apart per part ID.

Half the threads use one connection per command (KUKA style), half one persistent
connection; a second test runs KRL sessions in parallel. 127.0.0.1 only; every join
and recv is bounded.
"""

from __future__ import annotations

import socket
import threading
from typing import Any

import pytest

from mmkuka._client import Client
from mmkuka._config import bundled_config_path
from mmkuka._krl import KrlSession
from mmkuka.emulator import Emulator, cell_from_mapping

HOST = "127.0.0.1"
PARTS = range(1, 100)
ROUNDS = 2


def _items(deviations: list[float]) -> list[dict[str, Any]]:
    return [
        {"name": f"i{n}", "nominal": 5.0, "tol1": 0.1, "tol2": 0.2, "tol3": 0.3, "deviation": d}
        for n, d in enumerate(deviations)
    ]


# Per part ID (p % 4): the deviations of feature 1 and the 803 reply they give.
PATTERNS: dict[int, tuple[list[float], bytes]] = {
    0: ([0.0, 0.05], b"1,0,0,0"),
    1: ([0.15, 0.0], b"0,1,0,0"),
    2: ([0.25, -0.01], b"0,1,1,0"),
    3: ([0.5, -0.12], b"0,2,1,1"),
}


def _cell() -> Any:
    parts = {}
    for p in PARTS:
        part: dict[str, Any] = {
            "features": {
                "1": {"items": _items(PATTERNS[p % 4][0])},
                "2": {"items": _items([0.01])},
            }
        }
        if p % 2:
            part["name"] = f"P{p}"  # odd part IDs have a pinned name
        parts[str(p)] = part
    return cell_from_mapping({"projects": [1], "parts": parts}, source="99-parts")


def _cycle(p: int, n: int) -> list[tuple[bytes, bytes]]:
    name, sn = b"P%d" % p, b"SN%dr%d" % (p, n)
    return [
        (b"801,%d,%s,,1,%d,0,0,0,0,0,0,%d\r\n" % (p, name, p, n), b"801,8100,0\r\n"),
        (b"802,%d,1\r\n" % p, b"802,8101\r\n"),
        (b"802,%d,2\r\n" % p, b"802,8101\r\n"),
        (b"802,%d,3\r\n" % p, b"802,8006\r\n"),
        (b"804,%d,%s\r\n" % (p, sn), b"804,8103\r\n"),
        (b"803,%d\r\n" % p, b"803,8102," + PATTERNS[p % 4][1] + b"\r\n"),
        (b"805,%d,%s\r\n" % (p, sn), b"805,8104\r\n"),
    ]


class _Reader:
    """Reads CR LF lines from one socket, keeping bytes between recv calls."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.held = b""

    def line(self) -> bytes:
        while b"\r\n" not in self.held:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError(f"closed after {self.held!r}")
            self.held += chunk
        line, self.held = self.held.split(b"\r\n", 1)
        return line + b"\r\n"


def _run_part(port: int, p: int, barrier: threading.Barrier, results: dict[int, Any]) -> None:
    try:
        barrier.wait(timeout=30)
        mismatches = []
        persistent = socket.create_connection((HOST, port), timeout=10) if p % 2 else None
        try:
            reader = _Reader(persistent) if persistent else None
            for n in range(ROUNDS):
                for request, expected in _cycle(p, n):
                    if persistent is not None and reader is not None:
                        persistent.sendall(request)
                        got = reader.line()
                    else:
                        with socket.create_connection((HOST, port), timeout=10) as sock:
                            sock.sendall(request)
                            got = _Reader(sock).line()
                    if got != expected:
                        mismatches.append((request, got, expected))
        finally:
            if persistent is not None:
                persistent.close()
        results[p] = mismatches
    except Exception as exc:  # reported by the main thread
        results[p] = exc


@pytest.mark.slow
def test_99_part_ids_in_parallel_every_reply_exact() -> None:
    with Emulator(_cell(), host=HOST) as emulator:
        results: dict[int, Any] = {}
        barrier = threading.Barrier(len(PARTS))
        threads = [
            threading.Thread(target=_run_part, args=(emulator.port, p, barrier, results))
            for p in PARTS
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=60)
        assert not any(t.is_alive() for t in threads)
        assert sorted(results) == list(PARTS)
        problems = {p: r for p, r in results.items() if r}
        assert problems == {}
        history = emulator.history
        assert len(history) == len(PARTS) * ROUNDS
        assert not any(r.aborted for r in history)
        for record in history:
            p = record.part_id
            assert record.name == f"P{p}"
            assert record.sn.startswith(f"SN{p}r")
            assert record.customs[0] == p  # each task kept its own arguments
            assert record.customs[7] == int(record.sn.split("r")[1])
            judge = PATTERNS[p % 4][1].split(b",")
            assert (record.judge, *record.failed_count) == tuple(int(v) for v in judge)
        assert len(emulator.exchanges) == len(PARTS) * ROUNDS * 7
        assert emulator.open_tasks == {}


def test_parallel_krl_sessions() -> None:
    parts = list(range(1, 31))
    config = bundled_config_path()
    with Emulator(_cell(), host=HOST) as emulator:
        results: dict[int, Any] = {}

        def robot(p: int) -> None:
            try:
                client = Client(config, host=HOST, port=emulator.port, timeout=10)
                session = KrlSession(client, alive_flag=20, recv_flag=30, time_out=10)
                with session:
                    out = [session.MSR_Start_Measure(p, f"P{p}", "", 1).MSR_Status]
                    out += [session.MSR_Measure_Feature(p, i) for i in (1, 2)]
                    out.append(session.MSR_Set_Piece_Info(p, f"K{p}"))
                    end = session.MSR_End_Measure(p)
                    out += [end.MSR_Status, end.Judge, *end.Failed_Count]
                    out.append(session.MSR_View_Piece_Data(p, f"K{p}"))
                results[p] = out
            except Exception as exc:
                results[p] = exc

        threads = [threading.Thread(target=robot, args=(p,)) for p in parts]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=60)
        assert not any(t.is_alive() for t in threads)
        for p in parts:
            judge = [int(v) for v in PATTERNS[p % 4][1].split(b",")]
            assert results[p] == [8100, 8101, 8101, 8103, 8102, *judge, 8104], p
