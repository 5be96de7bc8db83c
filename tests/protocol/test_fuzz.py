"""Issue 6 item 4: hypothesis properties of the sans-IO layer.

Example counts come from the profile loaded in conftest.py: ``ci`` (default) runs 300
examples per property, ``HYPOTHESIS_PROFILE=long`` runs 5000.

* arbitrary byte streams in arbitrary chunkings never crash LineBuffer or the decoders:
  they yield records / replies / requests or raise the protocol's own error;
* encode_request -> decode_request and encode_reply -> decode_reply round-trip for
  every valid argument set, under the default profile and under random profiles;
* every invalid argument set is refused with InvalidArgument naming the parameter.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import re
import string
from collections.abc import Mapping

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mmkuka._errors import InvalidArgument, ProtocolError
from mmkuka.protocol import (
    COMMANDS,
    DEFAULT_EOS,
    DEFAULT_PROFILE,
    LineBuffer,
    RequestError,
    WireCodec,
    default_codec,
    format_float,
    profile_from_mapping,
)
from mmkuka.protocol._fields import Field, FieldValue, FloatField, IntField, StrField

# Hundreds of examples per property: part of the full run, not of the quick loop.
pytestmark = pytest.mark.slow

PADDING = b" \t\r\n\x00"
ROUTINES = sorted(COMMANDS)
ALNUM = string.ascii_letters + string.digits

# -- strategies ------------------------------------------------------------------------


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in itertools.pairwise(points)]


def valid_value(field: Field) -> st.SearchStrategy[FieldValue]:
    if isinstance(field, IntField):
        return st.integers(field.minimum, field.maximum)
    if isinstance(field, StrField):
        return st.text(ALNUM, min_size=field.min_len, max_size=field.max_len)
    assert isinstance(field, FloatField)
    return st.floats(allow_nan=False, allow_infinity=False, width=64)


def invalid_value(field: Field) -> st.SearchStrategy[object]:
    wrong_type = st.one_of(st.booleans(), st.none(), st.binary(max_size=4))
    if isinstance(field, IntField):
        return st.one_of(
            wrong_type,
            st.floats(),
            st.text(max_size=5),
            st.integers(max_value=field.minimum - 1),
            st.integers(min_value=field.maximum + 1),
        )
    if isinstance(field, StrField):
        bad_char = st.text(min_size=1).filter(lambda t: not re.fullmatch(r"[A-Za-z0-9]*", t))
        too_long = st.text(ALNUM, min_size=field.max_len + 1, max_size=field.max_len + 40)
        options = [wrong_type, st.integers(), st.floats(), bad_char, too_long]
        if field.min_len > 0:
            options.append(st.just(""))
        return st.one_of(options)
    return st.one_of(
        wrong_type,
        st.text(max_size=5),
        st.sampled_from([math.nan, math.inf, -math.inf]),
        st.integers(min_value=2**1024),  # beyond float range
    )


@st.composite
def valid_args(draw: st.DrawFn, routine: str) -> dict[str, FieldValue]:
    return {name: draw(valid_value(fl)) for name, fl in COMMANDS[routine].params.items()}


@st.composite
def random_profile_mapping(draw: st.DrawFn) -> dict[str, object]:
    """Random field orders and subsets, distinct codes, random terminators."""
    codes = draw(st.lists(st.integers(1, 99999), min_size=len(ROUTINES), max_size=len(ROUTINES),
                          unique=True))  # fmt: skip
    commands: dict[str, object] = {}
    for routine, code in zip(ROUTINES, codes, strict=True):
        spec = COMMANDS[routine]
        request = draw(st.permutations(list(spec.params)))
        reply = draw(st.permutations(list(spec.outputs)))
        commands[routine] = {
            "code": code,
            "success": draw(st.integers(0, 99999)),
            "request": request[: draw(st.integers(0, len(request)))],
            "reply": reply[: draw(st.integers(0, len(reply)))],
        }
    terminator = st.sampled_from(["\r\n", "\r", "\n"])
    return {
        "request_terminator": draw(terminator),
        "reply_terminator": draw(terminator),
        "commands": commands,
    }


def wire_value(field: Field, value: FieldValue) -> FieldValue:
    """What a value becomes after a trip through its text form."""
    return float(format_float(float(value))) if isinstance(field, FloatField) else value


# -- framing ---------------------------------------------------------------------------

eos_sets = st.one_of(
    st.just(DEFAULT_EOS),
    st.sampled_from([(b"\r\n",), (b"\r",), (b"\n",), (b"\x00",), (b";", b"\r\n")]),
    st.lists(st.binary(min_size=1, max_size=3), min_size=1, max_size=3).map(tuple),
)
streams = st.one_of(
    st.binary(max_size=400),
    st.builds(
        lambda head, n: head + b"x" * n,
        st.sampled_from([b"", b"800,8105\r\n", b"\n"]),
        st.integers(0, 400),
    ),  # a record, then a long unterminated tail
    st.lists(
        st.sampled_from([b"800,8105", b"\r", b"\n", b"\r\n", b"\x00", b" ", b",", b"803", b"x"]),
        max_size=60,
    ).map(b"".join),
)


@given(data=streams, cuts=st.lists(st.integers(0, 10_000), max_size=30), eos=eos_sets,
       limit=st.one_of(st.integers(1, 16), st.integers(1, 300)))  # fmt: skip
def test_line_buffer_never_crashes(
    data: bytes, cuts: list[int], eos: tuple[bytes, ...], limit: int
) -> None:
    buffer = LineBuffer(eos, limit)
    try:
        for chunk in chunked(data, cuts):
            buffer.feed(chunk)
            for record in buffer.records():
                assert record and record == record.strip(PADDING)
                assert len(record) <= limit
                assert not any(end in record for end in eos)
            assert buffer.pending <= limit  # never holds more than BUFFSIZE unfinished
        buffer.feed_eof()
    except ProtocolError:
        return


def reference_records(data: bytes) -> list[bytes]:
    """What EOS "13,10|13|10" means: split on CR or LF, drop padding and empties."""
    pieces = re.split(rb"\r\n|\r|\n", data)[:-1]  # the last piece is unterminated
    return [p.strip(PADDING) for p in pieces if p.strip(PADDING)]


@given(data=streams, cuts=st.lists(st.integers(0, 10_000), max_size=30))
def test_line_buffer_records_do_not_depend_on_chunking(data: bytes, cuts: list[int]) -> None:
    buffer = LineBuffer(DEFAULT_EOS, limit=10_000)
    got: list[bytes] = []
    for chunk in chunked(data, cuts):
        buffer.feed(chunk)
        got += buffer.records()
    assert got == reference_records(data)
    tail = data[max(data.rfind(b"\r"), data.rfind(b"\n")) + 1 :]
    assert buffer.has_record() is False
    if tail.strip(PADDING):
        try:
            buffer.feed_eof()
            raise AssertionError("EOF mid-record must be a ProtocolError")
        except ProtocolError:
            pass
    else:
        buffer.feed_eof()


@given(data=streams, cuts=st.lists(st.integers(0, 10_000), max_size=30),
       end=st.sampled_from([b"\r\n", b"\r", b"\n"]))  # fmt: skip
def test_single_terminator_chunking_independent(data: bytes, cuts: list[int], end: bytes) -> None:
    whole = LineBuffer((end,), limit=10_000)
    whole.feed(data)
    expected = list(whole.records())
    pieces = LineBuffer((end,), limit=10_000)
    got: list[bytes] = []
    for chunk in chunked(data, cuts):
        pieces.feed(chunk)
        got += pieces.records()
    assert got == expected


# -- decoders never crash --------------------------------------------------------------

SPECIAL_FIELDS = [
    b"8105",
    b"8100",
    b"8101",
    b"8102",
    b"8103",
    b"8104",
    b"7101",
    b"0",
    b"1",
    b"-1",
    b"",
    b"1.5",
    b"1e999",
    b"nan",
    b"+7",
    b"9" * 5000,
    b"0" * 50 + b"1",
]
fields_text = st.one_of(st.sampled_from(SPECIAL_FIELDS), st.binary(max_size=6))
near_replies = st.builds(
    lambda code, status, fields: b",".join([code, status, *fields]),
    st.sampled_from([b"800", b"801", b"802", b"803", b"804", b"805", b"701", b"0", b""]),
    fields_text,
    st.lists(fields_text, max_size=16),
)  # fmt: skip


@st.composite
def replies_for(draw: st.DrawFn, routine: str | None) -> bytes:
    """Mostly near-valid replies that echo the asked routine's code; sometimes noise."""
    if routine is None or draw(st.integers(0, 4)) == 0:
        return draw(st.one_of(st.binary(max_size=200), near_replies))
    code = str(DEFAULT_PROFILE[routine].code).encode()
    return b",".join([code, draw(fields_text), *draw(st.lists(fields_text, max_size=16))])


