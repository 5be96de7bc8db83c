"""The sans-IO codec: exact request bytes, reply decoding, argument rules (protocol.md §2-§8).

No sockets here: bytes in, values out.
"""

from __future__ import annotations

from typing import Any

import pytest

from mmkuka._errors import InvalidArgument, LocalProtocolError, ProtocolError
from mmkuka._status import Status
from mmkuka.protocol import (
    DEFAULT_PROFILE,
    RequestError,
    WireCodec,
    default_codec,
    format_float,
    profile_from_mapping,
)

codec = default_codec()

CUSTOMS = {f"Custom_int{i}": 10 * i for i in range(1, 9)}
START_ARGS: dict[str, object] = {
    "RobotID": 1, "Piece_Name": "zcl", "Piece_SN": "ABC", "Qc_Mode": 2, **CUSTOMS,
}  # fmt: skip

# The seed's own examples (issue 2 §6), CR LF terminated by default.
SEED: list[tuple[str, dict[str, object], bytes]] = [
    ("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1}, b"800,1,1\r\n"),
    ("MSR_Start_Measure", START_ARGS, b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80\r\n"),
    ("MSR_Measure_Feature", {"RobotID": 1, "Index_Num": 1}, b"802,1,1\r\n"),
    ("MSR_End_Measure", {"Robot_ID": 1}, b"803,1\r\n"),
    ("MSR_Set_Piece_Info", {"Robot_Id": 1, "Piece_Sn": "ert"}, b"804,1,ert\r\n"),
    ("MSR_View_Piece_Data", {"Robot_Id": 1, "Piece_Sn": "ert"}, b"805,1,ert\r\n"),
]

ZERO_OUTPUTS = {
    "MSR_SW_PROJ": {},
    "MSR_Start_Measure": {"MSR_Continuous_Mode": 0},
    "MSR_Measure_Feature": {},
    "MSR_End_Measure": {"Judge": 0, "Failed_Count1": 0, "Failed_Count2": 0, "Failed_Count3": 0},
    "MSR_Set_Piece_Info": {},
    "MSR_View_Piece_Data": {},
}

CALIB_ARGS: dict[str, object] = {
    "State": 0, "X": 1.5, "Y": -2.25, "Z": 300, "A": -0.0, "B": 90.0, "C": -179.9999996,
    "A1": 0.0, "A2": -90.0, "A3": 90.0, "A4": 0.1234564, "A5": 45.0, "A6": 1e-7, "E1": 0,
}  # fmt: skip


# -- requests --------------------------------------------------------------------------


@pytest.mark.parametrize(("routine", "args", "wire"), SEED, ids=[s[0] for s in SEED])
def test_seed_request_lines(routine: str, args: dict[str, object], wire: bytes) -> None:
    assert codec.encode_request(routine, args) == wire


def test_start_measure_keeps_the_empty_serial_numbers_slot() -> None:
    args = {**START_ARGS, "Piece_SN": "", "Qc_Mode": 0, **dict.fromkeys(CUSTOMS, 0)}
    assert codec.encode_request("MSR_Start_Measure", args) == b"801,1,zcl,,0,0,0,0,0,0,0,0,0\r\n"


def test_start_measure_krl_int_extremes() -> None:
    args = {**START_ARGS, "Qc_Mode": -2147483648, "Custom_int8": 2147483647}
    assert codec.encode_request("MSR_Start_Measure", args) == (
        b"801,1,zcl,ABC,-2147483648,10,20,30,40,50,60,70,2147483647\r\n"
    )


def test_calibration_request_is_fixed_point_with_six_decimals() -> None:
    # The default 701 request: 14 fields (state, X..C, A1..A6), E1 not on the wire.
    assert codec.encode_request("MM_Calib", CALIB_ARGS) == (
        b"701,0,1.500000,-2.250000,300.000000,0.000000,90.000000,-180.000000,"
        b"0.000000,-90.000000,90.000000,0.123456,45.000000,0.000000\r\n"
    )


def test_calibration_request_sends_e1_as_a_15th_field_when_the_profile_lists_it() -> None:
    names = [*DEFAULT_PROFILE["MM_Calib"].request, "E1"]
    with_e1 = WireCodec(profile_from_mapping({"commands": {"MM_Calib": {"request": names}}}))
    assert with_e1.encode_request("MM_Calib", {**CALIB_ARGS, "E1": -12.5}) == (
        b"701,0,1.500000,-2.250000,300.000000,0.000000,90.000000,-180.000000,"
        b"0.000000,-90.000000,90.000000,0.123456,45.000000,0.000000,-12.500000\r\n"
    )


@pytest.mark.parametrize(
    ("value", "text"),
    [(0.0, "0.000000"), (-0.0, "0.000000"), (-4e-7, "0.000000"), (-6e-7, "-0.000001"),
     (1234.5, "1234.500000"), (-100.0, "-100.000000"), (2, "2.000000")],
)  # fmt: skip
def test_format_float(value: float, text: str) -> None:
    assert format_float(value) == text


def test_every_request_field_is_required() -> None:
    with pytest.raises(InvalidArgument) as excinfo:
        codec.encode_request("MSR_SW_PROJ", {"Robot_Id": 1})
    assert excinfo.value.parameter == "MSR_SW_PROJ.Job"


def test_unknown_routine_and_parameter_are_local_errors() -> None:
    with pytest.raises(LocalProtocolError, match="unknown routine"):
        codec.encode_request("MSR_Nope", {})
    with pytest.raises(LocalProtocolError, match="no parameter"):
        codec.encode_request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1, "Jobs": 2})
    assert issubclass(LocalProtocolError, ValueError)


