"""Issue 6 item 7: the emulator keeps serving a well-behaved robot while it is attacked.

Each test starts an emulator, starts one attack on loopback (500 idle connections,
10 MiB lines without a terminator, slowloris tricklers, garbage, half-open and reset
connections), runs a full KRL measurement cycle *during* the attack and checks every
reply, then checks that the attack's connections are gone (the emulator's connection
count returns to 0 within a bounded wait) and that the test process holds no extra
threads or file descriptors.

127.0.0.1 only. Every loop is bounded in count and time, every thread is joined with
a timeout, every emulator is stopped in a ``finally`` (``with``). Waits are polls with
deadlines of several seconds; no assert depends on fine timing.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import re
import resource
import socket
import struct
import threading
import time
import tracemalloc
from collections.abc import Callable, Iterator

import pytest
from netutil import closed_by_peer, wait_for

from mmkuka._config import bundled_config_path
from mmkuka._krl import MM_Init_Socket
from mmkuka.emulator import Emulator

HOST = "127.0.0.1"
HAS_PROC_FD = os.path.isdir("/proc/self/fd")
LINGER_0 = struct.pack("ii", 1, 0)  # SO_LINGER on, 0 s: close() sends RST, no FIN
MIB = 1024 * 1024

pytestmark = pytest.mark.skipif(not HAS_PROC_FD, reason="counts fds in /proc/self/fd")


# -- helpers ---------------------------------------------------------------------------


def counts() -> tuple[int, int]:
    """(threads, open file descriptors) of this process."""
    return threading.active_count(), len(os.listdir("/proc/self/fd"))


def robot_cycle(emulator: Emulator, sn: str) -> None:
    """A full KRL measurement cycle, every reply checked, then the history entry."""
    session = MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 10, host=HOST, port=emulator.port,
        config_dir=bundled_config_path().parent,
    )  # fmt: skip
    try:
        assert session.MSR_SW_PROJ(1, 1) == 8105
        assert session.MSR_Start_Measure(1, "zcl", "", 1, 10, 20, 30, 40, 50, 60, 70, 80) == (
            0,
            8100,
        )
        assert [session.MSR_Measure_Feature(1, i) for i in (1, 2, 3)] == [8101] * 3
        assert session.MSR_Set_Piece_Info(1, sn) == 8103
        end = session.MSR_End_Measure(1)
        assert (end.MSR_Status, end.Judge, list(end.Failed_Count)) == (8102, 1, [0, 0, 0])
        assert session.MSR_View_Piece_Data(1, sn) == 8104
        assert session.last_error is None
    finally:
        session.close()
    mine = [r for r in emulator.history if r.sn == sn]
    assert len(mine) == 1, mine
    record = mine[0]
    assert (record.part_id, record.name, record.features, record.judge) == (1, "zcl", (1, 2, 3), 1)
    assert record.customs == (10, 20, 30, 40, 50, 60, 70, 80)
    assert emulator.main_view == record


class Attackers:
    """Background attack threads: each runs a bounded function; errors are kept."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.threads: list[threading.Thread] = []
        self.errors: list[BaseException] = []

    def start(self, target: Callable[[], None], count: int) -> None:
        def run() -> None:
            try:
                target()
            except BaseException as exc:  # reported by join()
                self.errors.append(exc)

        for _ in range(count):
            thread = threading.Thread(target=run, daemon=True)
            thread.start()
            self.threads.append(thread)

    def join(self, timeout: float = 30.0) -> None:
        self.stop.set()
        deadline = time.monotonic() + timeout
        for thread in self.threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        assert not any(t.is_alive() for t in self.threads), "an attack thread did not end"
        assert not self.errors, self.errors


@pytest.fixture
def no_leaks() -> Iterator[None]:
    """The test leaves no extra thread or fd behind (checked after its emulator stopped)."""
    before = counts()
    yield
    assert wait_for(lambda: counts() == before), (counts(), before)


