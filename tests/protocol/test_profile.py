"""The wire profile (protocol.md §7): default table, TOML overrides, bad profile files."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from scripted_server import ReadLine, ScriptedServer, Send, reply

from mmkuka import Client
from mmkuka._config import EkiConfig
from mmkuka._errors import ConfigError
from mmkuka.protocol import (
    COMMANDS,
    DEFAULT_PROFILE,
    WireCodec,
    load_profile,
    profile_from_mapping,
)


def write(tmp_path: Path, text: str, name: str = "cell.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_default_profile_is_protocol_md_section_3() -> None:
    table = {
        r: (c.code, c.success, c.request, c.reply) for r, c in DEFAULT_PROFILE.commands.items()
    }
    customs = tuple(f"Custom_int{i}" for i in range(1, 9))
    pose = ("X", "Y", "Z", "A", "B", "C")
    joints = tuple(f"A{i}" for i in range(1, 7))
    assert table == {
        "MSR_SW_PROJ": (800, 8105, ("Robot_Id", "Job"), ()),
        "MSR_Start_Measure": (
            801, 8100, ("RobotID", "Piece_Name", "Piece_SN", "Qc_Mode", *customs),
            ("MSR_Continuous_Mode",),
        ),
        "MSR_Measure_Feature": (802, 8101, ("RobotID", "Index_Num"), ()),
        "MSR_End_Measure": (
            803, 8102, ("Robot_ID",),
            ("Judge", "Failed_Count1", "Failed_Count2", "Failed_Count3"),
        ),
        "MSR_Set_Piece_Info": (804, 8103, ("Robot_Id", "Piece_Sn"), ()),
        "MSR_View_Piece_Data": (805, 8104, ("Robot_Id", "Piece_Sn"), ()),
        # 14 fields: E1 is opt-in (listed in a profile's request to send it).
        "MM_Calib": (701, 7101, ("State", *pose, *joints), ("Done", *pose, *joints)),
    }  # fmt: skip
    assert DEFAULT_PROFILE.request_terminator == b"\r\n"
    assert DEFAULT_PROFILE.reply_terminator == b"\r\n"
    assert set(COMMANDS) == set(DEFAULT_PROFILE.commands)
    assert {c: p.routine for c, p in DEFAULT_PROFILE.by_code.items()}[801] == "MSR_Start_Measure"


def test_load_profile_none_and_object() -> None:
    assert load_profile(None) is DEFAULT_PROFILE
    assert load_profile(DEFAULT_PROFILE) is DEFAULT_PROFILE


def test_to_toml_round_trips(tmp_path: Path) -> None:
    text = DEFAULT_PROFILE.to_toml()
    loaded = load_profile(write(tmp_path, text))
    assert loaded == DEFAULT_PROFILE
    assert loaded.source == str(tmp_path / "cell.toml")


OVERRIDE = """
request_terminator = "\\r"
reply_terminator = "\\n"

[commands.MSR_SW_PROJ]
request = ["Job", "Robot_Id"]

[commands.MSR_Start_Measure]
request = ["RobotID", "Piece_Name", "Piece_SN", "Qc_Mode"]
reply = []

[commands.MSR_End_Measure]
reply = ["Failed_Count1", "Failed_Count2", "Failed_Count3", "Judge"]

