"""Hostile EthernetKRL XML files: XXE, entity bombs, DTDs, oversize and odd encodings.

No test touches the network: URLs point at 127.0.0.1, at a port nothing listens on or
at a listener of our own that must never see a connection.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from lxml import etree

import mmkuka._config as config_module
from mmkuka._config import MAX_CONFIG_BYTES, load_config, parse_config
from mmkuka._errors import ConfigError

REPO_FILE = Path(__file__).resolve().parents[2] / "XML_Kuka_MSR.xml"
# The vendor's file plus an empty <SEND/> (valid EthernetKRL): the hostile variants
# below are made by replacing that element.
VALID = REPO_FILE.read_bytes().replace(b"</ETHERNETKRL>", b"  <SEND/>\n</ETHERNETKRL>")
assert VALID.count(b"<SEND/>") == 1
SECRET = "TOP-SECRET-7c1f2e9a-do-not-leak"


@pytest.fixture
def secret_file(tmp_path: Path) -> Path:
    path = tmp_path / "secret.txt"
    path.write_text(SECRET)
    return path


def with_port_text(text: str, prolog: str = "") -> bytes:
    """The valid file with <PORT>'s content replaced, optionally after a prolog."""
    body = VALID.decode().replace("<PORT>4000</PORT>", f"<PORT>{text}</PORT>", 1)
    return (prolog + body).encode()


def messages_of(exc: BaseException) -> str:
    """Every message and repr along the exception chain."""
    parts: list[str] = []
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen and len(seen) < 20:
        seen.add(id(current))
        parts += [str(current), repr(current), repr(current.args)]
        current = current.__cause__ or current.__context__
    return "\n".join(parts)


def refused(data: bytes, caplog: pytest.LogCaptureFixture | None = None) -> str:
    with pytest.raises(ConfigError) as excinfo:
        parse_config(data, source="Hostile.xml")
    text = messages_of(excinfo.value)
    assert SECRET not in text
    if caplog is not None:
        assert SECRET not in caplog.text
    return str(excinfo.value)