# -- argument rules (protocol.md §8) ---------------------------------------------------

ID_PARAMS = [(r, next(iter(a))) for r, a, _ in SEED]


def args_with(routine: str, name: str, value: object) -> dict[str, object]:
    base = {r: dict(a) for r, a, _ in SEED}[routine]
    base[name] = value
    return base


# (routine, parameter, accepted values, refused values)
RULES: list[tuple[str, str, list[Any], list[Any]]] = [
    *[(r, p, [1, 99], [0, 100, -1, 2**31]) for r, p in ID_PARAMS],
    ("MSR_SW_PROJ", "Job", [1, 2147483647], [0, -1, 2147483648]),
    ("MSR_Start_Measure", "Piece_Name", ["a", "A" * 20, "Part01", "0"],
     ["", "a" * 21, "a-b", "a b", "a_b", "ä", "a\t", "1.5"]),
    ("MSR_Start_Measure", "Piece_SN", ["", "x" * 30, "SN001"], ["x" * 31, "sn-1", "sn 1"]),
    *[("MSR_Start_Measure", p, [-2147483648, 0, 2147483647], [-2147483649, 2147483648])
      for p in ("Qc_Mode", *CUSTOMS)],
    ("MSR_Measure_Feature", "Index_Num", [1, 999], [0, 1000, -5]),
    ("MSR_Set_Piece_Info", "Piece_Sn", ["a", "z" * 30], ["", "z" * 31, "a,b"]),
    ("MSR_View_Piece_Data", "Piece_Sn", ["a", "z" * 30], ["", "z" * 31, "a\r\n"]),
]  # fmt: skip


@pytest.mark.parametrize(
    ("routine", "name", "good", "bad"), RULES, ids=[f"{r[0]}.{r[1]}" for r in RULES]
)
def test_argument_rules(routine: str, name: str, good: list[object], bad: list[object]) -> None:
    for value in good:
        line = codec.encode_request(routine, args_with(routine, name, value))
        assert str(value).encode() in line
    for value in bad:
        with pytest.raises(InvalidArgument) as excinfo:
            codec.encode_request(routine, args_with(routine, name, value))
        error = excinfo.value
        assert isinstance(error, ValueError)
        assert error.parameter == f"{routine}.{name}"
        assert error.value == value
        assert error.rule
        assert name in str(error) and repr(value) in str(error) and error.rule in str(error)


def test_the_rule_text_names_the_range() -> None:
    with pytest.raises(InvalidArgument) as excinfo:
        codec.encode_request("MSR_SW_PROJ", {"Robot_Id": 100, "Job": 1})
    assert "1..99" in excinfo.value.rule
    with pytest.raises(InvalidArgument) as excinfo:
        codec.encode_request("MSR_Measure_Feature", {"RobotID": 1, "Index_Num": 0})
    assert "1..999" in excinfo.value.rule


@pytest.mark.parametrize("value", [True, False, 1.0, "1", b"1", None, 1 + 0j, [1]])
@pytest.mark.parametrize("name", ["Robot_Id", "Job"])
def test_integer_fields_take_only_ints_never_bools(name: str, value: object) -> None:
    with pytest.raises(InvalidArgument) as excinfo:
        codec.encode_request("MSR_SW_PROJ", args_with("MSR_SW_PROJ", name, value))
    assert "must be an int" in excinfo.value.rule


