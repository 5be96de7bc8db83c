"""Issue 12: the emulator's connection layer — event loops, slices, back-pressure, fairness.

The slice and back-pressure contracts are checked on one connection driven by hand on
its own event loop, with a recording transport: exact bytes written per loop turn. The
fairness check runs on loopback (127.0.0.1, port 0): a robot's KRL cycles while 20
clients pipeline requests as fast as the emulator takes them. Every loop is bounded.
Speed targets live in ``benchmarks/run.py``; nothing here asserts a latency.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import selectors
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from mmkuka._config import bundled_config_path
from mmkuka._krl import MM_Init_Socket
from mmkuka.emulator import Emulator
from mmkuka.emulator import _server as server

HOST = "127.0.0.1"
HAS_UVLOOP = importlib.util.find_spec("uvloop") is not None
SLICE = server.SLICE_RECORDS
REQUEST, REPLY = b"800,1,1\r\n", b"800,8105\r\n"


@pytest.fixture(
    params=[
        "asyncio",
        pytest.param(
            "uvloop", marks=pytest.mark.skipif(not HAS_UVLOOP, reason="uvloop not installed")
        ),
    ]
)
def loop_name(request: pytest.FixtureRequest) -> str:
    return str(request.param)


# -- choosing the event loop -----------------------------------------------------------


def test_auto_takes_uvloop_when_installed_and_asyncio_refuses_it() -> None:
    assert Emulator(host=HOST).event_loop == ("uvloop" if HAS_UVLOOP else "asyncio")
    assert Emulator(host=HOST, loop="asyncio").event_loop == "asyncio"


def test_unknown_loop_is_refused_naming_the_choices() -> None:
    with pytest.raises(ValueError, match=r"loop='trio' must be one of auto, asyncio, uvloop"):
        Emulator(host=HOST, loop="trio")


@pytest.mark.skipif(HAS_UVLOOP, reason="uvloop is installed")
def test_uvloop_asked_for_and_missing_says_how_to_get_it() -> None:
    with pytest.raises(ValueError, match=r"loop='uvloop': uvloop is not installed.*mmkuka\[fast\]"):
        Emulator(host=HOST, loop="uvloop")


def test_each_loop_serves_the_same_bytes(loop_name: str) -> None:
    with Emulator(host=HOST, loop=loop_name) as emulator:
        assert emulator.event_loop == loop_name
        with socket.create_connection(emulator.address, timeout=5) as sock:
            sock.sendall(REQUEST + b"999,1\r\n" + b"801,1,p,,1,0,0,0,0,0,0,0,0\r\n")
            got = b""
            while got.count(b"\r\n") < 3:
                chunk = sock.recv(4096)
                assert chunk, got
                got += chunk
        assert got == REPLY + b"999,8002\r\n" + b"801,8100,0\r\n"


# -- one connection, driven by hand ----------------------------------------------------


class Recorder:
    """The transport methods the emulator's protocol uses, recording what it does."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.writes: list[bytes] = []
        self.reading = True
        self.closed = False
        self.protocol: asyncio.Protocol | None = None

    def get_extra_info(self, name: str, default: object = None) -> object:
        return (HOST, 40000) if name == "peername" else default

    def write(self, data: bytes) -> None:
        self.writes.append(bytes(data))

    def is_closing(self) -> bool:
        return self.closed

    def pause_reading(self) -> None:
        self.reading = False

    def resume_reading(self) -> None:
        self.reading = True

    def close(self) -> None:
        self.closed = True
        assert self.protocol is not None
        self.loop.call_soon(self.protocol.connection_lost, None)

    abort = close


@pytest.fixture
def hand() -> Iterator[tuple[Emulator, asyncio.AbstractEventLoop]]:
    """An emulator that is not started, and an event loop to drive its protocol on."""
    emulator = Emulator(host=HOST, loop="asyncio")
    loop = asyncio.new_event_loop()
    emulator._loop = loop  # what the serving thread sets
    try:
        yield emulator, loop
    finally:
        loop.close()


def turn(loop: asyncio.AbstractEventLoop) -> None:
    """Run exactly one event-loop turn (the callbacks ready now)."""
    loop.call_soon(loop.stop)
    loop.run_forever()