@pytest.fixture
def listener() -> Iterator[socket.socket]:
    """A loopback listener on port 0 that nothing should ever connect to."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    server.setblocking(False)
    try:
        yield server
    finally:
        server.close()


def assert_no_connection(server: socket.socket) -> None:
    with pytest.raises(BlockingIOError):
        conn, _ = server.accept()
        conn.close()


def parse_in_thread(data: bytes) -> BaseException | None:
    """Parse with a bound: a parser fetching a URL must not hang the test run."""
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            parse_config(data, source="Hostile.xml")
            outcome.append(None)
        except BaseException as exc:  # handed back to the test thread
            outcome.append(exc)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout=10)
    assert not worker.is_alive(), "parse_config did not return"
    return outcome[0]


# ------------------------------------------------------------------ XXE


def test_external_entity_to_secret_file_refused(
    secret_file: Path, caplog: pytest.LogCaptureFixture
) -> None:
    prolog = f'<!DOCTYPE ETHERNETKRL [<!ENTITY xxe SYSTEM "{secret_file.as_uri()}">]>\n'
    with caplog.at_level(logging.DEBUG):
        message = refused(with_port_text("&xxe;", prolog), caplog)
    assert message.startswith("Hostile.xml: ")
    assert "DOCTYPE" in message


def test_external_entity_in_attribute_refused(secret_file: Path) -> None:
    prolog = f'<!DOCTYPE ETHERNETKRL [<!ENTITY xxe SYSTEM "{secret_file.as_uri()}">]>\n'
    data = (prolog + VALID.decode().replace('Tag="Buffer"', 'Tag="&xxe;"')).encode()
    refused(data)


def test_external_entity_from_file_via_load_config(tmp_path: Path, secret_file: Path) -> None:
    prolog = f'<!DOCTYPE ETHERNETKRL [<!ENTITY xxe SYSTEM "{secret_file.as_uri()}">]>\n'
    path = tmp_path / "Evil.xml"
    path.write_bytes(with_port_text("&xxe;", prolog))
    with pytest.raises(ConfigError) as excinfo:
        load_config(path)
    assert SECRET not in messages_of(excinfo.value)
    assert "Evil.xml" in str(excinfo.value)


def test_undefined_entity_without_doctype_refused() -> None:
    message = refused(with_port_text("&xxe;"))
    assert "malformed XML" in message
    assert "xxe" in message


def test_undefined_entity_in_attribute_refused() -> None:
    data = VALID.replace(b'Set_Flag="20"', b'Set_Flag="&xxe;"')
    assert "xxe" in refused(data)


@pytest.mark.parametrize(
    "prolog",
    [
        "<!doctype ETHERNETKRL>\n",
        "<!DocType ETHERNETKRL>\n",
        '<?xml version="1.0"?>\n<!DOCTYPE ETHERNETKRL>\n',
        "<!ENTITY x 'y'>\n",
        "<!entity x 'y'>\n",
    ],
)
def test_any_doctype_or_entity_spelling_refused(prolog: str) -> None:
    message = refused(with_port_text("4000", prolog))
    assert re.search(r"<!(DOCTYPE|ENTITY)>", message)
    assert "line " in message


def test_internal_entity_harmless_value_still_refused() -> None:
    prolog = '<!DOCTYPE ETHERNETKRL [<!ENTITY p "4000">]>\n'
    refused(with_port_text("&p;", prolog))


# ------------------------------------------------------------------ entity bombs


def billion_laughs(levels: int = 10) -> bytes:
    lines = ['<!ENTITY lol0 "lol">']
    for i in range(1, levels):
        lines.append(f'<!ENTITY lol{i} "' + f"&lol{i - 1};" * 10 + '">')
    prolog = "<!DOCTYPE ETHERNETKRL [\n" + "\n".join(lines) + "\n]>\n"
    return with_port_text(f"&lol{levels - 1};", prolog)


def test_billion_laughs_refused_quickly() -> None:
    started = time.monotonic()
    assert "DOCTYPE" in refused(billion_laughs())
    assert time.monotonic() - started < 5.0  # loose: only catches an actual expansion


def test_quadratic_blowup_refused() -> None:
    prolog = '<!DOCTYPE ETHERNETKRL [<!ENTITY a "' + "x" * 50_000 + '">]>\n'
    refused(with_port_text("&a;" * 15, prolog))


# ------------------------------------------------------------------ DTDs and the network


def test_external_dtd_refused_without_network() -> None:
    prolog = '<!DOCTYPE x SYSTEM "http://127.0.0.1:1/x.dtd">\n'
    exc = parse_in_thread(with_port_text("4000", prolog))
    assert isinstance(exc, ConfigError)
    assert "DOCTYPE" in str(exc)


def test_external_dtd_never_contacts_listener(listener: socket.socket) -> None:
    port = listener.getsockname()[1]
    prolog = f'<!DOCTYPE ETHERNETKRL SYSTEM "http://127.0.0.1:{port}/x.dtd">\n'
    exc = parse_in_thread(with_port_text("4000", prolog))
    assert isinstance(exc, ConfigError)
    assert_no_connection(listener)


def test_parameter_entity_refused_without_network(
    listener: socket.socket, secret_file: Path
) -> None:
    port = listener.getsockname()[1]
    prolog = (
        "<!DOCTYPE ETHERNETKRL [\n"
        f'  <!ENTITY % file SYSTEM "{secret_file.as_uri()}">\n'
        f'  <!ENTITY % remote SYSTEM "http://127.0.0.1:{port}/evil.dtd">\n'
        "  %remote;\n"
        "]>\n"
    )
    exc = parse_in_thread(with_port_text("&send;", prolog))
    assert isinstance(exc, ConfigError)
    assert SECRET not in messages_of(exc)
    assert_no_connection(listener)


def test_local_external_dtd_refused(tmp_path: Path, secret_file: Path) -> None:
    dtd = tmp_path / "evil.dtd"
    dtd.write_text(f'<!ENTITY leak SYSTEM "{secret_file.as_uri()}">')
    prolog = f'<!DOCTYPE ETHERNETKRL SYSTEM "{dtd.as_uri()}">\n'
    refused(with_port_text("&leak;", prolog))


# ------------------------------------------------------------------ defence in depth


def test_hardened_parser_alone_does_not_resolve_entities(secret_file: Path) -> None:
    # Bypass the byte scan: the lxml parser by itself must not expand or fetch anything.
    prolog = f'<!DOCTYPE ETHERNETKRL [<!ENTITY xxe SYSTEM "{secret_file.as_uri()}">]>\n'
    data = with_port_text("&xxe;", prolog)
    root = etree.fromstring(data, config_module._hardened_parser())
    assert SECRET not in etree.tostring(root).decode()


def test_doctype_caught_after_parsing_if_scan_missed_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(config_module, "_DTD_MARKUP", re.compile(rb"(?!x)x"))
    message = refused(with_port_text("4000", "<!DOCTYPE ETHERNETKRL>\n"))
    assert "DOCTYPE" in message


class _HijackTarget:
    """A parser target that throws the document away: proof a parser was not used."""

    def start(self, tag: str | bytes, attrib: Any) -> None:
        pass

    def end(self, tag: str | bytes) -> None:
        pass

    def data(self, data: str | bytes) -> None:
        pass

    def comment(self, text: str | bytes) -> None:
        pass

    def close(self) -> str:
        return "hijacked"


@pytest.mark.parametrize("kind", ["resolving", "hijacking"])
def test_global_default_parser_replaced(secret_file: Path, kind: str) -> None:
    if kind == "resolving":
        replacement = etree.XMLParser(resolve_entities=True, load_dtd=True)
    else:
        replacement = etree.XMLParser(target=_HijackTarget())
    etree.set_default_parser(replacement)
    try:
        cfg = parse_config(VALID)
        assert cfg.port == 4000
        prolog = f'<!DOCTYPE ETHERNETKRL [<!ENTITY xxe SYSTEM "{secret_file.as_uri()}">]>\n'
        refused(with_port_text("&xxe;", prolog))
        refused(with_port_text("&xxe;"))
    finally:
        etree.set_default_parser()


# ------------------------------------------------------------------ encodings


@pytest.mark.parametrize("codec", ["utf-16", "utf-16-le", "utf-16-be", "utf-32"])
def test_utf16_and_utf32_refused(codec: str) -> None:
    # Such a file could hide "<!DOCTYPE" from a byte scan; it is refused outright.
    data = ("<!DOCTYPE x>" + VALID.decode()).encode(codec)
    message = refused(data)
    assert "UTF-8" in message


def test_declared_encoding_cannot_reinterpret_bytes() -> None:
    data = b'<?xml version="1.0" encoding="UTF-16"?>\n' + VALID
    assert parse_config(data).port == 4000  # decoded as UTF-8 regardless


def test_invalid_utf8_refused() -> None:
    data = VALID.replace(b"<SEND/>", b"<!-- Gr\xf6\xdfe --><SEND/>")
    assert "not valid UTF-8" in refused(data)


def test_utf8_bom_accepted() -> None:
    assert parse_config(b"\xef\xbb\xbf" + VALID).port == 4000


# ------------------------------------------------------------------ size


def test_bytes_over_limit_refused() -> None:
    data = VALID + b" " * (MAX_CONFIG_BYTES + 1 - len(VALID))
    assert len(data) == MAX_CONFIG_BYTES + 1
    assert "larger than" in refused(data)


def test_bytes_at_limit_accepted() -> None:
    data = VALID + b"\n" * (MAX_CONFIG_BYTES - len(VALID))
    assert len(data) == MAX_CONFIG_BYTES
    assert parse_config(data).port == 4000


def test_file_over_limit_refused(tmp_path: Path) -> None:
    path = tmp_path / "Big.xml"
    with path.open("wb") as f:
        f.write(VALID)
        f.write(b"<!--" + b"x" * MAX_CONFIG_BYTES + b"-->")
    with pytest.raises(ConfigError) as excinfo:
        load_config(path)
    assert "Big.xml" in str(excinfo.value)
    assert "larger than" in str(excinfo.value)


def test_huge_sparse_file_refused_without_reading(tmp_path: Path) -> None:
    path = tmp_path / "Sparse.xml"
    with path.open("wb") as f:
        f.truncate(8 << 30)  # 8 GiB of holes: reading it all would be obvious
    started = time.monotonic()
    with pytest.raises(ConfigError, match="larger than"):
        load_config(path)
    assert time.monotonic() - started < 5.0


def test_read_is_capped_even_if_size_lies(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A file that grows after fstat (or a size the OS reports wrongly) is still capped.
    path = tmp_path / "Growing.xml"
    path.write_bytes(VALID + b" " * (MAX_CONFIG_BYTES * 2))
    real_fstat = os.fstat

    def small_fstat(fd: int) -> os.stat_result:
        st = list(real_fstat(fd))
        st[6] = len(VALID)  # st_size
        return os.stat_result(st)

    monkeypatch.setattr(os, "fstat", small_fstat)
    with pytest.raises(ConfigError, match="larger than"):
        load_config(path)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")
def test_fifo_refused_without_blocking(tmp_path: Path) -> None:
    path = tmp_path / "Pipe.xml"
    os.mkfifo(path)
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            load_config(path)
            outcome.append(None)
        except BaseException as exc:
            outcome.append(exc)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout=10)
    assert not worker.is_alive(), "load_config blocked on a FIFO"
    assert isinstance(outcome[0], ConfigError)


def test_directory_path_refused(tmp_path: Path) -> None:
    (tmp_path / "Dir.xml").mkdir()
    with pytest.raises(ConfigError, match=r"Dir\.xml"):
        load_config(tmp_path / "Dir.xml")


# ------------------------------------------------------------------ structure


@pytest.mark.parametrize(
    ("old", "new", "element"),
    [
        ("<PORT>4000</PORT>", "<PORT>4000</PORT><PORT>4000</PORT>", "<PORT>"),
        ("<IP>192.168.174.1</IP>", "<IP>192.168.174.1</IP><ip>10.0.0.1</ip>", "<IP>"),
        (
            "</EXTERNAL>",
            "</EXTERNAL><EXTERNAL><IP>10.6.6.6</IP><PORT>6666</PORT></EXTERNAL>",
            "<EXTERNAL>",
        ),
        ("</INTERNAL>", "</INTERNAL><Internal/>", "<INTERNAL>"),
        ("<ALIVE", '<ALIVE Set_Flag="1"/><ALIVE', "<ALIVE>"),
        ("</CONFIGURATION>", "</CONFIGURATION><CONFIGURATION/>", "<CONFIGURATION>"),
        ("</RECEIVE>", "</RECEIVE><RECEIVE/>", "<RECEIVE>"),
        ("<SEND/>", "<SEND/><SEND/>", "<SEND>"),
        ("</RAW>", "</RAW><RAW/>", "<RAW>"),
    ],
)
def test_duplicate_elements_refused(old: str, new: str, element: str) -> None:
    data = VALID.decode().replace(old, new, 1).encode()
    message = refused(data)
    assert element in message
    assert "more than once" in message


@pytest.mark.parametrize("root", ["html", "ETHERNETKRL2", "CONFIGURATION", "x:ETHERNET"])
def test_wrong_root_refused(root: str) -> None:
    body = VALID.decode().replace("ETHERNETKRL", root)
    if ":" in root:
        body = body.replace(f"<{root}>", f'<{root} xmlns:x="urn:x">', 1)
    message = refused(body.encode())
    assert "root" in message


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("9" * 5000, "out of range"),
        ("-" + "9" * 5000, "out of range"),
        ("99999999999999999999", "out of range"),
        ("-0x1", "not a plain decimal integer"),
        ("\u0664\u0660\u0660\u0660", "not a plain decimal integer"),
        ("4000 4000", "not a plain decimal integer"),
    ],
)
def test_out_of_range_numbers_refused(text: str, problem: str) -> None:
    message = refused(with_port_text(text))
    assert "<PORT>" in message
    assert problem in message


@pytest.mark.parametrize(
    ("old", "new", "element"),
    [
        ('Set_Flag="20"', 'Set_Flag="' + "1" * 4000 + '"', "<ALIVE Set_Flag>"),
        ('Limit="256"', 'Limit="-512"', "<BUFFERING Limit>"),
        ('Limit="65534"', 'Limit="18446744073709551617"', "<BUFFSIZE Limit>"),
        ('Connect="2000"', 'Connect="36000000000"', "<TIMEOUT Connect>"),
        ('EOS="13,10|13|10"', 'EOS="' + "|".join(["10"] * 33) + '"', "<ELEMENT EOS>"),
        ('EOS="13,10|13|10"', 'EOS="' + "9" * 3000 + '"', "<ELEMENT EOS>"),
    ],
)
def test_out_of_range_attributes_refused(old: str, new: str, element: str) -> None:
    data = VALID.decode().replace(old, new, 1).encode()
    message = refused(data)
    assert element in message
    assert len(message) < 300


def test_deep_nesting_refused() -> None:
    depth = 5000
    data = VALID.replace(b"<SEND/>", b"<X>" * depth + b"</X>" * depth)
    assert "malformed XML" in refused(data)


def test_many_unknown_elements_is_fine() -> None:
    data = VALID.replace(b"<SEND/>", b"<X/>" * 50_000)
    assert parse_config(data).port == 4000


def test_namespaced_xinclude_is_not_processed(secret_file: Path) -> None:
    include = (
        '<xi:include xmlns:xi="http://www.w3.org/2001/XInclude" '
        f'href="{secret_file.as_uri()}" parse="text"/>'
    )
    data = VALID.decode().replace("<SEND/>", include).encode()
    cfg = parse_config(data)
    assert SECRET not in repr(cfg)


def test_comments_pis_and_cdata_still_parse() -> None:
    data = b"""\
