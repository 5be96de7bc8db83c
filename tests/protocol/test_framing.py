"""Framing: LineBuffer and parse_eos (protocol.md §2, EthernetKRL EOS)."""

from __future__ import annotations

import time

import pytest

from mmkuka._errors import ProtocolError
from mmkuka.protocol import DEFAULT_EOS, LineBuffer, parse_eos

REPLY = b"803,8102,1,0,2,3"


def records(buffer: LineBuffer) -> list[bytes]:
    return list(buffer.records())


@pytest.mark.parametrize("end", [b"\r\n", b"\r", b"\n"])
def test_each_default_terminator_ends_a_record(end: bytes) -> None:
    buffer = LineBuffer()
    buffer.feed(REPLY + end)
    assert buffer.has_record()
    assert buffer.next_record() == REPLY
    assert buffer.next_record() is None
    assert not buffer.has_record()
    assert buffer.pending == 0


@pytest.mark.parametrize("end", [b"\r\n", b"\r", b"\n"])
def test_reply_split_at_every_byte_position(end: bytes) -> None:
    data = REPLY + end
    for cut in range(1, len(data)):
        buffer = LineBuffer()
        buffer.feed(data[:cut])
        if cut <= len(REPLY):
            assert buffer.next_record() is None, cut  # a partial line is never a reply
            assert not buffer.has_record()
        got = records(buffer)
        buffer.feed(data[cut:])
        got += records(buffer)
        assert got == [REPLY], cut


def test_reply_fed_one_byte_at_a_time() -> None:
    buffer = LineBuffer()
    got: list[bytes] = []
    for byte in REPLY + b"\r\n" + b"800,8105\n":
        buffer.feed(bytes([byte]))
        got += records(buffer)
    assert got == [REPLY, b"800,8105"]
    assert buffer.pending == 0


def test_two_records_in_one_segment() -> None:
    buffer = LineBuffer()
    buffer.feed(b"800,8105\r\n802,8101\r\n80")
    assert buffer.next_record() == b"800,8105"
    assert buffer.has_record()
    assert buffer.next_record() == b"802,8101"
    assert not buffer.has_record()
    assert buffer.next_record() is None
    assert buffer.pending == 2
    buffer.feed(b"5,8104\n")
    assert records(buffer) == [b"805,8104"]


def test_mixed_terminators_and_empty_records_are_skipped() -> None:
    buffer = LineBuffer()
    buffer.feed(b"\r\n\r\n800,8105\r\r\n\n801,8100,0\n\r")
    assert records(buffer) == [b"800,8105", b"801,8100,0"]
    assert not buffer.has_record()


def test_crlf_split_between_feeds_gives_one_record() -> None:
    buffer = LineBuffer()
    buffer.feed(b"800,8105\r")
    assert records(buffer) == [b"800,8105"]
    buffer.feed(b"\n")
    assert records(buffer) == []
    assert not buffer.has_record()


def test_nul_and_whitespace_padding_is_stripped() -> None:
    buffer = LineBuffer()
    buffer.feed(b"\x00\x00 800,8105\x00\x00\t\r\n\x00\x00\x00")
    assert records(buffer) == [b"800,8105"]
    buffer.feed(b"\x00\x00\r\n")  # padding only: no record
    assert records(buffer) == []
    buffer.feed_eof()  # trailing padding at EOF is not a cut-off record


def test_inner_content_is_kept_exactly() -> None:
    buffer = LineBuffer()
    buffer.feed(b"801,1,part01,,1,2\r\n")
    assert records(buffer) == [b"801,1,part01,,1,2"]  # empty field keeps its slot


def test_custom_eos_alternatives() -> None:
    buffer = LineBuffer(eos=parse_eos("59"))  # ';' only
    buffer.feed(b"800,8105\r\n801")
    assert records(buffer) == []
    buffer.feed(b";")
    assert records(buffer) == [b"800,8105\r\n801"]
    # At one position the longest alternative wins.
    buffer = LineBuffer(eos=(b"\r", b"\r\n"))
    buffer.feed(b"a\r\nb\r")
    assert records(buffer) == [b"a", b"b"]
    assert buffer.pending == 0


def test_crlf_only_does_not_end_on_a_lone_lf() -> None:
    buffer = LineBuffer(eos=(b"\r\n",))
    buffer.feed(b"800,8105\n")
    assert records(buffer) == []
    buffer.feed(b"\r\n")
    assert records(buffer) == [b"800,8105"]


def test_limit_without_record_end_is_a_protocol_error() -> None:
    buffer = LineBuffer(limit=16)
    buffer.feed(b"x" * 16)  # exactly the limit is still held
    with pytest.raises(ProtocolError, match="BUFFSIZE limit 16"):
        buffer.feed(b"x")


def test_limit_counts_across_feeds() -> None:
    buffer = LineBuffer(limit=16)
    for _ in range(16):
        buffer.feed(b"y")
    with pytest.raises(ProtocolError, match="17 bytes received without a record end"):
        buffer.feed(b"y")