@contextlib.contextmanager
def fd_room(needed: int) -> Iterator[None]:
    """Raise the soft fd limit to at least ``needed`` for the block, then restore it."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft >= needed:
        yield
        return
    if hard != resource.RLIM_INFINITY and hard < needed:
        pytest.skip(f"needs {needed} file descriptors; the hard limit is {hard}")
    resource.setrlimit(resource.RLIMIT_NOFILE, (needed, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def after_attack(emulator: Emulator, baseline: tuple[int, int]) -> None:
    """The attack's connections are gone and the process is back to its baseline."""
    assert wait_for(lambda: emulator.connections == 0), emulator.connections
    assert wait_for(lambda: counts() == baseline), (counts(), baseline)


# -- 500 idle connections --------------------------------------------------------------


IDLE = 500


@pytest.mark.slow
def test_500_idle_connections_held_while_a_robot_is_served(no_leaks: None) -> None:
    # Each connection costs two fds here (client and emulator side, same process).
    with fd_room(2 * IDLE + 200), Emulator(host=HOST, idle_timeout=60) as emulator:
        baseline = counts()
        idle: list[socket.socket] = []
        try:
            for _ in range(IDLE):
                idle.append(socket.create_connection((HOST, emulator.port), timeout=10))
            assert wait_for(lambda: emulator.connections == IDLE), emulator.connections
            robot_cycle(emulator, "IDLE500")
            # The idle ones were held all along (not dropped to make room).
            assert wait_for(lambda: emulator.connections == IDLE), emulator.connections
        finally:
            for sock in idle:
                sock.close()
        after_attack(emulator, baseline)


@pytest.mark.slow
def test_500_idle_connections_are_dropped_at_the_idle_timeout(no_leaks: None) -> None:
    with fd_room(2 * IDLE + 200), Emulator(host=HOST, idle_timeout=2.0) as emulator:
        baseline = counts()
        idle: list[socket.socket] = []
        try:
            for _ in range(IDLE):
                idle.append(socket.create_connection((HOST, emulator.port), timeout=10))
            robot_cycle(emulator, "IDLEDROP")
            # Nobody closes them here: the emulator does, at its idle timeout.
            assert wait_for(lambda: emulator.connections == 0, timeout=20), emulator.connections
            assert all(closed_by_peer(sock, timeout=5) for sock in idle)
        finally:
            for sock in idle:
                sock.close()
        after_attack(emulator, baseline)


# -- 10 MiB lines without a terminator -------------------------------------------------

HUGE = 10 * MIB
CHUNK = b"7" * 65536  # sent over and over: the senders themselves hold 64 KiB, not 10 MiB
SENDERS = 4
HELD = re.compile(r"(\d+) bytes received without a record end \(BUFFSIZE limit (\d+)\)")
MORE_CUT = re.compile(r"(\d+) more connection\(s\) closed over the buffer limit")


def test_10_mib_lines_are_cut_at_the_buffer_limit(
    no_leaks: None, caplog: pytest.LogCaptureFixture
) -> None:
    results: list[tuple[int, bool]] = []

    def flood(port: int) -> None:
        sent = 0
        with socket.create_connection((HOST, port), timeout=10) as sock:
            try:
                while sent < HUGE:  # bounded: 160 chunks at most
                    sock.sendall(CHUNK)
                    sent += len(CHUNK)
            except OSError:  # reset / broken pipe: the emulator closed us; stop at once
                pass
            results.append((sent, closed_by_peer(sock)))

    tracemalloc.start()
    try:
        with caplog.at_level(logging.WARNING, logger="mmkuka.emulator"):
            with Emulator(host=HOST) as emulator:
                baseline = counts()
                start_traced = tracemalloc.get_traced_memory()[0]
                tracemalloc.reset_peak()
                attack = Attackers()
                attack.start(lambda: flood(emulator.port), SENDERS)
                robot_cycle(emulator, "HUGE10")
                attack.join()
                peak = tracemalloc.get_traced_memory()[1] - start_traced
                after_attack(emulator, baseline)
    finally:
        tracemalloc.stop()
    # Every sender was closed by the emulator (most get a reset long before 10 MiB:
    # what they did send sits in the kernel's socket buffers, not in the emulator).
    assert len(results) == SENDERS and all(closed for _, closed in results), results
    # The line was refused one byte past the limit: the emulator reads no more than
    # fits, so it never held more than buffer_limit + 1 bytes of a line. The first
    # refusal is logged in full, the others are counted in one summary (rate-limited).
    messages = [r.getMessage() for r in caplog.records]
    cut = [(int(m.group(1)), int(m.group(2))) for m in map(HELD.search, messages) if m]
    assert cut == [(65537, 65536)], cut
    more = [int(m.group(1)) for m in map(MORE_CUT.search, messages) if m]
    assert sum(more) == SENDERS - 1, messages
    # And the whole process (emulator, robot, senders) never held one such line.
    assert peak < 4 * MIB, f"peak {peak / MIB:.1f} MiB while {SENDERS} x 10 MiB were offered"


