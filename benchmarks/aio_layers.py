"""Where an asyncio per-command call's Python time goes, with the socket calls stubbed.

    PYTHONPATH=. python benchmarks/aio_layers.py            # 5 rounds of 5,000 calls

Each row adds a layer to the one above; the floor's ``sock_connect`` / ``sock_sendall`` /
``sock_recv`` return at once (a reply ``802,8101``), as do the transports' own socket
calls, so what is left is the Python of each layer, hot, plus a real
``socket()``/``close()``. The last two
rows are the sync ``Client`` and ``KrlSession`` with the socket module stubbed the same
way, for comparison. Nothing connects anywhere. Best of 5 rounds, µs per call.
"""

from __future__ import annotations

import asyncio
import select
import socket
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import mmkuka  # noqa: E402
import mmkuka._aio_transport as aio_transport  # noqa: E402
import mmkuka._transport as sync_transport  # noqa: E402
from mmkuka._aio_transport import AsyncTransport  # noqa: E402
from mmkuka._transport import Transport  # noqa: E402
from mmkuka.aio import AsyncClient, MM_Init_Socket  # noqa: E402
from mmkuka.protocol import default_codec  # noqa: E402

REPLY = b"802,8101\r\n"
CALLS, ROUNDS = 5000, 5
PORT = 4000  # never connected: every socket call is stubbed


class StubbedLoop(asyncio.SelectorEventLoop):
    """A loop whose socket coroutines complete at once."""

    async def sock_connect(self, sock: socket.socket, address: Any) -> None:
        return None

    async def sock_sendall(self, sock: socket.socket, data: bytes) -> None:
        return None

    async def sock_recv(self, sock: socket.socket, n: int) -> bytes:
        return REPLY


class StubbedSocket(socket.socket):
    """A socket whose calls return at once (a real descriptor, made and closed)."""

    def __init__(self, *args: object) -> None:
        super().__init__(socket.AF_INET, socket.SOCK_STREAM)

    def settimeout(self, seconds: object) -> None:
        pass

    def setblocking(self, flag: bool) -> None:
        pass

    def gettimeout(self) -> float:
        return 0.0

    def connect_ex(self, address: object) -> int:
        return 0

    def setsockopt(self, *args: object) -> None:
        pass

    def send(self, data: bytes) -> int:
        return len(data)

    def recv(self, n: int, *flags: int) -> bytes:  # type: ignore[override]
        return REPLY


class StubbedSocketModule:
    socket = StubbedSocket

    def __getattr__(self, name: str) -> Any:
        return getattr(socket, name)


class StubbedPoll:
    """A poll object for a stubbed socket: nothing waiting on a fresh connection (a
    zero timeout), the reply ready whenever the transport waits for it."""

    def register(self, sock: object, events: int) -> None:
        pass

    def poll(self, timeout_ms: float) -> list[tuple[int, int]]:
        return [(3, select.POLLIN)] if timeout_ms else []


class StubbedSelectModule:
    poll = StubbedPoll

    def __getattr__(self, name: str) -> Any:
        return getattr(select, name)


def best(call: Callable[[], object]) -> float:
    times = []
    for _ in range(ROUNDS):
        start = time.perf_counter()
        for _ in range(CALLS):
            call()
        times.append((time.perf_counter() - start) / CALLS * 1e6)
    return min(times)


async def async_rows() -> list[tuple[str, float]]:
    loop = asyncio.get_running_loop()
    codec = default_codec()
    request = codec.request("MSR_Measure_Feature", {"RobotID": 1, "Index_Num": 1})

    async def floor() -> None:
        task = asyncio.current_task()
        assert task is not None
        timer = loop.call_at(loop.time() + 5, task.cancel)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setblocking(False)
            await loop.sock_connect(sock, ("127.0.0.1", PORT))
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            await loop.sock_sendall(sock, b"802,1,1\r\n")
            await loop.sock_recv(sock, 256)
        finally:
            timer.cancel()
            sock.close()

    bare = AsyncTransport(Transport("127.0.0.1", PORT, profile=codec))
    client = AsyncClient(host="127.0.0.1", port=PORT, timeout=5)
    session = await MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1", port=PORT, install=False
    )
    rows: list[tuple[str, Callable[[], Awaitable[object]]]] = [
        ("minimal asyncio client", floor),
        ("+ AsyncTransport", lambda: bare.exchange(request, time.monotonic() + 5)),
        ("+ $FLAG mirror", lambda: client.transport.exchange(request, time.monotonic() + 5)),
        ("+ AsyncClient.measure_feature", lambda: client.measure_feature(1, 1)),
        ("async KRL MSR_Measure_Feature", lambda: session.MSR_Measure_Feature(1, 1)),
    ]  # fmt: skip
    out = []
    for label, make in rows:
        times = []
        for _ in range(ROUNDS):
            start = time.perf_counter()
            for _ in range(CALLS):
                await make()
            times.append((time.perf_counter() - start) / CALLS * 1e6)
        out.append((label, min(times)))
    return out


def main() -> int:
    # The transports' sockets: stubbed for both paths (on the standard loop, the asyncio
    # transport makes its own socket calls; only the floor uses the loop's sock_*).
    for module in (sync_transport, aio_transport):
        module.socket = StubbedSocketModule()  # type: ignore[assignment]
    sync_transport.select = StubbedSelectModule()  # type: ignore[assignment]
    loop = StubbedLoop()
    try:
        rows = loop.run_until_complete(async_rows())
    finally:
        loop.close()
    client = mmkuka.Client(host="127.0.0.1", port=PORT, timeout=5)
    session = mmkuka.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1", port=PORT, install=False
    )
    rows.append(("sync Client.measure_feature", best(lambda: client.measure_feature(1, 1))))
    rows.append(("sync KRL MSR_Measure_Feature", best(lambda: session.MSR_Measure_Feature(1, 1))))
    for label, us in rows:
        print(f"{label:40} {us:6.1f} µs/call")
    return 0


if __name__ == "__main__":
    sys.exit(main())