@given(data=st.data(), routine=st.sampled_from([*ROUTINES, None]))
def test_decode_reply_only_replies_or_protocol_errors(
    data: st.DataObject, routine: str | None
) -> None:
    record = data.draw(replies_for(routine))
    try:
        reply = default_codec().decode_reply(record, routine)
    except ProtocolError:
        return
    command = DEFAULT_PROFILE.by_code[reply.code]
    assert reply.routine == command.routine
    assert routine in (None, reply.routine)
    assert reply.ok == (reply.status == command.success)
    assert set(reply.outputs) == set(COMMANDS[reply.routine].outputs)
    if not reply.ok:
        assert all(v == 0 for v in reply.outputs.values())
    for name, value in reply.outputs.items():
        if isinstance(value, float):
            assert math.isfinite(value), name


@given(record=st.one_of(st.binary(max_size=200), near_replies))
def test_decode_request_only_requests_or_request_errors(record: bytes) -> None:
    codec = default_codec()
    try:
        request = codec.decode_request(record)
    except RequestError as exc:
        assert exc.status == 8002
        assert exc.echo == "0" or exc.echo.isdigit()
        assert codec.encode_error(exc.echo, exc.status).endswith(b",8002\r\n")
        return
    # A request that decodes is valid: it encodes again, and decodes to the same values
    # (floats as written with 6 decimals).
    spec = COMMANDS[request.routine]
    again = codec.decode_request(codec.encode_request(request.routine, request.args)[:-2])
    assert dict(again.args) == {n: wire_value(spec.params[n], v) for n, v in request.args.items()}