<?xml version="1.0" encoding="utf-8"?>
<?xml-stylesheet type="text/xsl" href="http://127.0.0.1:1/style.xsl"?>
<!-- EthernetKRL configuration for the Mech-Metrics cell -->
<ETHERNETKRL>
  <!-- server side -->
  <CONFIGURATION><?vendor note?>
    <EXTERNAL>
      <IP><!-- the IPC -->192.168.174.1</IP>
      <PORT>40<!-- split by a comment -->00</PORT>
    </EXTERNAL>
    <?pi inside?>
    <INTERNAL>
      <ALIVE Set_Flag="20"/><!-- alive flag -->
      <BUFFERING Mode="FIFO" Limit="256"/>
      <BUFFSIZE Limit="65534"/>
      <TIMEOUT Connect="2000" Receive="5000"/>
      <MESSAGES Display="disabled" Logging="error"/>
    </INTERNAL>
  </CONFIGURATION>
  <RECEIVE>
    <RAW>
      <!-- <ELEMENT Tag="Old" Type="STREAM" EOS="10"/> -->
      <ELEMENT Tag="Buffer" Type="STREAM" Set_Flag="30" EOS="13,10|13|10"/>
    </RAW>
  </RECEIVE>
  <SEND><![CDATA[ ignored <stuff> ]]></SEND>
</ETHERNETKRL>
<!-- trailing comment -->
<?trailing pi?>
"""
    cfg = parse_config(data)
    assert cfg.ip == "192.168.174.1"
    assert cfg.port == 4000
    assert cfg.eos == (b"\r\n", b"\r", b"\n")
    assert cfg.recv_flag == 30


def test_cdata_value_parses() -> None:
    assert parse_config(with_port_text("<![CDATA[4000]]>")).port == 4000


def test_nul_byte_refused() -> None:
    assert "NUL" in refused(VALID.replace(b"<SEND/>", b"<SEND>\0</SEND>"))


@pytest.mark.parametrize(
    ("markup", "named"),
    [(b'<!DOCTYPE x [<!ENTITY a "b">]>', "<!DOCTYPE>"), (b'<!ENTITY a "b">', "<!ENTITY>")],
)
def test_declaration_message_names_the_markup_once(markup: bytes, named: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(markup + b"<ETHERNETKRL/>", source="Hostile.xml")
    message = str(info.value)
    assert message.startswith(f"Hostile.xml: {named} (line 1): ")
    assert "<<" not in message