@pytest.mark.parametrize("value", [1, True, 1.5, b"abc", None, ["a"]])
def test_string_fields_take_only_str(value: object) -> None:
    with pytest.raises(InvalidArgument) as excinfo:
        codec.encode_request(
            "MSR_Set_Piece_Info", args_with("MSR_Set_Piece_Info", "Piece_Sn", value)
        )
    assert "must be a str" in excinfo.value.rule


@pytest.mark.parametrize("value", [True, "1.0", float("nan"), float("inf"), -float("inf"), None])
def test_real_fields_take_finite_numbers_only(value: object) -> None:
    with pytest.raises(InvalidArgument) as excinfo:
        codec.encode_request("MM_Calib", {**CALIB_ARGS, "X": value})
    assert excinfo.value.parameter == "MM_Calib.X"


# -- replies ---------------------------------------------------------------------------

SUCCESS: list[tuple[str, bytes, dict[str, Any]]] = [
    ("MSR_SW_PROJ", b"800,8105", {}),
    ("MSR_Start_Measure", b"801,8100,1", {"MSR_Continuous_Mode": 1}),
    ("MSR_Start_Measure", b"801,8100,0", {"MSR_Continuous_Mode": 0}),
    ("MSR_Measure_Feature", b"802,8101", {}),
    ("MSR_End_Measure", b"803,8102,1,0,2,3",
     {"Judge": 1, "Failed_Count1": 0, "Failed_Count2": 2, "Failed_Count3": 3}),
    ("MSR_Set_Piece_Info", b"804,8103", {}),
    ("MSR_View_Piece_Data", b"805,8104", {}),
]  # fmt: skip


@pytest.mark.parametrize(("routine", "record", "outputs"), SUCCESS)
def test_success_replies(routine: str, record: bytes, outputs: dict[str, Any]) -> None:
    reply = codec.decode_reply(record, routine)
    assert reply.ok
    assert reply.routine == routine
    assert reply.status == int(record.split(b",")[1])
    assert dict(reply.outputs) == outputs
    assert codec.decode_reply(record) == reply  # looked up by code


def test_calibration_reply() -> None:
    reply = codec.decode_reply(b"701,7101,0,1.5,-2,3e2,.5,0.000000,-180,1,2,3,4,5,6.25", "MM_Calib")
    assert reply.ok and reply.status == 7101
    assert dict(reply.outputs) == {
        "Done": 0, "X": 1.5, "Y": -2.0, "Z": 300.0, "A": 0.5, "B": 0.0, "C": -180.0,
        "A1": 1.0, "A2": 2.0, "A3": 3.0, "A4": 4.0, "A5": 5.0, "A6": 6.25,
    }  # fmt: skip


ERRORS = [8002, 8003, 8004, 8005, 8006, 8007, 8021, 1234, -5, 0]


@pytest.mark.parametrize("status", ERRORS)
@pytest.mark.parametrize("routine", list(ZERO_OUTPUTS))
def test_error_status_gives_zero_outputs(routine: str, status: int) -> None:
    code = {r: w.split(b",")[0] for r, _, w in SEED}[routine]
    for tail in (b"", b",1,2,3,4,5", b",x,,y"):  # outputs missing, extra or junk: all ignored
        reply = codec.decode_reply(code + b"," + str(status).encode() + tail, routine)
        assert not reply.ok
        assert reply.status == status
        assert dict(reply.outputs) == ZERO_OUTPUTS[routine]