@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 1000), max_size=20),
       routine=st.sampled_from(ROUTINES))  # fmt: skip
def test_stream_to_decoder_pipeline_never_crashes(
    data: bytes, cuts: list[int], routine: str
) -> None:
    buffer = LineBuffer(DEFAULT_EOS, limit=128)
    codec = default_codec()
    try:
        for chunk in chunked(data, cuts):
            buffer.feed(chunk)
            for record in buffer.records():
                with contextlib.suppress(ProtocolError):
                    codec.decode_reply(record, routine)
        buffer.feed_eof()
    except ProtocolError:
        pass


# -- round trips -----------------------------------------------------------------------


@given(st.data())
def test_request_round_trip_every_valid_argument_set(data: st.DataObject) -> None:
    routine = data.draw(st.sampled_from(ROUTINES))
    args = data.draw(valid_args(routine))
    codec = default_codec()
    line = codec.encode_request(routine, args)
    assert line.endswith(b"\r\n") and line.count(b"\r") == 1 and line.count(b"\n") == 1
    assert line.isascii() and b"\x00" not in line
    on_wire = DEFAULT_PROFILE[routine].request
    assert line.count(b",") == len(on_wire)  # one field per slot the profile sends
    request = codec.decode_request(line[:-2])
    assert request.routine == routine
    spec = COMMANDS[routine]
    assert {n: request.args[n] for n in on_wire} == {
        n: wire_value(spec.params[n], v) for n, v in args.items() if n in on_wire
    }


NOT_ERRORS = frozenset({-99, *(c.success for c in DEFAULT_PROFILE.commands.values())})


