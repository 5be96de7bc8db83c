"""Tests for mmkuka._config: the bundled file, lookup, parsing rules and error messages."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import attrs
import pytest

from mmkuka._config import (
    DEFAULT_CONFIG_NAME,
    MAX_CONFIG_BYTES,
    EkiConfig,
    ReceiveElement,
    bundled_config_path,
    find_config,
    load_config,
    parse_config,
)
from mmkuka._errors import ConfigError
from mmkuka.protocol._framing import parse_eos

REPO_FILE = Path(__file__).resolve().parents[2] / "XML_Kuka_MSR.xml"

TEMPLATE = """\
<ETHERNETKRL>
  <CONFIGURATION>
    <EXTERNAL>
      <IP>{ip}</IP>
      <PORT>{port}</PORT>
    </EXTERNAL>
    <INTERNAL>
      <ALIVE Set_Flag="20"/>
      <BUFFERING Mode="FIFO" Limit="256"/>
      <BUFFSIZE Limit="65534"/>
      <TIMEOUT Connect="2000" Receive="5000"/>
      <MESSAGES Display="disabled" Logging="error"/>
    </INTERNAL>
  </CONFIGURATION>
  <RECEIVE>
    <RAW>
      <ELEMENT Tag="Buffer" Type="STREAM" Set_Flag="30" EOS="13,10|13|10"/>
    </RAW>
  </RECEIVE>
  <SEND/>
</ETHERNETKRL>
"""

MINIMAL = b"""\
<ETHERNETKRL>
  <CONFIGURATION>
    <EXTERNAL><IP>10.0.0.5</IP><PORT>5000</PORT></EXTERNAL>
  </CONFIGURATION>
  <RECEIVE><RAW><ELEMENT Tag="Buffer" Type="STREAM" EOS="10"/></RAW></RECEIVE>
