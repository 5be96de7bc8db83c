"""Issue 6 item 5: hostile arguments are refused before any connection is opened.

Every case runs against a live scripted server; after the refusal the server is stopped
(which also counts connections still queued in the kernel) and must have seen zero
connections and zero bytes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from hostile_values import HOSTILE_STRINGS, INT_CALLS, NOT_A_STRING, NOT_AN_INT, STRING_CALLS
from scripted_server import HOST, ScriptedServer, Serve, reply

import mmkuka._krl as krl
from mmkuka import Client, InvalidArgument, MM_Init_Socket
from mmkuka._config import EkiConfig
from mmkuka._krl import KrlSession

MakeServer = Callable[..., ScriptedServer]


@pytest.fixture
def session(
    make_server: MakeServer, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[KrlSession, ScriptedServer]]:
    monkeypatch.setattr(krl, "_default_session", None)
    server = make_server([Serve()])
    session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 2, host=HOST, port=server.port)
    yield session, server
    session.close()


def assert_nothing_arrived(server: ScriptedServer) -> None:
    server.stop()
    assert server.connection_count == 0
    assert server.received == b""


@pytest.mark.parametrize("value", HOSTILE_STRINGS, ids=ascii)
@pytest.mark.parametrize(("where", "call"), STRING_CALLS, ids=[c[0] for c in STRING_CALLS])
def test_hostile_strings_are_refused_before_connecting(
    where: str,
    call: Callable[[KrlSession, str], object],
    value: str,
    session: tuple[KrlSession, ScriptedServer],
) -> None:
    krl_session, server = session
    with pytest.raises(InvalidArgument) as excinfo:
        call(krl_session, value)
    assert excinfo.value.value == value
    assert excinfo.value.parameter.endswith(where.split()[1])
    assert krl_session.last_error is None
    assert_nothing_arrived(server)


@pytest.mark.parametrize(
    ("where", "value"),
    [("801 Piece_Name", ""), ("801 Piece_Name", "a" * 21), ("804 Piece_Sn", ""),
     ("805 Piece_Sn", "")],
)  # fmt: skip
def test_length_limits_are_refused_before_connecting(
    where: str, value: str, session: tuple[KrlSession, ScriptedServer]
) -> None:
    krl_session, server = session
    call = dict(STRING_CALLS)[where]
    with pytest.raises(InvalidArgument):
        call(krl_session, value)
    assert_nothing_arrived(server)


@pytest.mark.parametrize("value", NOT_A_STRING, ids=repr)
@pytest.mark.parametrize(("where", "call"), STRING_CALLS, ids=[c[0] for c in STRING_CALLS])
def test_non_strings_are_refused(
    where: str,
    call: Callable[[KrlSession, object], object],
    value: object,
    session: tuple[KrlSession, ScriptedServer],
) -> None:
    krl_session, server = session
    with pytest.raises(InvalidArgument, match="must be a str"):
        call(krl_session, value)
    assert_nothing_arrived(server)


@pytest.mark.parametrize("value", NOT_AN_INT, ids=repr)
@pytest.mark.parametrize(("where", "call"), INT_CALLS, ids=[c[0] for c in INT_CALLS])
def test_numbers_as_strings_bools_floats_are_refused(
    where: str,
    call: Callable[[KrlSession, object], object],
    value: object,
    session: tuple[KrlSession, ScriptedServer],
) -> None:
    krl_session, server = session
    with pytest.raises(InvalidArgument, match="must be an int") as excinfo:
        call(krl_session, value)
    assert excinfo.value.parameter.endswith(where.split()[1])
    assert_nothing_arrived(server)


@pytest.mark.parametrize("value", [0, -1, 100, 2**31, -(2**31) - 1, 10**100])
@pytest.mark.parametrize(("where", "call"), INT_CALLS, ids=[c[0] for c in INT_CALLS])
def test_out_of_range_integers_are_refused(
    where: str,
    call: Callable[[KrlSession, object], object],
    value: int,
    session: tuple[KrlSession, ScriptedServer],
) -> None:
    krl_session, server = session
    in_range = where.split()[1] in ("Qc_Mode", "Custom_int1", "Custom_int8") and abs(value) < 2**31
    in_range = in_range or (where == "800 Job" and 1 <= value < 2**31)
    in_range = in_range or (where == "802 Index_Num" and 1 <= value <= 999)
    if in_range:
        return  # a legal value for this parameter
    with pytest.raises(InvalidArgument):
        call(krl_session, value)
    assert_nothing_arrived(server)


class SneakyStr(str):
    """Checks as harmless text but prints as an injected second command."""

    def __str__(self) -> str:
        return "ABC\r\n803,1"

    def __format__(self, spec: str) -> str:
        return "ABC\r\n803,1"

    def __len__(self) -> int:
        return 3


class SneakyInt(int):
    """Claims to be in range whatever its value."""

    def __le__(self, other: object) -> bool:
        return True

    def __ge__(self, other: object) -> bool:
        return True

    def __lt__(self, other: object) -> bool:
        return False

    def __gt__(self, other: object) -> bool:
        return False

    def __int__(self) -> int:
        return 1

    def __str__(self) -> str:
        return "1,2"


def test_str_subclass_cannot_inject(
    make_server: MakeServer, config_for: Callable[..., EkiConfig]
) -> None:
    server = make_server(reply(b"804,8103\r\n"))
    with Client(config_for(server.port), timeout=2) as client:
        assert client.set_piece_info(1, SneakyStr("ABC")) is None
        with pytest.raises(InvalidArgument):  # its real length is 40, not 3
            client.set_piece_info(1, SneakyStr("A" * 40))
    server.stop()
    assert server.received == b"804,1,ABC\r\n"  # the checked text, nothing else


def test_int_subclass_cannot_dodge_the_range(
    make_server: MakeServer, config_for: Callable[..., EkiConfig]
) -> None:
    server = make_server(reply(b"802,8101\r\n"))
    with Client(config_for(server.port), timeout=2) as client:
        with pytest.raises(InvalidArgument):
            client.measure_feature(1, SneakyInt(5000))
        assert client.measure_feature(SneakyInt(7), SneakyInt(12)) is None
    server.stop()
    assert server.received == b"802,7,12\r\n"


def test_client_methods_refuse_before_connecting(
    make_server: MakeServer, config_for: Callable[..., EkiConfig]
) -> None:
    server = make_server([Serve()])
    with Client(config_for(server.port), timeout=2) as client:
        for call in (
            lambda: client.switch_project(1, "1"),  # type: ignore[arg-type]
            lambda: client.start_measure(1, "a\r\n"),
            lambda: client.start_measure(1, "a", customs=[1.0]),  # type: ignore[list-item]
            lambda: client.start_measure(1, "a", customs=[True]),
            lambda: client.measure_feature(1, 1.0),  # type: ignore[arg-type]
            lambda: client.end_measure(True),
            lambda: client.set_piece_info(1, "a,803"),
            lambda: client.view_piece_data(1, "\x00"),
            lambda: client.request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1, "X": "\r\n"}),
        ):
            with pytest.raises(ValueError):  # InvalidArgument or LocalProtocolError
                call()
    assert_nothing_arrived(server)