[commands.MSR_View_Piece_Data]
code = 905
success = 9104
"""


def test_override_changes_the_codec(tmp_path: Path) -> None:
    profile = load_profile(write(tmp_path, OVERRIDE))
    codec = WireCodec(profile)
    assert codec.encode_request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 5}) == b"800,5,1\r"
    args = {"RobotID": 1, "Piece_Name": "zcl", "Piece_SN": "ABC", "Qc_Mode": 2}
    assert codec.encode_request("MSR_Start_Measure", args) == b"801,1,zcl,ABC,2\r"
    assert codec.decode_reply(b"801,8100", "MSR_Start_Measure").ok
    end = codec.decode_reply(b"803,8102,4,5,6,1", "MSR_End_Measure")
    assert dict(end.outputs) == {
        "Judge": 1, "Failed_Count1": 4, "Failed_Count2": 5, "Failed_Count3": 6,
    }  # fmt: skip
    assert codec.encode_request("MSR_View_Piece_Data", {"Robot_Id": 1, "Piece_Sn": "a"}) == (
        b"905,1,a\r"
    )
    assert codec.decode_reply(b"905,9104", "MSR_View_Piece_Data").ok
    assert not codec.decode_reply(b"905,8104", "MSR_View_Piece_Data").ok
    assert codec.encode_reply("MSR_SW_PROJ", 8105) == b"800,8105\n"
    # Untouched commands keep the default.
    assert profile["MSR_Measure_Feature"] == DEFAULT_PROFILE["MSR_Measure_Feature"]


def test_override_changes_the_bytes_on_the_wire(
    tmp_path: Path,
    make_server: Callable[..., ScriptedServer],
    config_for: Callable[..., EkiConfig],
) -> None:
    server = make_server(
        reply(b"800,8105\r\n"),
        reply(b"801,8100\r\n"),
        reply(b"803,8102,4,5,6,1\r\n"),
    )
    profile = write(tmp_path, OVERRIDE)
    with Client(config_for(server.port), timeout=2, profile=profile) as client:
        assert client.switch_project(1, 5) is None
        start = client.start_measure(1, "zcl", "ABC", 2, customs=[1, 2, 3])
        assert (start.continuous_mode, start.status) == (0, 8100)
        end = client.end_measure(7)
        assert (end.judge, end.failed_count, end.status) == (1, (4, 5, 6), 8102)
    server.stop()
    assert [bytes(log.received) for log in server.logs] == [
        b"800,5,1\r", b"801,1,zcl,ABC,2\r", b"803,7\r",
    ]  # fmt: skip


@pytest.mark.parametrize("text", ['request_terminator = "\\n"', 'request_terminator = "\\r\\n"'])
def test_request_terminator_alternatives_on_the_wire(
    text: str,
    tmp_path: Path,
    make_server: Callable[..., ScriptedServer],
    config_for: Callable[..., EkiConfig],
) -> None:
    server = make_server([ReadLine(), Send(b"802,8101\n")])
    with Client(config_for(server.port), timeout=2, profile=write(tmp_path, text)) as client:
        assert client.measure_feature(3, 999) is None
    server.stop()
    end = text.split('"')[1].replace("\\r", "\r").replace("\\n", "\n").encode()
    assert server.received == b"802,3,999" + end


BAD_PROFILES: list[tuple[str, str]] = [
    ("[commands.MSR_Nope]\ncode = 1", "unknown command"),
    ('[commands.MSR_SW_PROJ]\nrequest = ["Robot_Id", "Nope"]', "unknown field 'Nope'"),
    ('[commands.MSR_SW_PROJ]\nreply = ["Judge"]', "unknown field 'Judge'"),
    ('[commands.MSR_SW_PROJ]\nrequest = ["Job", "Job"]', "listed twice"),
    ("[commands.MSR_SW_PROJ]\nrequest = 3", "must be a list"),
    ('request_terminator = ""', "bad terminator"),
    ('request_terminator = "\\t"', "bad terminator"),
    ('request_terminator = ";"', "bad terminator"),
    ('reply_terminator = "\\r\\n\\r\\n\\r"', "bad terminator"),
    ("request_terminator = 13", "bad terminator"),
    ("[commands.MSR_SW_PROJ]\ncode = 801", "both use code 801"),
    ("[commands.MSR_SW_PROJ]\ncode = true", "must be an integer"),
    ("[commands.MSR_SW_PROJ]\ncode = -1", "must be an integer"),
    ('[commands.MSR_SW_PROJ]\ncode = "800"', "must be an integer"),
    ("[commands.MSR_SW_PROJ]\nsuccess = 100000", "must be an integer"),
    ("[commands.MSR_SW_PROJ]\nfields = []", "unknown key"),
    ("terminator = 1", "unknown key"),
    ("commands = 1", "must be a table"),
    ("[commands]\nMSR_SW_PROJ = 1", "must be a table"),
    ("request_terminator = ", "invalid TOML"),
]


@pytest.mark.parametrize(("text", "why"), BAD_PROFILES)
def test_bad_profile_files_are_config_errors(text: str, why: str, tmp_path: Path) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as excinfo:
        load_profile(path)
    message = str(excinfo.value)
    assert why in message
    assert str(path) in message  # names the file
    assert isinstance(excinfo.value, ValueError)


def test_bad_profile_file_errors_name_the_command(tmp_path: Path) -> None:
    path = write(tmp_path, '[commands.MSR_End_Measure]\nreply = ["Judge", "Nope"]')
    with pytest.raises(ConfigError, match=r"\[commands\.MSR_End_Measure\] reply"):
        load_profile(path)


def test_missing_and_undecodable_profile_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read wire profile"):
        load_profile(tmp_path / "missing.toml")
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b'request_terminator = "\xe9"')
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_profile(bad)


def test_profile_error_also_raised_by_client(
    tmp_path: Path, config_for: Callable[..., EkiConfig]
) -> None:
    path = write(tmp_path, "[commands.MSR_Nope]\n")
    with pytest.raises(ConfigError, match="unknown command"):
        Client(config_for(1), profile=path)


def test_profile_from_mapping_builds_on_a_base() -> None:
    first = profile_from_mapping({"request_terminator": "\n"})
    second = profile_from_mapping({"commands": {"MSR_SW_PROJ": {"code": 900}}}, base=first)
    assert second.request_terminator == b"\n"
    assert second["MSR_SW_PROJ"].code == 900
    assert 900 in second.by_code and 800 not in second.by_code


def test_oversize_profile_file_is_refused_unread(tmp_path: Path) -> None:
    from mmkuka.protocol.profile import MAX_PROFILE_BYTES

    path = tmp_path / "huge.toml"
    path.write_bytes(b"# " + b"x" * MAX_PROFILE_BYTES + b"\n")
    with pytest.raises(ConfigError, match=r"huge\.toml: wire profile is larger than"):
        load_profile(path)