</ETHERNETKRL>
"""


def make_xml(ip: str = "192.168.174.1", port: str = "4000") -> bytes:
    return TEMPLATE.format(ip=ip, port=port).encode()


def valid_bytes() -> bytes:
    return make_xml()


def write(directory: Path, filename: str, data: bytes) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / filename
    path.write_bytes(data)
    return path


def error_of(data: bytes, source: str = "tests/Cell_A.xml") -> str:
    with pytest.raises(ConfigError) as excinfo:
        parse_config(data, source=source)
    return str(excinfo.value)


# ------------------------------------------------------------------ the bundled file


def check_bundled(cfg: EkiConfig) -> None:
    assert cfg.name == "XML_Kuka_MSR"
    assert cfg.ip == "192.168.174.1"
    assert cfg.port == 4000
    assert cfg.alive_flag == 20
    assert cfg.buffsize_limit == 65534
    assert cfg.connect_timeout_s == 2.0
    assert cfg.receive_timeout_s == 5.0
    assert cfg.receive == ReceiveElement(
        tag="Buffer", type="STREAM", set_flag=30, eos=(b"\r\n", b"\r", b"\n")
    )
    assert cfg.eos == (b"\r\n", b"\r", b"\n")
    assert cfg.recv_flag == 30


def test_bundled_file_parses_exactly() -> None:
    cfg = load_config(bundled_config_path())
    check_bundled(cfg)
    assert cfg.source == str(bundled_config_path())


def test_bundled_path_is_the_single_source_file() -> None:
    path = bundled_config_path()
    assert path.name == "XML_Kuka_MSR.xml"
    assert path.is_file()
    # In a checkout it is the top-level file; in a wheel, the copy made from it.
    assert path.read_bytes() == REPO_FILE.read_bytes()
    assert not (REPO_FILE.parent / "mmkuka" / "data").exists()


def test_bundled_name_found_when_nothing_else_exists(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert find_config(DEFAULT_CONFIG_NAME) == bundled_config_path()
    check_bundled(load_config(DEFAULT_CONFIG_NAME, config_dir=tmp_path / "empty"))


def test_bundled_bytes_parse_with_default_source() -> None:
    cfg = parse_config(REPO_FILE.read_bytes())
    assert cfg.source == "<bytes>"
    assert cfg.port == 4000


def test_bytes_like_accepted_and_str_refused() -> None:
    data = valid_bytes()
    assert parse_config(bytearray(data)).port == 4000  # type: ignore[arg-type]
    assert parse_config(memoryview(data)).port == 4000  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        parse_config(data.decode())  # type: ignore[arg-type]


# ------------------------------------------------------------------ lookup


def test_lookup_order_config_dir_then_cwd_then_bundled(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cwd = tmp_path / "cwd"
    cfg_dir = tmp_path / "cfg"
    write(cwd, "XML_Kuka_MSR.xml", make_xml(port="1111"))
    write(cfg_dir, "XML_Kuka_MSR.xml", make_xml(port="2222"))
    monkeypatch.chdir(cwd)

    assert load_config("XML_Kuka_MSR", config_dir=cfg_dir).port == 2222
    assert load_config("XML_Kuka_MSR").port == 1111
    assert load_config("XML_Kuka_MSR", config_dir=tmp_path / "missing").port == 1111

    (cwd / "XML_Kuka_MSR.xml").unlink()
    assert load_config("XML_Kuka_MSR").port == 4000  # bundled
    assert load_config("XML_Kuka_MSR", config_dir=cfg_dir).port == 2222


def test_config_dir_accepts_str(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    write(tmp_path / "c", "Cell.xml", make_xml(port="3333"))
    cfg = load_config("Cell", config_dir=str(tmp_path / "c"))
    assert cfg.port == 3333
    assert cfg.name == "Cell"
    assert cfg.source == str(tmp_path / "c" / "Cell.xml")


def test_other_names_never_fall_back_to_bundled(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    cfg_dir = tmp_path / "cfg"
    cfg_dir.mkdir()
    with pytest.raises(ConfigError) as excinfo:
        find_config("Other_Cell", config_dir=cfg_dir)
    message = str(excinfo.value)
    assert "Other_Cell.xml" in message
    assert str(cfg_dir) in message
    assert str(tmp_path) in message
    assert "config_dir" in message
    assert "current directory" in message
    assert "bundled" not in message


def test_not_found_lists_bundled_place_for_bundled_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(
        "mmkuka._config.bundled_config_path", lambda: tmp_path / "gone" / "XML_Kuka_MSR.xml"
    )
    with pytest.raises(ConfigError) as excinfo:
        find_config(DEFAULT_CONFIG_NAME)
    message = str(excinfo.value)
    assert "bundled" in message
    assert str(tmp_path / "gone") in message


def test_name_is_case_sensitive(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    write(tmp_path, "my_cell.xml", make_xml(port="1234"))
    with pytest.raises(ConfigError) as excinfo:
        load_config("My_Cell")
    message = str(excinfo.value)
    assert "My_Cell.xml" in message
    assert "case-sensitive" in message
    assert load_config("my_cell").port == 1234


def test_bundled_name_case_mismatch_skips_lowercase_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Even on a case-insensitive filesystem, xml_kuka_msr.xml is not XML_Kuka_MSR.xml.
    monkeypatch.chdir(tmp_path)
    write(tmp_path, "xml_kuka_msr.xml", make_xml(port="1234"))
    assert load_config("XML_Kuka_MSR", config_dir=tmp_path).port == 4000
    with pytest.raises(ConfigError):
        find_config("xml_KUKA_msr")


def test_directory_named_like_the_file_is_skipped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "Cell.xml").mkdir()
    with pytest.raises(ConfigError, match="not a regular file"):
        find_config("Cell")


@pytest.mark.parametrize("form", ["relative_xml", "separator", "absolute", "pathlike"])
def test_path_form_used_directly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, form: str
) -> None:
    monkeypatch.chdir(tmp_path)
    sub = tmp_path / "sub"
    write(sub, "cell.xml", make_xml(port="4321"))
    write(sub, "noext", make_xml(port="4322"))
    arg: str | os.PathLike[str]
    expected = 4321
    if form == "relative_xml":
        monkeypatch.chdir(sub)
        arg = "cell.xml"
    elif form == "separator":
        arg = "sub/noext"
        expected = 4322
    elif form == "absolute":
        arg = str(sub / "cell.xml")
    else:
        arg = sub / "cell.xml"
    cfg = load_config(arg, config_dir=tmp_path / "ignored")
    assert cfg.port == expected


def test_a_name_with_its_extension_is_looked_up_like_the_bare_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    write(tmp_path, "CELL.XML", make_xml(port="999"))
    assert find_config("CELL.XML") == tmp_path / "CELL.XML"
    # The robot's name for the bundled file, with or without .xml, finds the bundled copy.
    assert find_config("XML_Kuka_MSR.xml") == bundled_config_path()
    assert find_config("XML_Kuka_MSR") == bundled_config_path()
    cfg_dir = write(tmp_path / "cfg", "Cell.xml", make_xml(port="1234")).parent
    assert load_config("Cell.xml", config_dir=cfg_dir).port == 1234


def test_every_not_found_message_lists_each_file_tried(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    gone = tmp_path / "gone"
    monkeypatch.setattr("mmkuka._config.bundled_config_path", lambda: gone / "XML_Kuka_MSR.xml")
    cfg_dir = tmp_path / "cfg"
    cfg_dir.mkdir()
    for name in ("XML_Kuka_MSR", "XML_Kuka_MSR.xml"):
        with pytest.raises(ConfigError) as excinfo:
            find_config(name, config_dir=cfg_dir)
        assert str(excinfo.value) == (
            "XML_Kuka_MSR.xml: XML_Name 'XML_Kuka_MSR' not found; searched: "
            f"{cfg_dir / 'XML_Kuka_MSR.xml'} (config_dir); "
            f"{tmp_path / 'XML_Kuka_MSR.xml'} (current directory); "
            f"{gone / 'XML_Kuka_MSR.xml'} (bundled with mmkuka): "
            "No such file or directory"
        )
    with pytest.raises(ConfigError) as excinfo:
        find_config("Other.xml")
    assert str(excinfo.value) == (
        f"Other.xml: XML_Name 'Other' not found; searched: {tmp_path / 'Other.xml'} "
        "(current directory)"
    )
    with pytest.raises(ConfigError) as excinfo:
        find_config("sub/Other.xml")
    assert str(excinfo.value) == (
        "Other.xml: sub/Other.xml does not exist (a path is used as given)"
    )


def test_path_form_missing_names_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "nope" / "Missing.xml"
    with pytest.raises(ConfigError) as excinfo:
        load_config(missing)
    assert "Missing.xml" in str(excinfo.value)
    assert "does not exist" in str(excinfo.value)


def test_pathlike_without_suffix_is_a_bare_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    write(tmp_path, "Cell.xml", make_xml(port="777"))
    assert load_config(Path("Cell")).port == 777


@pytest.mark.parametrize("bad", ["", "   ", "a\0b"])
def test_unusable_names(bad: str) -> None:
    with pytest.raises(ConfigError):
        find_config(bad)


def test_find_config_refuses_bytes() -> None:
    with pytest.raises(TypeError):
        find_config(b"XML_Kuka_MSR")  # type: ignore[arg-type]


def test_load_config_names_file_in_parse_errors(tmp_path: Path) -> None:
    path = write(tmp_path, "Broken_Cell.xml", make_xml(port="0"))
    with pytest.raises(ConfigError) as excinfo:
        load_config(path)
    assert str(excinfo.value) == "Broken_Cell.xml: <PORT>: '0' is out of range 1..65534"


# ------------------------------------------------------------------ parsing rules


def test_mixed_case_tags_and_attributes() -> None:
    data = b"""\
