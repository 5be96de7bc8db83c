"""Edge cases at the config/transport boundary found in review.

Each would otherwise escape the KRL layer as an exception instead of a status, or
fail without trying.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import pytest
from netutil import exchange_line
from scripted_server import ScriptedServer, reply

import mmkuka
from mmkuka._config import EkiConfig
from mmkuka._krl import KrlSession
from mmkuka._transport import Transport


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.mark.parametrize(
    "host", ["a" * 64, "a" * 254, "bad host", "bad\x00host", "ünïcode", "-lead", "trail-", "a..b"]
)
def test_bad_host_override_is_a_config_error(host: str) -> None:
    with pytest.raises(mmkuka.ConfigError, match="is not an IP address or host name"):
        mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 1, host=host)


@pytest.mark.parametrize("host", ["127.0.0.1", "::1", "localhost", "ipc-1.cell.local", "host."])
def test_good_host_override_is_accepted(host: str, config_for: Callable[..., EkiConfig]) -> None:
    assert config_for(4000).with_server(host).ip == host


def test_transport_turns_an_unencodable_host_into_communication_error() -> None:
    # Transport is usable without a config; the resolver's UnicodeError must not escape.
    transport = Transport("a" * 64 + ".example", 4000, connect_timeout=0.2)
    with pytest.raises(mmkuka.CommunicationError, match="bad host name"):
        exchange_line(transport, b"802,1,1\r\n", time.monotonic() + 0.5)


@pytest.mark.slow
def test_connect_timeout_zero_means_bounded_by_time_out_only(
    make_session: Callable[..., KrlSession],
) -> None:
    # TIMEOUT Connect="0": no separate connect limit. A refused server is retried until
    # Time_Out, and the routine still returns -99 in bounded time.
    session = make_session(_free_port(), time_out=0.3, connect_timeout_s=0.0)
    start = time.monotonic()
    assert session.MSR_Measure_Feature(1, 1) == -99
    elapsed = time.monotonic() - start
    assert 0.25 <= elapsed <= 0.8
    assert "refused" in str(session.last_error)


def test_connect_timeout_zero_still_connects(
    make_server: Callable[..., ScriptedServer], make_session: Callable[..., KrlSession]
) -> None:
    server = make_server(reply(b"802,8101\r\n"))
    session = make_session(server.port, time_out=1.0, connect_timeout_s=0.0)
    assert session.MSR_Measure_Feature(1, 1) == 8101
    assert server.received == b"802,1,1\r\n"


def test_customs_must_be_a_sequence(config_for: Callable[..., EkiConfig]) -> None:
    client = mmkuka.Client(config_for(_free_port()))
    with pytest.raises(mmkuka.InvalidArgument, match="customs"):
        client.start_measure(1, "part", customs=(i for i in range(3)))  # type: ignore[arg-type]
    with pytest.raises(mmkuka.InvalidArgument, match="customs"):
        client.start_measure(1, "part", customs=list(range(9)))