@given(st.data())
def test_reply_round_trip(data: st.DataObject) -> None:
    routine = data.draw(st.sampled_from(ROUTINES))
    spec = COMMANDS[routine]
    command = DEFAULT_PROFILE[routine]
    codec = default_codec()
    ok = data.draw(st.booleans())
    status = (
        command.success
        if ok
        # -99 and other commands' success codes are refused as protocol errors (tested
        # in test_protocol); any other code is the server's error status, passed through.
        else data.draw(st.integers(-(2**31), 2**31 - 1).filter(lambda s: s not in NOT_ERRORS))
    )
    outputs = {n: data.draw(valid_value(fl)) for n, fl in spec.outputs.items()}
    wire = codec.encode_reply(routine, status, outputs)
    buffer = LineBuffer(DEFAULT_EOS)
    buffer.feed(wire)
    (record,) = buffer.records()
    reply = codec.decode_reply(record, routine)
    assert (reply.status, reply.ok) == (status, ok)
    expected = (
        {n: wire_value(spec.outputs[n], v) for n, v in outputs.items()}
        if ok
        else {n: 0 for n in spec.outputs}
    )
    assert dict(reply.outputs) == expected


@given(mapping=random_profile_mapping(), data=st.data())
def test_round_trips_under_random_profiles(
    mapping: Mapping[str, object], data: st.DataObject
) -> None:
    profile = profile_from_mapping(mapping, source="<fuzz>")
    codec = WireCodec(profile)
    routine = data.draw(st.sampled_from(ROUTINES))
    command = profile[routine]
    spec = COMMANDS[routine]
    args = data.draw(valid_args(routine))
    line = codec.encode_request(routine, args)
    assert line.endswith(profile.request_terminator)
    request = codec.decode_request(line[: -len(profile.request_terminator)])
    for name in command.request:  # fields on the wire survive; the others take defaults
        assert request.args[name] == wire_value(spec.params[name], args[name])
    outputs = {n: data.draw(valid_value(spec.outputs[n])) for n in command.reply}
    wire = codec.encode_reply(routine, command.success, outputs)
    assert wire.endswith(profile.reply_terminator)
    reply = codec.decode_reply(wire[: -len(profile.reply_terminator)], routine)
    assert reply.ok
    for name in command.reply:
        assert reply.outputs[name] == wire_value(spec.outputs[name], outputs[name])


# -- refusals --------------------------------------------------------------------------


@given(st.data())
def test_every_invalid_argument_set_is_refused(data: st.DataObject) -> None:
    routine = data.draw(st.sampled_from(ROUTINES))
    args: dict[str, object] = dict(data.draw(valid_args(routine)))
    spec = COMMANDS[routine]
    bad = data.draw(st.lists(st.sampled_from(list(spec.params)), min_size=1, unique=True))
    for name in bad:
        args[name] = data.draw(invalid_value(spec.params[name]))
    try:
        default_codec().encode_request(routine, args)
    except InvalidArgument as exc:
        assert exc.parameter.startswith(f"{routine}.")
        assert exc.parameter.split(".", 1)[1] in bad  # the first bad one, in param order
        assert isinstance(exc, ValueError)
        return
    raise AssertionError(f"accepted {args!r}")


@given(value=st.text(max_size=40), routine=st.sampled_from(
    ["MSR_Start_Measure", "MSR_Set_Piece_Info", "MSR_View_Piece_Data"]))  # fmt: skip
def test_any_string_is_either_refused_or_harmless_on_the_wire(value: str, routine: str) -> None:
    spec = COMMANDS[routine]
    args: dict[str, object] = {
        name: 1 if isinstance(fl, IntField) else "A" for name, fl in spec.params.items()
    }
    target = "Piece_SN" if routine == "MSR_Start_Measure" else "Piece_Sn"
    args[target] = value
    try:
        line = default_codec().encode_request(routine, args)
    except InvalidArgument:
        return
    assert re.fullmatch(r"[A-Za-z0-9]{0,30}", value)
    body = line[:-2]
    assert b"\r" not in body and b"\n" not in body and b"\x00" not in body
    assert body.count(b",") == len(spec.params)