def connect(emulator: Emulator, loop: asyncio.AbstractEventLoop) -> tuple[Recorder, server._Link]:
    """A protocol instance on ``loop`` with a recording transport."""
    transport = Recorder(loop)
    protocol = server._Link(emulator)
    transport.protocol = protocol
    protocol.connection_made(transport)  # type: ignore[arg-type]
    return transport, protocol


def test_pipelined_requests_are_answered_one_slice_per_loop_turn(
    hand: tuple[Emulator, asyncio.AbstractEventLoop],
) -> None:
    emulator, loop = hand
    transport, link = connect(emulator, loop)
    link.data_received(REQUEST * (3 * SLICE + 4))
    # One slice, one write; reading paused while requests are held.
    assert transport.writes == [REPLY * SLICE] and not transport.reading
    for _ in range(2):
        turn(loop)
        assert transport.writes[-1] == REPLY * SLICE and not transport.reading
    turn(loop)
    assert transport.writes == [REPLY * SLICE] * 3 + [REPLY * 4]
    assert transport.reading  # nothing held: reading again
    assert len(emulator.exchanges) == 3 * SLICE + 4


def test_a_chunk_over_the_buffer_limit_is_held_unread_and_answered_in_order(
    hand: tuple[Emulator, asyncio.AbstractEventLoop],
) -> None:
    emulator, loop = hand
    lines = [b"805,1,S%d\r\n" % n for n in range(20_000)]  # ~200 KB: over the 64 KiB limit
    transport, link = connect(emulator, loop)
    link.data_received(b"".join(lines))
    for _ in range(len(lines) // SLICE + 2):  # bounded
        if transport.reading:
            break
        turn(loop)
    assert transport.reading
    assert b"".join(transport.writes) == b"805,8004\r\n" * len(lines)
    assert [x.request for x in emulator.exchanges] == [line[:-2] for line in lines]


def test_a_client_that_does_not_read_is_paused_until_it_does(
    hand: tuple[Emulator, asyncio.AbstractEventLoop],
) -> None:
    emulator, loop = hand
    transport, link = connect(emulator, loop)
    link.data_received(REQUEST * 3)
    assert transport.writes == [REPLY * 3]
    link.pause_writing()  # the transport's buffer passed its high-water mark
    assert not transport.reading
    link.data_received(REQUEST * 5)  # read just before the pause took effect
    for _ in range(3):
        turn(loop)
    assert transport.writes == [REPLY * 3] and len(emulator.exchanges) == 3  # nothing run
    link.resume_writing()
    turn(loop)
    assert transport.writes == [REPLY * 3, REPLY * 5] and len(emulator.exchanges) == 8
    assert transport.reading


def test_a_client_that_never_reads_is_given_up_and_its_requests_still_run(
    hand: tuple[Emulator, asyncio.AbstractEventLoop],
) -> None:
    emulator, loop = hand
    transport, link = connect(emulator, loop)
    link.data_received(REQUEST * 2)
    link.pause_writing()
    link.data_received(REQUEST * 3)
    link.idle()  # its idle deadline passed with the replies still unread
    assert transport.closed
    turn(loop)
    replies = [x.reply for x in emulator.exchanges]
    assert replies == [REPLY] * 2 + [None] * 3  # executed, nothing more sent
    assert transport.writes == [REPLY * 2] and emulator.connections == 0


def test_a_client_gone_while_requests_are_held_still_has_them_executed(
    hand: tuple[Emulator, asyncio.AbstractEventLoop],
) -> None:
    emulator, loop = hand
    transport, link = connect(emulator, loop)
    link.data_received(b"801,1,p,,1,0,0,0,0,0,0,0,0\r\n" + b"802,1,1\r\n" * 100 + b"803,1\r\n")
    transport.closed = True
    link.connection_lost(ConnectionResetError("reset"))
    for _ in range(10):
        turn(loop)
    assert len(emulator.exchanges) == 102 and emulator.history[0].features == (1,)
    assert emulator.connections == 0


# -- fairness on loopback --------------------------------------------------------------


class Flood:
    """``clients`` clients pipelining ``size`` bytes each from one thread; half of them
    read their replies, the others never do."""

    LINE = b"805,2,NOSUCH\r\n"  # answered 8004; changes no state

    def __init__(self, address: tuple[str, int], clients: int, size: int) -> None:
        self.data = memoryview(self.LINE * (size // len(self.LINE)))
        self.socks = [socket.create_connection(address, timeout=5) for _ in range(clients)]
        self.sent = dict.fromkeys(self.socks, 0)
        self.stop = threading.Event()
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            with selectors.DefaultSelector() as selector:
                for n, sock in enumerate(self.socks):
                    sock.setblocking(False)
                    reads = selectors.EVENT_READ if n % 2 == 0 else 0
                    selector.register(sock, selectors.EVENT_WRITE | reads)
                deadline = time.monotonic() + 60
                while not self.stop.is_set() and time.monotonic() < deadline:
                    for key, mask in selector.select(timeout=0.05):
                        sock = key.fileobj
                        assert isinstance(sock, socket.socket)
                        with contextlib.suppress(BlockingIOError):
                            if mask & selectors.EVENT_READ:
                                sock.recv(1 << 20)
                            at = self.sent[sock]
                            if mask & selectors.EVENT_WRITE and at < len(self.data):
                                self.sent[sock] += sock.send(self.data[at : at + 65536])
        except BaseException as exc:  # reported by the test
            self.errors.append(exc)

    def __enter__(self) -> Flood:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(30)
        for sock in self.socks:
            sock.close()


def test_a_robot_is_served_while_20_clients_pipeline_4_mib_each(
    loop_name: str, record_property: Callable[[str, object], None]
) -> None:
    # Time_Out 2 s: before issue 12 this flood kept the robot at -99 for over 20 s.
    with Emulator(host=HOST, loop=loop_name) as emulator:
        session = MM_Init_Socket(
            "XML_Kuka_MSR", 20, 30, 2, host=HOST, port=emulator.port,
            config_dir=bundled_config_path().parent,
        )  # fmt: skip
        latencies: list[float] = []
        statuses: list[int] = []
        try:
            with Flood(emulator.address, 20, 4 << 20) as flood:
                time.sleep(0.2)  # the flood is under way
                for n in range(3):
                    for call in (
                        lambda n=n: session.MSR_Start_Measure(1, "p", f"FAIR{n}", 1).MSR_Status,
                        lambda: session.MSR_Measure_Feature(1, 1),
                        lambda: session.MSR_Measure_Feature(1, 2),
                        lambda: session.MSR_End_Measure(1).MSR_Status,
                    ):
                        start = time.monotonic()
                        statuses.append(call())
                        latencies.append(time.monotonic() - start)
                unsent = sum(len(flood.data) - sent for sent in flood.sent.values())
        finally:
            session.close()
        assert not flood.errors, flood.errors
    assert statuses == [8100, 8101, 8101, 8102] * 3, (statuses, session.last_error)
    assert unsent > 0  # the flood was still pipelining when the robot was done
    worst = sorted(latencies)[-1]
    record_property("robot_max_latency_ms", round(worst * 1000, 1))
    print(f"robot per-command latency under the flood ({loop_name}): max {worst * 1000:.1f} ms")


# -- what a reply's exchange promises ---------------------------------------------------


def test_a_reply_held_by_the_client_has_its_exchange_recorded(loop_name: str) -> None:
    # The usual reply is written before its exchange is recorded (the lock held across):
    # a client thread that holds the reply must still find it, a connection per command.
    with Emulator(host=HOST, loop=loop_name) as emulator:
        for n in range(1, 201):
            with socket.create_connection(emulator.address, timeout=5) as sock:
                sock.sendall(REQUEST)
                assert sock.recv(64) == REPLY
            exchanges = emulator.exchanges
            assert len(exchanges) == n
            last = exchanges[-1]
            assert (last.request, last.reply, last.status) == (REQUEST[:-2], REPLY, 8105)
            assert last.received_at <= last.replied_at  # type: ignore[operator]
            assert last.peer.startswith(f"{HOST}:")


def test_listeners_see_every_exchange_and_one_that_raises_costs_no_reply(
    loop_name: str, caplog: pytest.LogCaptureFixture
) -> None:
    seen: list[bytes] = []

    def broken(exchange: server.RecordedExchange) -> None:
        raise RuntimeError("listener bug")

    with Emulator(host=HOST, loop=loop_name) as emulator:
        emulator.listeners.append(lambda x: seen.append(x.request))
        emulator.listeners.append(broken)
        with socket.create_connection(emulator.address, timeout=5) as sock:
            for _ in range(3):
                sock.sendall(REQUEST)
                assert sock.recv(64) == REPLY
    assert seen == [REQUEST[:-2]] * 3
    assert "listener" in caplog.text and "listener bug" in caplog.text