<EthernetKRL>
  <Configuration>
    <External><Ip>10.1.2.3</Ip><Port>6000</Port><Type>server</Type></External>
    <Internal>
      <Alive SET_FLAG="7"/>
      <Buffering mode="lifo" LIMIT="32"/>
      <BuffSize limit="1024"/>
      <Timeout connect="1500" RECEIVE="250"/>
      <Messages DISPLAY="error" logging="warning"/>
      <Protocol>tcp</Protocol>
    </Internal>
  </Configuration>
  <Receive>
    <Raw>
      <Element TAG="Reply" type="stream" set_flag="40" eos="59" size="100"/>
    </Raw>
  </Receive>
  <Send><Xml><Element Tag="Out"/></Xml></Send>
</EthernetKRL>
"""
    cfg = parse_config(data)
    assert cfg.ip == "10.1.2.3"
    assert cfg.port == 6000
    assert cfg.alive_flag == 7
    assert cfg.buffsize_limit == 1024
    assert cfg.connect_timeout_s == 1.5
    assert cfg.receive_timeout_s == 0.25
    assert cfg.receive == ReceiveElement(
        tag="Reply", type="STREAM", set_flag=40, eos=(b";",)
    )


def test_defaults_when_optional_elements_absent() -> None:
    cfg = parse_config(MINIMAL)
    assert cfg.ip == "10.0.0.5"
    assert cfg.port == 5000
    assert cfg.alive_flag is None
    assert cfg.buffsize_limit == 16384
    assert cfg.connect_timeout_s == 2.0
    assert cfg.receive_timeout_s == 5.0
    assert cfg.recv_flag is None
    assert cfg.eos == (b"\n",)


def test_defaults_for_absent_attributes() -> None:
    data = MINIMAL.replace(
        b"</CONFIGURATION>",
        b"<INTERNAL><ALIVE/><BUFFERING/><BUFFSIZE/><TIMEOUT Receive='100'/><MESSAGES/>"
        b"</INTERNAL></CONFIGURATION>",
    )
    cfg = parse_config(data)
    assert cfg.alive_flag is None
    assert cfg.buffsize_limit == 16384
    assert cfg.connect_timeout_s == 2.0
    assert cfg.receive_timeout_s == 0.1


def test_whitespace_around_values_is_accepted() -> None:
    cfg = parse_config(make_xml(ip="\n   192.168.0.9  ", port=" 4001\n"))
    assert cfg.ip == "192.168.0.9"
    assert cfg.port == 4001


def test_ipv6_address_accepted() -> None:
    assert parse_config(make_xml(ip="::1")).ip == "::1"


def test_timeout_bounds_inclusive() -> None:
    data = valid_bytes().replace(b'Connect="2000" Receive="5000"', b'Connect="0" Receive="3600000"')
    cfg = parse_config(data)
    assert cfg.connect_timeout_s == 0.0
    assert cfg.receive_timeout_s == 3600.0


@pytest.mark.parametrize("port", ["1", "65534", "04000"])
def test_port_edges_accepted(port: str) -> None:
    assert parse_config(make_xml(port=port)).port == int(port)


def test_eos_order_and_spaces() -> None:
    data = valid_bytes().replace(b'EOS="13,10|13|10"', b'EOS="10 | 13, 10 |0,255"')
    assert parse_config(data).eos == (b"\n", b"\r\n", b"\x00\xff")


def test_eos_32_codes_accepted() -> None:
    codes = ",".join(["65"] * 32)
    data = valid_bytes().replace(b'EOS="13,10|13|10"', f'EOS="{codes}"'.encode())
    assert parse_config(data).eos == (b"A" * 32,)


@pytest.mark.parametrize("eos", ["١٣,١٠", "13,0256", "13\u00a0", "", "10|" * 40 + "10"])
def test_eos_is_parsed_by_framing_parse_eos(eos: str) -> None:
    # One set of EOS rules: the file's error is parse_eos's, named by file and element.
    with pytest.raises(ValueError) as info:
        parse_eos(eos)
    data = valid_bytes().replace(b'EOS="13,10|13|10"', f'EOS="{eos}"'.encode())
    message = error_of(data, source="XML_Kuka_MSR.xml")
    assert message == f"XML_Kuka_MSR.xml: <ELEMENT EOS>: {str(info.value).removeprefix('EOS ')}"


def test_unknown_elements_and_attributes_ignored_and_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    data = (
        valid_bytes()
        .replace(b"<INTERNAL>", b"<INTERNAL><ENVIRONMENT>Program</ENVIRONMENT><FOO/>")
        .replace(b'<ALIVE Set_Flag="20"/>', b'<ALIVE Set_Flag="20" Ping="1000"/>')
        .replace(b"<SEND/>", b"<EXTRA><IP>not checked</IP></EXTRA><SEND><RAW/></SEND>")
    )
    with caplog.at_level(logging.DEBUG, logger="mmkuka.config"):
        cfg = parse_config(data)
    assert cfg.alive_flag == 20
    logged = " ".join(r.getMessage() for r in caplog.records if r.name == "mmkuka.config")
    assert "ENVIRONMENT" in logged
    assert "FOO" in logged
    assert "EXTRA" in logged
    assert "Ping" in logged


def test_name_and_source_from_source_argument() -> None:
    cfg = parse_config(valid_bytes(), source="/some/dir/Cell_7.xml")
    assert cfg.name == "Cell_7"
    assert cfg.source == "/some/dir/Cell_7.xml"


# ------------------------------------------------------------------ bad values

V = valid_bytes()


def sub(old: bytes, new: bytes) -> bytes:
    assert old in V
    return V.replace(old, new, 1)


BAD_CASES: list[tuple[str, bytes, str, str]] = [
    ("missing IP", sub(b"<IP>192.168.174.1</IP>", b""), "<IP>", "missing"),
    ("missing PORT", sub(b"<PORT>4000</PORT>", b""), "<PORT>", "missing"),
    ("empty IP", make_xml(ip=""), "<IP>", "empty"),
    ("host name as IP", make_xml(ip="robot.local"), "<IP>", "not an IP address"),
    ("bad IPv4", make_xml(ip="192.168.174.300"), "<IP>", "not an IP address"),
    ("IP with child", make_xml(ip="1.2.3.4<X/>"), "<IP>", "only text"),
    ("port 0", make_xml(port="0"), "<PORT>", "'0' is out of range 1..65534"),
    ("port 65535", make_xml(port="65535"), "<PORT>", "'65535' is out of range 1..65534"),
    ("port 70000", make_xml(port="70000"), "<PORT>", "'70000' is out of range 1..65534"),
    ("port -1", make_xml(port="-1"), "<PORT>", "out of range"),
    ("port abc", make_xml(port="abc"), "<PORT>", "'abc' is not a plain decimal integer"),
    ("port empty", make_xml(port=""), "<PORT>", "not a plain decimal integer"),
    ("port 12a", make_xml(port="12a"), "<PORT>", "not a plain decimal integer"),
    ("port 1e3", make_xml(port="1e3"), "<PORT>", "not a plain decimal integer"),
    ("port +4000", make_xml(port="+4000"), "<PORT>", "not a plain decimal integer"),
    ("port 4_000", make_xml(port="4_000"), "<PORT>", "not a plain decimal integer"),
    ("port float", make_xml(port="4000.0"), "<PORT>", "not a plain decimal integer"),
    ("port hex", make_xml(port="0xFA0"), "<PORT>", "not a plain decimal integer"),
    ("port arabic digits", make_xml(port="\u0664\u0660\u0660\u0660"), "<PORT>", "not a plain"),
    (
        "alive flag text",
        sub(b'Set_Flag="20"', b'Set_Flag="twenty"'),
        "<ALIVE Set_Flag>",
        "not a plain decimal integer",
    ),
    ("alive flag 0", sub(b'Set_Flag="20"', b'Set_Flag="0"'), "<ALIVE Set_Flag>", "1..4096"),
    ("alive flag 4097", sub(b'Set_Flag="20"', b'Set_Flag="4097"'), "<ALIVE Set_Flag>", "1..4096"),
    (
        "recv flag text",
        sub(b'Set_Flag="30"', b'Set_Flag="3O"'),
        "<ELEMENT Set_Flag>",
        "not a plain decimal integer",
    ),
    ("recv flag 5000", sub(b'Set_Flag="30"', b'Set_Flag="5000"'), "<ELEMENT Set_Flag>", "1..4096"),
    ("buffering mode", sub(b'Mode="FIFO"', b'Mode="RING"'), "<BUFFERING Mode>", "FIFO or LIFO"),
    ("buffering 0", sub(b'Limit="256"', b'Limit="0"'), "<BUFFERING Limit>", "1..512"),
    ("buffering 513", sub(b'Limit="256"', b'Limit="513"'), "<BUFFERING Limit>", "1..512"),
    ("buffsize 0", sub(b'Limit="65534"', b'Limit="0"'), "<BUFFSIZE Limit>", "1..65534"),
    ("buffsize big", sub(b'Limit="65534"', b'Limit="65535"'), "<BUFFSIZE Limit>", "1..65534"),
    ("buffsize text", sub(b'Limit="65534"', b'Limit="lots"'), "<BUFFSIZE Limit>", "not a plain"),
    (
        "connect timeout big",
        sub(b'Connect="2000"', b'Connect="3600001"'),
        "<TIMEOUT Connect>",
        "0..3600000",
    ),
    ("receive timeout neg", sub(b'Receive="5000"', b'Receive="-5"'), "<TIMEOUT Receive>", "range"),
    (
        "receive timeout 1.5",
        sub(b'Receive="5000"', b'Receive="1.5"'),
        "<TIMEOUT Receive>",
        "not a plain decimal integer",
    ),
    ("eos empty", sub(b'EOS="13,10|13|10"', b'EOS=""'), "<ELEMENT EOS>", "empty"),
    ("eos empty alt", sub(b'EOS="13,10|13|10"', b'EOS="13,10|"'), "<ELEMENT EOS>", "alternative 2"),
    ("eos empty code", sub(b'EOS="13,10|13|10"', b'EOS="13,,10"'), "<ELEMENT EOS>", "''"),
    ("eos 256", sub(b'EOS="13,10|13|10"', b'EOS="13,256"'), "<ELEMENT EOS>", "'256'"),
    ("eos letters", sub(b'EOS="13,10|13|10"', b'EOS="CR,LF"'), "<ELEMENT EOS>", "'CR'"),
    ("eos hex", sub(b'EOS="13,10|13|10"', b'EOS="0x0d"'), "<ELEMENT EOS>", "0..255"),
    ("eos negative", sub(b'EOS="13,10|13|10"', b'EOS="-1"'), "<ELEMENT EOS>", "0..255"),
    (
        "eos 33 codes",
        sub(b'EOS="13,10|13|10"', ("EOS=" + '"' + ",".join(["1"] * 33) + '"').encode()),
        "<ELEMENT EOS>",
        "at most 32",
    ),
    ("eos missing", sub(b' EOS="13,10|13|10"', b""), "<ELEMENT EOS>", "missing"),
    ("tag missing", sub(b'Tag="Buffer" ', b""), "<ELEMENT Tag>", "missing"),
    ("tag empty", sub(b'Tag="Buffer"', b'Tag=" "'), "<ELEMENT Tag>", "empty"),
    ("type missing", sub(b'Type="STREAM" ', b""), "<ELEMENT Type>", "missing"),
    ("type BYTE", sub(b'Type="STREAM"', b'Type="BYTE"'), "<ELEMENT Type>", "STREAM"),
    ("size 0", sub(b'Type="STREAM"', b'Type="STREAM" Size="0"'), "<ELEMENT Size>", "range"),
    (
        "attribute given twice",
        sub(b'Set_Flag="30"', b'Set_Flag="30" SET_FLAG="31"'),
        "<ELEMENT Set_Flag>",
        "more than once",
    ),
    (
        "two elements",
        sub(b"</RAW>", b'<ELEMENT Tag="B" Type="STREAM" EOS="10"/></RAW>'),
        "<ELEMENT>",
        "exactly one",
    ),
    ("no element", sub(b"<RAW>", b"<RAW><!--").replace(b"</RAW>", b"--></RAW>"), "<ELEMENT>", "0"),
    ("no RAW", sub(b"<RAW>", b"<RAW_>").replace(b"</RAW>", b"</RAW_>"), "<RAW>", "missing"),
    (
        "XML receive",
        sub(b"<RAW>", b"<XML>").replace(b"</RAW>", b"</XML>"),
        "<XML>",
        "cannot use XML-type receive elements",
    ),
    (
        "no RECEIVE",
        sub(b"<RECEIVE>", b"<R>").replace(b"</RECEIVE>", b"</R>"),
        "<RECEIVE>",
        "missing",
    ),
    (
        "no EXTERNAL",
        sub(b"<EXTERNAL>", b"<E>").replace(b"</EXTERNAL>", b"</E>"),
        "<EXTERNAL>",
        "missing",
    ),
    (
        "no CONFIGURATION",
        sub(b"<CONFIGURATION>", b"<C>").replace(b"</CONFIGURATION>", b"</C>"),
        "<CONFIGURATION>",
        "missing",
    ),
    (
        "wrong root",
        sub(b"<ETHERNETKRL>", b"<EKI>").replace(b"</ETHERNETKRL>", b"</EKI>"),
        "<EKI>",
        "root",
    ),
    ("TYPE client", sub(b"</PORT>", b"</PORT><TYPE>Client</TYPE>"), "<TYPE>", "client"),
    (
        "PROTOCOL udp",
        sub(b"<INTERNAL>", b"<INTERNAL><PROTOCOL>UDP</PROTOCOL>"),
        "<PROTOCOL>",
        "TCP",
    ),
    ("duplicate PORT", sub(b"</PORT>", b"</PORT><PORT>4001</PORT>"), "<PORT>", "more than once"),
    ("duplicate TIMEOUT", sub(b"<TIMEOUT", b"<TIMEOUT/><timeout"), "<TIMEOUT>", "more than once"),
]


@pytest.mark.parametrize(
    ("data", "element", "problem"),
    [pytest.param(d, e, p, id=name) for name, d, e, p in BAD_CASES],
)
def test_bad_values_name_file_element_and_problem(data: bytes, element: str, problem: str) -> None:
    message = error_of(data)
    assert message.startswith("Cell_A.xml: ")
    assert element in message
    assert problem.lower() in message.lower()


def test_exact_message_format() -> None:
    message = error_of(make_xml(port="70000"), source="XML_Kuka_MSR.xml")
    assert message == "XML_Kuka_MSR.xml: <PORT>: '70000' is out of range 1..65534"


def test_malformed_xml_names_file_and_problem() -> None:
    message = error_of(V[: V.index(b"</RECEIVE>")])
    assert message.startswith("Cell_A.xml: malformed XML: ")
    assert "<string>" not in message


@pytest.mark.parametrize("data", [b"", b"   ", b"not xml", b"<ETHERNETKRL>", b"<a></b>"])
def test_malformed_variants(data: bytes) -> None:
    assert "malformed XML" in error_of(data)


def test_lxml_error_is_chained() -> None:
    with pytest.raises(ConfigError) as excinfo:
        parse_config(b"<ETHERNETKRL>")
    assert excinfo.value.__cause__ is not None


def test_long_values_are_cut_short_in_messages() -> None:
    message = error_of(make_xml(port="x" * 5000))
    assert len(message) < 200


# ------------------------------------------------------------------ objects


def test_objects_are_frozen() -> None:
    cfg = parse_config(V)
    with pytest.raises(attrs.exceptions.FrozenInstanceError):
        cfg.port = 1  # type: ignore[misc]
    with pytest.raises(attrs.exceptions.FrozenInstanceError):
        cfg.receive.eos = ()  # type: ignore[misc]
    assert hash(cfg) == hash(parse_config(V))
    assert cfg == parse_config(V)


def test_with_server() -> None:
    cfg = parse_config(V)
    local = cfg.with_server("localhost", 40123)
    assert (local.ip, local.port) == ("localhost", 40123)
    assert (cfg.ip, cfg.port) == ("192.168.174.1", 4000)
    assert attrs.evolve(local, ip=cfg.ip, port=cfg.port) == cfg
    assert cfg.with_server(port=1).ip == "192.168.174.1"
    assert cfg.with_server(host="127.0.0.1").port == 4000
    assert cfg.with_server() == cfg
    assert cfg.with_server(port=65534).port == 65534


@pytest.mark.parametrize(
    ("host", "port", "exc"),
    [
        (None, 0, ConfigError),
        (None, 65535, ConfigError),
        (None, -1, ConfigError),
        ("", None, ConfigError),
        ("   ", None, ConfigError),
        ("local host", None, ConfigError),
        (None, "4000", TypeError),
        (None, True, TypeError),
        (None, 4000.0, TypeError),
        (123, None, TypeError),
    ],
)
def test_with_server_validates(host: object, port: object, exc: type[Exception]) -> None:
    cfg = parse_config(V)
    with pytest.raises(exc):
        cfg.with_server(host, port)  # type: ignore[arg-type]


def test_hand_built_objects_are_validated() -> None:
    good = parse_config(V)
    with pytest.raises(ConfigError, match="port"):
        attrs.evolve(good, port=70000)
    with pytest.raises(ConfigError, match="alive_flag"):
        attrs.evolve(good, alive_flag=0)
    with pytest.raises(ConfigError, match="buffsize_limit"):
        attrs.evolve(good, buffsize_limit=65535)
    with pytest.raises(ConfigError, match="connect_timeout_s"):
        attrs.evolve(good, connect_timeout_s=-0.1)
    with pytest.raises(ConfigError, match="receive_timeout_s"):
        attrs.evolve(good, receive_timeout_s=float("nan"))
    with pytest.raises(ConfigError, match="STREAM"):
        attrs.evolve(good, receive=attrs.evolve(good.receive, type="BYTE"))
    with pytest.raises(ConfigError, match="EOS"):
        attrs.evolve(good, receive=attrs.evolve(good.receive, eos=()))
    with pytest.raises(ConfigError, match="eos: EOS end string"):
        ReceiveElement(tag="B", type="STREAM", set_flag=None, eos=(b"",))
    with pytest.raises(ConfigError, match=r"must be 1\.\.32 bytes"):
        ReceiveElement(tag="B", type="STREAM", set_flag=None, eos=(b"x" * 33,))
    with pytest.raises(TypeError):
        ReceiveElement(tag="B", type="STREAM", set_flag=None, eos=[b"\n"])  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="type"):
        ReceiveElement(tag="B", type="stream", set_flag=None, eos=(b"\n",))
    with pytest.raises(ConfigError, match="set_flag"):
        ReceiveElement(tag="B", type="STREAM", set_flag=4097, eos=(b"\n",))


def test_hand_built_config_equals_parsed() -> None:
    built = EkiConfig(
        source="<bytes>",
        name="<bytes>",
        ip="192.168.174.1",
        port=4000,
        connect_timeout_s=2.0,
        receive_timeout_s=5.0,
        alive_flag=20,
        buffsize_limit=65534,
        receive=ReceiveElement(
            tag="Buffer", type="STREAM", set_flag=30, eos=(b"\r\n", b"\r", b"\n")
        ),
    )
    assert built == parse_config(V)


def test_max_config_bytes_constant() -> None:
    assert MAX_CONFIG_BYTES == 1 << 20
    assert DEFAULT_CONFIG_NAME == "XML_Kuka_MSR"
