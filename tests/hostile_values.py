"""Hostile argument values, shared by the sync and the asyncio injection tests."""

from __future__ import annotations

from collections.abc import Callable
from decimal import Decimal
from fractions import Fraction
from typing import Any

HOSTILE_STRINGS = [
    "a,b", ",", "ABC\r\n803,1", "\r", "\n", "\r\n", "a\x00", "\x00", "ABC\r", "x\n801",
    "é", "Straße", "部品", "٣", "Ａ", "\u200b", "a b", " a", "a\t", "a;b", "a\x7f", "a-b", "a.b",
    "a" * 31, "x" * 10_000,
]  # fmt: skip
NOT_A_STRING: list[object] = [1, True, None, b"abc", bytearray(b"abc"), 1.5, ["a"], ("a",)]
NOT_AN_INT: list[object] = [
    "1", "01", " 1", "1,2", True, False, 1.0, 1.5, float("nan"), float("inf"), None, b"1",
    Decimal(1), Fraction(1, 1), 1 + 0j, [1], "1\r\n803,1",
]  # fmt: skip

# (name, call(session, value)): a KRL session routine with ``value`` in one IN parameter.
# The same lambdas serve an AsyncKrlSession (the call then returns a coroutine).
STRING_CALLS: list[tuple[str, Callable[[Any, Any], object]]] = [
    ("801 Piece_Name", lambda s, v: s.MSR_Start_Measure(1, v, "SN1")),
    ("801 Piece_SN", lambda s, v: s.MSR_Start_Measure(1, "P1", v)),
    ("804 Piece_Sn", lambda s, v: s.MSR_Set_Piece_Info(1, v)),
    ("805 Piece_Sn", lambda s, v: s.MSR_View_Piece_Data(1, v)),
]

INT_CALLS: list[tuple[str, Callable[[Any, Any], object]]] = [
    ("800 Robot_Id", lambda s, v: s.MSR_SW_PROJ(v, 1)),
    ("800 Job", lambda s, v: s.MSR_SW_PROJ(1, v)),
    ("801 RobotID", lambda s, v: s.MSR_Start_Measure(v, "P", "S")),
    ("801 Qc_Mode", lambda s, v: s.MSR_Start_Measure(1, "P", "S", v)),
    ("801 Custom_int1", lambda s, v: s.MSR_Start_Measure(1, "P", "S", 0, v)),
    ("801 Custom_int8", lambda s, v: s.MSR_Start_Measure(1, "P", "S", 0, 0, 0, 0, 0, 0, 0, 0, v)),
    ("802 RobotID", lambda s, v: s.MSR_Measure_Feature(v, 1)),
    ("802 Index_Num", lambda s, v: s.MSR_Measure_Feature(1, v)),
    ("803 Robot_ID", lambda s, v: s.MSR_End_Measure(v)),
    ("804 Robot_Id", lambda s, v: s.MSR_Set_Piece_Info(v, "S")),
    ("805 Robot_Id", lambda s, v: s.MSR_View_Piece_Data(v, "S")),
]