# -- slowloris -------------------------------------------------------------------------


@pytest.mark.slow
def test_slowloris_tricklers_are_dropped_at_the_idle_timeout(no_leaks: None) -> None:
    idle_timeout = 2.0
    dropped_after: list[float] = []
    slow_but_fine: list[bytes] = []

    def trickle_forever(port: int) -> None:
        # A request that never ends, one byte every 0.1 s: each byte arrives well
        # within the idle timeout, the request never does.
        with socket.create_connection((HOST, port), timeout=10) as sock:
            start = time.monotonic()
            sock.sendall(b"801,1,")
            sock.settimeout(0.1)
            for _ in range(150):  # bounded: 15 s at most
                try:
                    sock.sendall(b"9")
                    if not sock.recv(1):  # EOF: dropped
                        break
                except TimeoutError:
                    continue  # still open; the recv timeout paced us
                except OSError:  # reset: dropped
                    break
            else:
                return  # never dropped: the assert below fails
            dropped_after.append(time.monotonic() - start)

    def trickle_one_request(port: int) -> None:
        # Slow but complete within the idle timeout: served.
        with socket.create_connection((HOST, port), timeout=10) as sock:
            for byte in b"805,1,NOSUCH\r\n":
                sock.sendall(bytes([byte]))
                time.sleep(0.02)
            slow_but_fine.append(sock.recv(100))

    with Emulator(host=HOST, idle_timeout=idle_timeout) as emulator:
        baseline = counts()
        attack = Attackers()
        attack.start(lambda: trickle_forever(emulator.port), 20)
        attack.start(lambda: trickle_one_request(emulator.port), 5)
        robot_cycle(emulator, "SLOWLORIS")
        attack.join()
        after_attack(emulator, baseline)
    assert len(dropped_after) == 20, dropped_after
    # Dropped near the idle timeout (generous bound for a loaded 2-core machine).
    assert max(dropped_after) < idle_timeout + 5, dropped_after
    assert slow_but_fine == [b"805,8004\r\n"] * 5


# -- garbage ---------------------------------------------------------------------------

REFUSAL = re.compile(rb"^\d{1,9},(8002|7001)$")
CRAFTED = [
    b"," * 60_000 + b"\r\n",  # 60,001 empty fields
    b"801" + b",9" * 30_000 + b"\r\n",  # a known code with 30,000 fields
    b"802,1," + b"9" * 60_000 + b"\n",  # an integer of 60,000 digits
    b"\x00" * 5_000 + b"803,1,1\x00\r\n",  # NUL padding round a request with a field too many
    b"\xff\xfe\x80" * 1_000 + b"\r",  # non-ASCII
    "805,1,Überteil\r\n".encode(),  # non-ASCII in a field
    b"701," + b"-1e999," * 14 + b"x\r\n",  # calibration junk
    b"\r\n\r\n\x00\x00\n\t \r",  # only terminators and padding: no record, no reply
]


