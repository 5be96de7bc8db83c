"""Where a command connects: one rule for every command, announced when off this machine.

No test here connects anywhere but 127.0.0.1: where a command would reach the bundled
XML's 192.168.174.1, its connection is replaced by a fake that refuses at once.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest

import mmkuka
from mmkuka._cli import main
from mmkuka._commands import send as send_cmd
from mmkuka._commands._common import announce, resolve_server
from mmkuka._config import bundled_config_path
from mmkuka._errors import ConfigError, ConnectError

BUNDLED = str(bundled_config_path())


@pytest.fixture(autouse=True)
def _elsewhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # --xml XML_Kuka_MSR looks in the working directory first: make that one empty, so
    # the bundled copy is what every test here finds (a checkout holds a copy too).
    monkeypatch.chdir(tmp_path)


def target(xml: str | None = None, host: str | None = None, port: int | None = None) -> Any:
    return resolve_server(argparse.Namespace(xml=xml, host=host, port=port))


def test_without_xml_or_host_it_is_this_machine_and_the_xml_port() -> None:
    t = target()
    assert (t.host, t.port, t.origin) == ("127.0.0.1", 4000, "from default")
    assert t.config.source == BUNDLED  # flags, timeouts and EOS of the bundled file


def test_with_xml_it_is_the_xml_address() -> None:
    t = target("XML_Kuka_MSR")
    assert (t.host, t.port, t.origin) == ("192.168.174.1", 4000, f"from {BUNDLED}")


def test_host_and_port_options_win() -> None:
    t = target("XML_Kuka_MSR", host="10.1.2.3")
    assert (t.host, t.port) == ("10.1.2.3", 4000)
    assert t.origin == f"host from --host, port from {BUNDLED}"
    t = target(host="10.1.2.3", port=4001)
    assert (t.host, t.port) == ("10.1.2.3", 4001)
    assert t.origin == "host from --host, port from --port"
    assert target(port=4001).port == 4001


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"port": 0}, "--port 0: must be a port number 1..65534"),
        ({"port": 65535}, "--port 65535: must be a port number 1..65534"),
        ({"host": ""}, "--host: must not be empty"),
        ({"xml": "No_Such_Cell"}, "No_Such_Cell.xml: XML_Name 'No_Such_Cell' not found"),
    ],
)
def test_bad_options_are_config_errors(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        target(**kwargs)
    assert str(info.value).startswith(message)


def test_announced_only_when_not_loopback(capsys: pytest.CaptureFixture[str]) -> None:
    announce("send", target())
    announce("send", target(host="localhost"))
    assert capsys.readouterr().err == ""
    announce("send", target("XML_Kuka_MSR"))
    assert capsys.readouterr().err == (
        f"mmkuka send: connecting to 192.168.174.1:4000 (from {BUNDLED})\n"
    )


class _RefusingTransport:
    """Stands in for the transport: records where it was pointed, refuses to connect."""

    made: list[tuple[str, int]] = []  # noqa: RUF012

    def __init__(self, host: str, port: int, **kwargs: Any) -> None:
        self.made.append((host, port))

    def link(self, deadline: float) -> Any:
        raise ConnectError("refused by the test (never connected)")

    def close(self) -> None:
        """Nothing was opened."""


def test_send_announces_the_xml_server_before_the_first_byte(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    _RefusingTransport.made = []
    monkeypatch.setattr(send_cmd, "Transport", _RefusingTransport)
    assert main(["send", "--xml", "XML_Kuka_MSR", "800,1,1"]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"mmkuka send: connecting to 192.168.174.1:4000 (from {BUNDLED})\n"
    assert _RefusingTransport.made == [("192.168.174.1", 4000)]
    assert "! connection failed: refused by the test" in captured.out


def test_calibrate_announces_the_xml_server(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    peers: list[str] = []

    def no_calibration(self: mmkuka.KrlSession, *args: Any, **kwargs: Any) -> int:
        peers.append(self.client.transport.peer)
        return -99

    monkeypatch.setattr(mmkuka.KrlSession, "MM_Calib", no_calibration)
    assert main(["calibrate", "--xml", "XML_Kuka_MSR", "--wait", "0"]) == 1
    captured = capsys.readouterr()
    assert captured.err == (
        f"mmkuka calibrate: connecting to 192.168.174.1:4000 (from {BUNDLED})\n"
    )
    assert captured.out.startswith("calibrating against 192.168.174.1:4000")
    assert peers == ["192.168.174.1:4000"]
    # Without --xml: this machine, nothing announced.
    assert main(["calibrate", "--wait", "0"]) == 1
    assert capsys.readouterr().err == ""
    assert peers[-1] == "127.0.0.1:4000"
