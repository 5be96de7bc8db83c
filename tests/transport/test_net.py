"""``mmkuka._net.is_loopback``: the one loopback test the emulator and the proxy share."""

from __future__ import annotations

import pytest

import mmkuka._commands._common
import mmkuka._commands.proxy
import mmkuka._proxy
import mmkuka.emulator._server
from mmkuka._net import is_loopback


@pytest.mark.parametrize(
    "host",
    [
        "127.0.0.1", "127.1.2.3", "127.255.255.254", "::1", "0:0:0:0:0:0:0:1",
        "localhost", "LOCALHOST", "localhost.", " 127.0.0.1 ",
        "::1%lo", "::1%1", "[::1]", "[::1%lo]", "::ffff:127.0.0.1",
    ],
)  # fmt: skip
def test_loopback(host: str) -> None:
    assert is_loopback(host)


@pytest.mark.parametrize(
    "host",
    [
        "", " ", "0.0.0.0", "::", "203.0.113.5", "192.168.174.1", "fe80::1%lo",
        "::ffff:10.0.0.1", "not-an-ip", "localhost.example.com", "127.0.0.1.example",
        "%lo", "[127.0.0.1", "1.2.3.4%lo",
    ],
)  # fmt: skip
def test_not_loopback(host: str) -> None:
    assert not is_loopback(host)


def test_every_user_shares_the_one_implementation() -> None:
    for module in (mmkuka._proxy, mmkuka.emulator._server, mmkuka._commands.proxy,
                   mmkuka._commands._common):  # fmt: skip
        assert module.is_loopback is is_loopback, module
