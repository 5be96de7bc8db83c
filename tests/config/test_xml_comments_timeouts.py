"""The EthernetKRL XML: comments that mention ``<!DOCTYPE``, and timeouts nobody can use.

A comment, a CDATA section or a processing instruction is text, not markup: words in it
are not a DOCTYPE. A real DOCTYPE (or ENTITY) anywhere else is still refused. A TIMEOUT
that no call could use (``Receive="0"``) is refused when the file is loaded, as a
``ConfigError`` naming the file and the element, not later as someone else's argument.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import mmkuka
from mmkuka._config import load_config, parse_config
from mmkuka._errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
VALID = (REPO / "XML_Kuka_MSR.xml").read_text()


def with_prolog(prolog: str) -> bytes:
    """The bundled file with ``prolog`` inserted after its XML declaration (if any)."""
    if VALID.startswith("<?xml"):
        head, _, rest = VALID.partition("?>")
        return (head + "?>" + prolog + rest).encode()
    return (prolog + VALID).encode()


def replaced(old: str, new: str) -> bytes:
    assert old in VALID, old
    return VALID.replace(old, new, 1).encode()


# -- DOCTYPE detection -----------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        "\n<!-- never add a <!DOCTYPE here: EthernetKRL refuses it -->\n",
        "\n<!-- <!ENTITY x 'y'> is not allowed either -->\n",
        "\n<!--<!doctype x>-->\n<!-- two --><!-- <!DOCTYPE y> -->\n",
        "\n<?note mentions <!DOCTYPE too ?>\n",
    ],
    ids=["doctype-comment", "entity-comment", "several-comments", "processing-instruction"],
)
def test_a_comment_mentioning_doctype_is_accepted(text: str) -> None:
    config = parse_config(with_prolog(text), source="Commented.xml")
    assert config.port == 4000


def test_doctype_words_in_an_element_comment_and_cdata_are_accepted() -> None:
    data = replaced(
        "<PORT>4000</PORT>",
        "<!-- was <!DOCTYPE-free --><PORT><![CDATA[4000]]></PORT>"
        "<!-- note --><X><![CDATA[<!DOCTYPE is text here]]></X>",
    )
    assert parse_config(data, source="Cdata.xml").port == 4000


@pytest.mark.parametrize(
    "prolog",
    [
        "\n<!-- harmless --><!DOCTYPE ETHERNETKRL>\n",
        "\n<!-- a --> <!-- b -->\n<!doctype ETHERNETKRL>\n",
        '\n<!-- x --><!DOCTYPE ETHERNETKRL [<!ENTITY p "4000">]>\n',
        "\n<!-- <!DOCTYPE quoted> --><!ENTITY x 'y'>\n",
    ],
)
def test_a_real_doctype_or_entity_after_a_comment_is_still_refused(prolog: str) -> None:
    with pytest.raises(ConfigError, match=r"Real\.xml: <!(DOCTYPE|ENTITY)> \(line \d+\)"):
        parse_config(with_prolog(prolog), source="Real.xml")


def test_an_unterminated_comment_hiding_a_doctype_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"Open\.xml: "):
        parse_config(with_prolog("\n<!-- open <!DOCTYPE ETHERNETKRL>\n"), source="Open.xml")


def test_the_scan_stays_linear_on_many_unterminated_comment_openers() -> None:
    data = with_prolog("\n" + "<!--" * 200_000)
    start = time.monotonic()
    with pytest.raises(ConfigError):
        parse_config(data, source="Many.xml")
    # A quadratic scan of 800 kB would take minutes; bounded generously against a slow CI.
    assert time.monotonic() - start < 30


# -- timeouts --------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["0", "-0", "00"])
def test_receive_zero_is_refused_at_load_naming_file_and_element(
    tmp_path: Path, value: str
) -> None:
    path = tmp_path / "Zero.xml"
    path.write_bytes(replaced('Receive="5000"', f'Receive="{value}"'))
    with pytest.raises(ConfigError, match=r"Zero\.xml: <TIMEOUT Receive>: .*1\.\.3600000"):
        load_config(path)


def test_client_with_a_receive_zero_xml_raises_config_error_not_invalid_argument(
    tmp_path: Path,
) -> None:
    path = tmp_path / "Zero.xml"
    path.write_bytes(replaced('Receive="5000"', 'Receive="0"'))
    with pytest.raises(mmkuka.ConfigError, match=r"Zero\.xml: <TIMEOUT Receive>") as excinfo:
        mmkuka.Client(str(path), host="127.0.0.1", port=9)
    assert not isinstance(excinfo.value, mmkuka.InvalidArgument)


def test_connect_zero_still_means_the_call_deadline_alone() -> None:
    config = parse_config(replaced('Connect="2000"', 'Connect="0"'), source="C0.xml")
    assert config.connect_timeout_s == 0.0


def test_receive_one_millisecond_is_usable() -> None:
    assert parse_config(replaced('Receive="5000"', 'Receive="1"')).receive_timeout_s == 0.001


def test_an_ekiconfig_with_no_receive_time_cannot_be_built() -> None:
    config = parse_config(VALID.encode(), source="Ok.xml")
    with pytest.raises(ConfigError, match="receive_timeout_s"):
        type(config)(**{**_fields(config), "receive_timeout_s": 0.0})


def _fields(config: object) -> dict[str, object]:
    import attrs

    return {f.name: getattr(config, f.name) for f in attrs.fields(type(config))}


def test_send_with_a_receive_zero_xml_names_the_file_not_timeout(tmp_path: Path) -> None:
    path = tmp_path / "Zero.xml"
    path.write_bytes(replaced('Receive="5000"', 'Receive="0"'))
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    }
    done = subprocess.run(
        [sys.executable, "-m", "mmkuka", "send", "--xml", str(path), "--host", "127.0.0.1",
         "--port", "9", "800,1,1"],
        capture_output=True, text=True, timeout=30, env=env, cwd=REPO,
    )  # fmt: skip
    assert done.returncode == 2, done
    assert "Zero.xml: <TIMEOUT Receive>" in done.stderr
    assert "--timeout" not in done.stderr
    assert "Traceback" not in done.stderr