@pytest.mark.slow
def test_garbage_gets_refusals_and_changes_no_state(no_leaks: None) -> None:
    replies: list[bytes] = []
    lock = threading.Lock()

    def garbage(port: int, seed: int) -> None:
        rng = random.Random(seed)
        for round_ in range(6):  # bounded
            payload = bytearray()
            for _ in range(rng.randrange(1, 40)):
                if rng.random() < 0.2:
                    payload += rng.choice(CRAFTED)
                else:  # random bytes; CR and LF occur, so there are many short records
                    payload += rng.randbytes(rng.randrange(1, 2000))
            if round_ % 3 == 0:
                payload += rng.randbytes(70_000).replace(b"\r", b"").replace(b"\n", b"")
            with socket.create_connection((HOST, port), timeout=10) as sock:
                # Read while sending, so that neither side blocks on a full buffer.
                got = bytearray()
                reader = threading.Thread(target=drain, args=(sock, got))
                reader.start()
                with contextlib.suppress(OSError):  # closed over the limit: fine
                    sock.sendall(payload)
                    sock.shutdown(socket.SHUT_WR)
                reader.join(15)
                assert not reader.is_alive()
            with lock:
                replies.extend(line for line in bytes(got).split(b"\r\n") if line)

    def drain(sock: socket.socket, into: bytearray) -> None:
        deadline = time.monotonic() + 10
        with contextlib.suppress(OSError):
            while time.monotonic() < deadline and (chunk := sock.recv(65536)):
                into += chunk

    with Emulator(host=HOST) as emulator:
        baseline = counts()
        attack = Attackers()
        for seed in range(6):
            attack.start(lambda s=seed: garbage(emulator.port, s), 1)
        robot_cycle(emulator, "GARBAGE")
        attack.join()
        after_attack(emulator, baseline)
        # Garbage was answered with refusals only, and touched no state: the one
        # closed task is the robot's, and no task is open.
        assert len(emulator.history) == 1 and emulator.open_tasks == {}
    assert len(replies) > 50, len(replies)
    wrong = [r for r in replies if not REFUSAL.match(r)]
    assert not wrong, wrong[:5]


# -- half-open and vanished connections -----------------------------------------------


@pytest.mark.slow
def test_half_open_reset_and_vanished_clients(no_leaks: None) -> None:
    idle_timeout = 2.0
    kept: list[socket.socket] = []  # client sockets left open on our side

    def connect(port: int) -> socket.socket:
        return socket.create_connection((HOST, port), timeout=10)

    with Emulator(host=HOST, idle_timeout=idle_timeout) as emulator:
        port = emulator.port
        baseline = counts()
        try:
            for _ in range(30):
                # 1. a complete request, then shut the write side; never read
                sock = connect(port)
                sock.sendall(b"805,2,NOSUCH\r\n")
                sock.shutdown(socket.SHUT_WR)
                kept.append(sock)
                # 2. half a request (for part 2), then shut the write side
                sock = connect(port)
                sock.sendall(b"801,2,half,,1,0,0")
                sock.shutdown(socket.SHUT_WR)
                kept.append(sock)
                # 3. connect and shut the write side at once
                sock = connect(port)
                sock.shutdown(socket.SHUT_WR)
                kept.append(sock)
                # 4. half a request, then vanish with a reset (no FIN)
                sock = connect(port)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, LINGER_0)
                sock.sendall(b"801,2,gone,,1")
                sock.close()
                # 5. a complete request, then a reset before reading the reply
                sock = connect(port)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, LINGER_0)
                sock.sendall(b"805,2,NOSUCH\r\n")
                sock.close()
                # 6. half a request, then silence: no FIN, no RST (a pulled cable)
                sock = connect(port)
                sock.sendall(b"80")
                kept.append(sock)
            robot_cycle(emulator, "HALFOPEN")
            # The emulator ends every one of them by itself: the half-closed ones at
            # their EOF, the silent ones at the idle timeout; our sockets stay open.
            assert wait_for(lambda: emulator.connections == 0, timeout=idle_timeout + 15)
            answered = [s for i, s in enumerate(kept) if i % 4 == 0]
            for sock in answered:  # kind 1 got its reply before the close
                sock.settimeout(5)
                assert sock.recv(100) == b"805,8004\r\n"
            assert all(closed_by_peer(s, timeout=5) for s in kept)
        finally:
            for sock in kept:
                sock.close()
        after_attack(emulator, baseline)
        # The cut requests opened nothing; the complete ones were answered.
        assert 2 not in emulator.open_tasks
        assert sum(1 for x in emulator.exchanges if x.request == b"805,2,NOSUCH") == 60