BAD_REPLIES: list[tuple[str, bytes, str]] = [
    ("MSR_SW_PROJ", b"801,8105", "echoes command '801'"),
    ("MSR_SW_PROJ", b"8000,8105", "echoes command"),
    ("MSR_SW_PROJ", b"", "echoes command ''"),
    ("MSR_SW_PROJ", b" 800,8105", "echoes command"),
    ("MSR_SW_PROJ", b"800", "no status field"),
    ("MSR_SW_PROJ", b"800,", "status"),
    ("MSR_SW_PROJ", b"800,OK", "status"),
    ("MSR_SW_PROJ", b"800,81.05", "status"),
    ("MSR_SW_PROJ", b"800, 8105", "status"),
    ("MSR_SW_PROJ", b"800,0x1fa9", "status"),
    ("MSR_SW_PROJ", b"800,99999999999", "status"),
    ("MSR_SW_PROJ", b"800," + b"9" * 5000, "status"),
    ("MSR_SW_PROJ", b"800,8105,1", "carries 1 output field"),
    ("MSR_Start_Measure", b"801,8100", "carries 0 output field"),
    ("MSR_Start_Measure", b"801,8100,2", "MSR_Continuous_Mode"),
    ("MSR_Start_Measure", b"801,8100," + b"1" * 5000, "MSR_Continuous_Mode"),
    ("MSR_End_Measure", b"803,8102,1,0,0", "carries 3 output field"),
    ("MSR_End_Measure", b"803,8102,1,0,0,0,0", "carries 5 output field"),
    ("MSR_End_Measure", b"803,8102,1,-1,0,0", "Failed_Count1"),
    ("MSR_End_Measure", b"803,8102,1,a,0,0", "Failed_Count1"),
    ("MSR_SW_PROJ", "800,8105é".encode(), "not ASCII"),
    ("MSR_SW_PROJ", b"\xff\xfe", "not ASCII"),
    ("MM_Calib", b"701,7101,0,1,2,3,4,5,6,1,2,3,4,5,1e999", "A6"),
    ("MM_Calib", b"701,7101,0,1,2,3,4,5,6,1,2,3,4,5,nan", "A6"),
]


@pytest.mark.parametrize(("routine", "record", "why"), BAD_REPLIES)
def test_bad_replies_are_protocol_errors(routine: str, record: bytes, why: str) -> None:
    with pytest.raises(ProtocolError) as excinfo:
        codec.decode_reply(record, routine)
    assert why in str(excinfo.value)
    assert len(str(excinfo.value)) < 400  # a huge reply is not copied into the message


def test_unknown_code_without_routine() -> None:
    with pytest.raises(ProtocolError, match="unknown command code"):
        codec.decode_reply(b"999,1")


# -- server side -----------------------------------------------------------------------


@pytest.mark.parametrize(("routine", "args", "wire"), SEED, ids=[s[0] for s in SEED])
def test_decode_request_of_the_seed_lines(
    routine: str, args: dict[str, object], wire: bytes
) -> None:
    request = codec.decode_request(wire.rstrip(b"\r\n"))
    assert request.routine == routine
    assert request.code == int(wire.split(b",")[0])
    assert dict(request.args) == args


BAD_REQUESTS: list[tuple[bytes, str, str | None]] = [
    (b"999,1", "999", None),
    (b"abc,1", "0", None),
    (b"", "0", None),
    (b"800,1", "800", "MSR_SW_PROJ"),
    (b"800,1,1,1", "800", "MSR_SW_PROJ"),
    (b"800,100,1", "800", "MSR_SW_PROJ"),
    (b"800,1," + b"7" * 5000, "800", "MSR_SW_PROJ"),
    (b"801,1,zcl,A-B,2,0,0,0,0,0,0,0,0", "801", "MSR_Start_Measure"),
    (b"804,1,", "804", "MSR_Set_Piece_Info"),
    ("805,1,é".encode(), "0", None),
    (b"1234567890,1", "0", None),
]


@pytest.mark.parametrize(("record", "echo", "routine"), BAD_REQUESTS)
def test_bad_requests_are_answered_8002(record: bytes, echo: str, routine: str | None) -> None:
    with pytest.raises(RequestError) as excinfo:
        codec.decode_request(record)
    assert excinfo.value.echo == echo
    assert excinfo.value.status == Status.INVALID_PARAMETER == 8002
    assert excinfo.value.routine == routine
    assert codec.encode_error(excinfo.value.echo, excinfo.value.status) == (
        echo.encode() + b",8002\r\n"
    )


def test_encode_reply() -> None:
    assert codec.encode_reply("MSR_SW_PROJ", 8105) == b"800,8105\r\n"
    assert codec.encode_reply("MSR_Start_Measure", 8100, {"MSR_Continuous_Mode": 1}) == (
        b"801,8100,1\r\n"
    )
    assert codec.encode_reply("MSR_Start_Measure", 8100) == b"801,8100,0\r\n"
    outputs = {"Judge": 1, "Failed_Count1": 4, "Failed_Count2": 5, "Failed_Count3": 6}
    assert codec.encode_reply("MSR_End_Measure", 8102, outputs) == b"803,8102,1,4,5,6\r\n"
    # An error status carries no outputs, whatever is passed.
    assert codec.encode_reply("MSR_End_Measure", 8005, outputs) == b"803,8005\r\n"


def test_zero_outputs() -> None:
    for routine, zeros in ZERO_OUTPUTS.items():
        assert dict(codec.zero_outputs(routine)) == zeros
