"""The suite's own guard: nothing in a test may connect beyond loopback."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys

import conftest
import pytest
from conftest import NonLoopbackConnect

import mmkuka
import mmkuka._krl as krl


def test_guard_refuses_the_bundled_address_before_any_packet(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The bundled XML's server; the guard raises before the kernel sends a SYN. Should
    # the guard ever let it through, the call still stops here, not in the network.
    monkeypatch.setattr(conftest, "_real_connect", lambda *a: pytest.fail("guard let it pass"))
    with pytest.raises(NonLoopbackConnect), socket.socket() as sock:
        sock.connect(("192.168.174.1", 4000))


def test_subprocesses_get_the_same_guard() -> None:
    # Every `python -m mmkuka ...` a test starts inherits PYTHONPATH, hence the guard.
    # The subprocess's real connect is stubbed first: should its guard ever let the
    # address through, it exits 3 there instead of sending a packet.
    code = (
        "import os, socket, sitecustomize; sitecustomize._connect = lambda *a: os._exit(3); "
        "socket.socket().connect(('192.0.2.1', 9))"  # TEST-NET-1
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=30, env=dict(os.environ))  # fmt: skip
    assert done.returncode == 1
    assert "test subprocess: 192.0.2.1 is beyond loopback" in done.stderr


def test_a_krl_session_without_host_override_fails_loudly(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Forgetting host= must not turn into traffic (nor into a quiet -99). The transport
    # connects with connect_ex (the asyncio path with connect): both real calls are
    # stubbed, so even a broken guard sends nothing.
    for name in ("_real_connect", "_real_connect_ex"):
        monkeypatch.setattr(conftest, name, lambda *a: pytest.fail("guard let it pass"))
    previous = krl._default_session
    try:
        session = mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 1)
        with pytest.raises(NonLoopbackConnect):
            session.MSR_Measure_Feature(1, 1)
    finally:
        krl._default_session = previous


def test_guard_lets_loopback_through() -> None:
    with socket.create_server(("127.0.0.1", 0)) as server, socket.socket() as sock:
        assert sock.connect_ex(server.getsockname()) == 0


def test_an_async_session_without_host_override_fails_loudly(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for name in ("_real_connect", "_real_connect_ex"):
        monkeypatch.setattr(conftest, name, lambda *a: pytest.fail("guard let it pass"))

    async def body() -> None:
        import mmkuka.aio

        session = await mmkuka.aio.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 1, install=False)
        try:
            with pytest.raises(NonLoopbackConnect):
                await session.MSR_Measure_Feature(1, 1)
        finally:
            await session.close()

    asyncio.run(body())


def test_uvloop_connects_are_guarded_too(monkeypatch: pytest.MonkeyPatch) -> None:
    # uvloop connects in C, past socket.socket.connect: its calls are wrapped as well.
    uvloop = pytest.importorskip("uvloop")
    real = dict(conftest._uvloop_real)

    async def refused(*args: object, **kwargs: object) -> None:
        pytest.fail("guard let it pass")  # (a stub: a broken guard sends nothing)

    async def body() -> None:
        loop = asyncio.get_running_loop()
        for name in real:
            monkeypatch.setitem(conftest._uvloop_real, name, refused)
        with pytest.raises(NonLoopbackConnect), socket.socket() as sock:
            sock.setblocking(False)
            await loop.sock_connect(sock, ("192.0.2.1", 9))  # TEST-NET-1
        with pytest.raises(NonLoopbackConnect):
            await loop.create_connection(asyncio.Protocol, "192.0.2.1", 9)
        with pytest.raises(NonLoopbackConnect):
            await loop.create_connection(asyncio.Protocol, host="example.com", port=9)
        conftest._uvloop_real.update(real)  # loopback: the real call
        with socket.create_server(("127.0.0.1", 0)) as server:
            transport, _ = await loop.create_connection(
                asyncio.Protocol, "127.0.0.1", server.getsockname()[1]
            )
            transport.close()

    uvloop.run(body())
