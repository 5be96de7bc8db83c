"""Shared fixtures: a scripted loopback server, loopback configs and KRL sessions.

Nothing here (or in any test) connects anywhere but 127.0.0.1: the bundled XML names
192.168.174.1, so every config and session made here is pointed at the test server.

Hypothesis profiles: ``ci`` (the default) and ``long``; pick one with
``HYPOTHESIS_PROFILE=long``. Tests that set their own ``@settings`` keep them.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import tempfile
from collections.abc import Callable, Iterator
from typing import Any

import attrs
import pytest
from hypothesis import HealthCheck, settings
from scripted_server import HOST, Action, ScriptedServer

from mmkuka._client import Client
from mmkuka._config import EkiConfig, bundled_config_path, load_config
from mmkuka._krl import KrlSession

# A fixed example count so CI effort is known: every property runs this many examples.
settings.register_profile(
    "ci",
    max_examples=300,
    deadline=None,  # two busy cores: per-example timing is not what we test
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "long", max_examples=5000, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

_BASE: EkiConfig = load_config(bundled_config_path())

# The asyncio tests' event loop: the standard library's, or uvloop's with
# MMKUKA_TEST_LOOP=uvloop (CI runs tests/aio both ways: the transport waits for a reply
# with the standard loop's own selector calls, on other loops with loop.sock_recv).
TEST_LOOP = os.environ.get("MMKUKA_TEST_LOOP", "asyncio")
if TEST_LOOP == "uvloop":
    import asyncio

    import uvloop

    asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
elif TEST_LOOP != "asyncio":
    raise RuntimeError(f"MMKUKA_TEST_LOOP={TEST_LOOP!r}: use 'asyncio' or 'uvloop'")


class NonLoopbackConnect(AssertionError):
    """A test tried to open a connection to an address other than loopback."""


def _require_loopback_host(host: object) -> None:
    """Refuse any host but a loopback address (or ``localhost``, for the calls that
    resolve names themselves)."""
    text = str(host).split("%", 1)[0]
    try:
        loopback = ipaddress.ip_address(text).is_loopback
    except ValueError:
        loopback = text == "localhost"
    if not loopback:
        raise NonLoopbackConnect(f"a test tried to connect to {host!r}; loopback only")


def _require_loopback(sock: socket.socket, address: Any) -> None:
    if sock.family in (socket.AF_INET, socket.AF_INET6):
        _require_loopback_host(address[0])


_real_connect = socket.socket.connect
_real_connect_ex = socket.socket.connect_ex

# The same guard for every Python subprocess a test starts (``python -m mmkuka ...``,
# the examples, pytest-in-pytest): a ``sitecustomize`` on PYTHONPATH, which the
# subprocess helpers keep (they prepend the checkout to it, never replace it).
_SUBPROCESS_GUARD = """
import ipaddress, socket

_connect, _connect_ex = socket.socket.connect, socket.socket.connect_ex


def _check(sock, address):
    if sock.family in (socket.AF_INET, socket.AF_INET6):
        host = str(address[0]).split("%", 1)[0]
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise ConnectionRefusedError(f"test subprocess: {host} is beyond loopback")


def connect(self, address):
    _check(self, address)
    return _connect(self, address)


def connect_ex(self, address):
    _check(self, address)
    return _connect_ex(self, address)