def test_record_longer_than_limit_arriving_whole_is_refused() -> None:
    buffer = LineBuffer(limit=16)
    buffer.feed(b"a" * 20 + b"\r\n")
    with pytest.raises(ProtocolError, match="exceeds the BUFFSIZE limit"):
        buffer.next_record()


def test_unterminated_tail_over_the_limit_after_a_record_is_refused() -> None:
    # A complete record followed by more than BUFFSIZE unterminated bytes: the record
    # is returned, then the buffer refuses to keep holding the oversize tail.
    buffer = LineBuffer(limit=16)
    buffer.feed(b"800,8105\r\n" + b"z" * 40)
    assert buffer.next_record() == b"800,8105"
    with pytest.raises(ProtocolError, match="BUFFSIZE"):
        buffer.next_record()


def test_eof_mid_record_is_a_protocol_error() -> None:
    buffer = LineBuffer()
    buffer.feed(b"800,81")
    with pytest.raises(ProtocolError, match="middle of a record"):
        buffer.feed_eof()


def test_eof_after_a_complete_record_is_clean() -> None:
    buffer = LineBuffer()
    buffer.feed(b"800,8105\r\n")
    buffer.feed_eof()
    assert records(buffer) == [b"800,8105"]
    with pytest.raises(ProtocolError, match="after end of stream"):
        buffer.feed(b"x")


def test_clear() -> None:
    buffer = LineBuffer()
    buffer.feed(b"800,8105\r\n80")
    buffer.clear()
    assert buffer.pending == 0 and buffer.next_record() is None


def test_one_byte_feeds_stay_linear() -> None:
    # 65,534 single-byte feeds of an unterminated record: each feed re-scans only the
    # tail, so this takes well under a second (quadratic scanning would take minutes).
    buffer = LineBuffer(limit=65534)
    start = time.monotonic()
    for _ in range(65534):
        buffer.feed(b"x")
        assert buffer.next_record() is None
    buffer.feed(b"\n")
    assert buffer.next_record() == b"x" * 65534
    assert time.monotonic() - start < 10  # generous: a regression is 100x slower


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="eos"):
        LineBuffer(eos=())
    with pytest.raises(ValueError, match="eos"):
        LineBuffer(eos=(b"",))
    with pytest.raises(ValueError, match="limit"):
        LineBuffer(limit=0)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("13,10|13|10", (b"\r\n", b"\r", b"\n")),
        ("13", (b"\r",)),
        (" 13 , 10 ", (b"\r\n",)),
        ("0|59", (b"\x00", b";")),
    ],
)
def test_parse_eos(text: str, expected: tuple[bytes, ...]) -> None:
    assert parse_eos(text) == expected


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("", "is empty"),
        (" \t", "is empty"),
        ("|", "alternative 1 is empty"),
        ("13||10", "alternative 2 is empty"),
        ("13,10|", "alternative 2 is empty"),
        ("256", "'256' in alternative 1 is not a decimal character code 0..255"),
        ("13,256", "'256' in alternative 1"),
        ("10|13,999", "'999' in alternative 2"),
        ("-1", "'-1' in alternative 1"),
        ("+13", "'+13'"),
        ("a", "'a'"),
        ("CR,LF", "'CR'"),
        ("0x0d", "'0x0d'"),
        ("13,,10", "'' in alternative 1"),
        ("1.5", "'1.5'"),
        ("1 3", "'1 3'"),
        ("0013", "'0013'"),  # more than 3 digits: no int() of a long digit string
        ("١٣", "'١٣'"),  # Arabic-Indic digits: str.isdigit() and int() accept them
        ("１３", "'１３'"),  # fullwidth digits
        ("¹³", "'¹³'"),  # superscripts: isdigit() True, int() fails
        ("13\u00a0", "in alternative 1"),  # a no-break space is not a blank here
        ("9" * 3000, "..."),  # quoted cut short
        (",".join(["1"] * 33), "alternative 1 has 33 codes; at most 32"),
        ("|".join(["10"] * 33), "33 alternatives; at most 32"),
    ],
)
def test_parse_eos_refuses(text: str, problem: str) -> None:
    with pytest.raises(ValueError, match=r"^EOS ") as info:
        parse_eos(text)
    message = str(info.value)
    assert problem in message
    assert len(message) < 200


def test_parse_eos_limits_are_inclusive() -> None:
    assert parse_eos(",".join(["65"] * 32)) == (b"A" * 32,)
    assert parse_eos("|".join(["10"] * 32)) == (b"\n",) * 32
    assert parse_eos("0,255|000|9") == (b"\x00\xff", b"\x00", b"\t")
    assert parse_eos("\t13 ,\n10 ") == (b"\r\n",)


def test_parse_eos_wants_a_str() -> None:
    with pytest.raises(TypeError, match="str"):
        parse_eos(b"13,10")  # type: ignore[arg-type]


def test_default_eos_is_the_xml_default() -> None:
    assert parse_eos("13,10|13|10") == DEFAULT_EOS