socket.socket.connect, socket.socket.connect_ex = connect, connect_ex
"""
_GUARD_DIR = tempfile.mkdtemp(prefix="mmkuka-loopback-guard-")
with open(os.path.join(_GUARD_DIR, "sitecustomize.py"), "w", encoding="utf-8") as _guard:
    _guard.write(_SUBPROCESS_GUARD)
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in (_GUARD_DIR, os.environ.get("PYTHONPATH")) if p
)


def _guarded_connect(self: socket.socket, address: Any) -> None:
    _require_loopback(self, address)
    _real_connect(self, address)


def _guarded_connect_ex(self: socket.socket, address: Any) -> int:
    _require_loopback(self, address)
    return _real_connect_ex(self, address)


# uvloop's own connecting calls, as they were before the guard wrapped them (filled by
# _uvloop_guards; a test can stub them, so that a broken guard still sends nothing).
_uvloop_real: dict[str, Any] = {}


def _uvloop_guards() -> list[tuple[Any, str, Any]]:
    """``(class, name, guarded)`` for uvloop's loop: its ``sock_connect`` and
    ``create_connection`` connect in C, past ``socket.socket.connect``. Empty when
    uvloop is not installed."""
    try:
        import uvloop
    except ImportError:
        return []
    loop_class = uvloop.Loop
    _uvloop_real["sock_connect"] = loop_class.sock_connect
    _uvloop_real["create_connection"] = loop_class.create_connection

    async def sock_connect(self: Any, sock: socket.socket, address: Any) -> None:
        _require_loopback(sock, address)
        await _uvloop_real["sock_connect"](self, sock, address)

    async def create_connection(self: Any, *args: Any, **kwargs: Any) -> Any:
        host = kwargs.get("host", args[1] if len(args) > 1 else None)
        if host is not None or kwargs.get("sock") is None:
            _require_loopback_host(host)
        return await _uvloop_real["create_connection"](self, *args, **kwargs)

    return [
        (loop_class, "sock_connect", sock_connect),
        (loop_class, "create_connection", create_connection),
    ]


@pytest.fixture(autouse=True, scope="session")
def loopback_only() -> Iterator[None]:
    """Refuse, for the whole run, any in-process connect to a non-loopback address.

    The bundled XML points at 192.168.174.1: a test that forgot a host override
    fails here instead of sending traffic into a private network. With uvloop
    installed, its own connecting calls are guarded too.
    """
    socket.socket.connect = _guarded_connect  # type: ignore[method-assign]
    socket.socket.connect_ex = _guarded_connect_ex  # type: ignore[method-assign]
    guards = _uvloop_guards()
    for cls, name, guarded in guards:
        setattr(cls, name, guarded)
    try:
        yield
    finally:
        socket.socket.connect = _real_connect  # type: ignore[method-assign]
        socket.socket.connect_ex = _real_connect_ex  # type: ignore[method-assign]
        for cls, name, _ in guards:
            setattr(cls, name, _uvloop_real[name])


@pytest.fixture
def make_server() -> Iterator[Callable[..., ScriptedServer]]:
    """``make_server(*scripts, **options)`` -> a started :class:`ScriptedServer`.

    Every server made is stopped at teardown; a thread that does not stop fails the test.
    """
    servers: list[ScriptedServer] = []

    def make(*scripts: list[Action], **options: Any) -> ScriptedServer:
        server = ScriptedServer(*scripts, **options).start()
        servers.append(server)
        return server

    yield make
    for server in servers:
        server.stop()


def loopback_config(port: int, **changes: Any) -> EkiConfig:
    """The bundled XML pointed at ``127.0.0.1:port``, with attribute ``changes``."""
    return attrs.evolve(_BASE.with_server(HOST, port), **changes)


@pytest.fixture
def config_for() -> Callable[..., EkiConfig]:
    """``config_for(port, **changes)``: see :func:`loopback_config`."""
    return loopback_config


@pytest.fixture
def make_session() -> Iterator[Callable[..., KrlSession]]:
    """``make_session(port, time_out=0.5, persistent=False, **config_changes)``.

    A :class:`KrlSession` like the one ``MM_Init_Socket`` returns, for a loopback
    config with changes (small ``buffsize_limit``, short ``connect_timeout_s`` ...).
    It is not installed as the module default. Closed at teardown.
    """
    sessions: list[KrlSession] = []

    def make(
        port: int, time_out: float = 0.5, persistent: bool = False, **changes: Any
    ) -> KrlSession:
        config = loopback_config(port, **changes)
        client = Client(config, timeout=time_out, persistent=persistent)
        assert config.alive_flag is not None and config.recv_flag is not None
        session = KrlSession(
            client, alive_flag=config.alive_flag, recv_flag=config.recv_flag, time_out=time_out
        )
        sessions.append(session)
        return session

    yield make
    for session in sessions:
        session.close()


# Modules whose tests wait on deadlines, drive whole cells or start browsers and
# subprocesses: all marked slow, so that `pytest -m "not slow"` stays a quick loop
# (single slow tests elsewhere carry @pytest.mark.slow themselves).
SLOW_MODULES = frozenset(
    {
        "aio/test_aio_faults.py",
        "aio/test_aio_leaks.py",
        "aio/test_aio_scale.py",
        "aio/test_aio_cancel.py",
        "aio/test_aio_calibration.py",
        "emulator/test_emulator_attacks.py",
        "emulator/test_emulator_web_api.py",
        "emulator/test_emulator_web_browser.py",
        "emulator/test_emulator_strict.py",
        "emulator/test_emulator_service.py",
        "tools/test_proxy_idle.py",
        "tools/test_learn_hostile.py",
        "tools/test_proxy_cli_lines.py",
        "docs/test_real_cell_workflow.py",
        "config/test_toml_hostile.py",
        "docs/test_snippets.py",
        "krl_program/test_krl_runner_cli.py",
        "aio/test_aio_client.py",
        "aio/test_aio_docs.py",
        "cli/test_cli_emulator.py",
        "protocol/test_learn_roundtrip.py",
        "emulator/test_emulator_replay.py",
        "tools/test_proxy.py",
    }
)
_TESTS = os.path.dirname(os.path.abspath(__file__))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test of :data:`SLOW_MODULES` slow."""
    for item in items:
        relative = os.path.relpath(str(item.path), _TESTS).replace(os.sep, "/")
        if relative in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
