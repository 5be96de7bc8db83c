"""The emulator at the wire level: every state rule of issue 3 §4, with exact reply bytes.

Raw sockets give the exact bytes; the KRL functions run the seed's examples end to end.
Everything listens on and connects to 127.0.0.1 only (port 0).
"""

from __future__ import annotations

import socket
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

import mmkuka
from mmkuka._config import bundled_config_path
from mmkuka.emulator import (
    Emulator,
    bundled_cell_names,
    cell_from_mapping,
    default_cell,
    load_cell,
)
from mmkuka.emulator._calibration import CalibrationDriver
from mmkuka.protocol import profile_from_mapping

HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[2]
CUSTOMS = b"10,20,30,40,50,60,70,80"


def wire(port: int, *lines: bytes, timeout: float = 5.0, eol: bytes = b"\r\n") -> list[bytes]:
    """Send each line on one connection and read one reply line after each.

    Returns the replies with their terminator. Bounded: every recv has ``timeout``,
    and at most 1 MiB is read.
    """
    replies: list[bytes] = []
    with socket.create_connection((HOST, port), timeout=timeout) as sock:
        held = b""
        for line in lines:
            sock.sendall(line)
            while eol not in held:
                chunk = sock.recv(65536)
                assert chunk, f"connection closed after {held!r} (request {line!r})"
                held += chunk
                assert len(held) < 1 << 20
            reply, held = held.split(eol, 1)
            replies.append(reply + eol)
    return replies


def one(port: int, line: bytes) -> bytes:
    """One request on its own connection (KUKA style); the reply with terminator."""
    return wire(port, line)[0]


def start_line(part: int = 1, name: bytes = b"zcl", sn: bytes = b"", qc: int = 1) -> bytes:
    return b"801,%d,%s,%s,%d,%s\r\n" % (part, name, sn, qc, CUSTOMS)


def item(name: str, deviation: float, tols: Sequence[float] = (0.05, 0.1, 0.2)) -> dict[str, Any]:
    return {"name": name, "nominal": 1.0, "tol1": tols[0], "tol2": tols[1], "tol3": tols[2],
            "deviation": deviation}  # fmt: skip


def cell(**top: Any) -> Any:
    """A small cell: projects 1, 2; part 1 features 1, 2; extra keys override."""
    data: dict[str, Any] = {
        "projects": [1, 2],
        "parts": {"1": {"features": {"1": {"items": [item("a", 0.0)]},
                                     "2": {"items": [item("b", 0.01)]}}}},
    }  # fmt: skip
    data.update(top)
    return cell_from_mapping(data, source="test-cell")


@pytest.fixture
def emu() -> Iterator[Emulator]:
    with Emulator(host=HOST, port=0) as emulator:
        yield emulator


def session_for(emulator: Emulator, **kwargs: Any) -> mmkuka.KrlSession:
    return mmkuka.MM_Init_Socket(
        "XML_Kuka_MSR", 20, 30, 5, host=HOST, port=emulator.port,
        config_dir=bundled_config_path().parent, **kwargs,
    )  # fmt: skip


# -- the seed's examples, end to end through the KRL functions ------------------------


def test_seed_examples_run_against_the_default_cell(emu: Emulator) -> None:
    session_for(emu)
    assert mmkuka.MSR_SW_PROJ(1, 1) == 8105
    out = mmkuka.MSR_Start_Measure(1, "zcl", "ABC", 2, 10, 20, 30, 40, 50, 60, 70, 80)
    assert out == (0, 8100)
    assert mmkuka.MSR_Measure_Feature(1, 1) == 8101
    assert mmkuka.MSR_Set_Piece_Info(1, "ert") == 8103
    judge, counts, status = mmkuka.MSR_End_Measure(1)
    assert (judge, list(counts), status) == (1, [0, 0, 0], 8102)
    assert mmkuka.MSR_View_Piece_Data(1, "ert") == 8104
    requests = [x.request for x in emu.exchanges]
    assert requests[1] == b"801,1,zcl,ABC,2,10,20,30,40,50,60,70,80"
    record = emu.history[-1]
    assert (record.name, record.sn, record.qc_mode, record.customs) == (
        "zcl", "ert", 2, (10, 20, 30, 40, 50, 60, 70, 80),
    )  # fmt: skip
    assert emu.main_view == record


def test_800_is_optional_project_1_is_active_from_the_start(emu: Emulator) -> None:
    assert emu.active_project == 1
    assert one(emu.port, start_line()) == b"801,8100,0\r\n"


def test_default_cell_parts_and_features() -> None:
    default = default_cell()
    assert default.projects == (1, 2) and default.active_project == 1
    assert sorted(default.parts) == [1, 2]
    assert sorted(default.parts[1].features) == [1, 2, 3]
    assert sorted(default.parts[2].features) == [1, 2, 3, 4, 5]
    assert default.parts[1].name is None and default.parts[2].name is None


def test_any_part_name_is_accepted_by_the_default_cell(emu: Emulator) -> None:
    for name in (b"zcl", b"A", b"x" * 20, b"Part42"):
        assert one(emu.port, start_line(2, name)) == b"801,8100,0\r\n"


def test_full_cycle_exact_replies(emu: Emulator) -> None:
    replies = wire(
        emu.port, b"800,2,1\r\n", start_line(2), b"802,2,1\r\n", b"802,2,5\r\n",
        b"804,2,SN1\r\n", b"803,2\r\n", b"805,2,SN1\r\n",
    )  # fmt: skip
    assert replies == [b"800,8105\r\n", b"801,8100,0\r\n", b"802,8101\r\n", b"802,8101\r\n",
                       b"804,8103\r\n", b"803,8102,1,0,0,0\r\n", b"805,8104\r\n"]  # fmt: skip


# -- 800 -------------------------------------------------------------------------------


def test_800_switches_the_active_project(emu: Emulator) -> None:
    assert one(emu.port, b"800,1,2\r\n") == b"800,8105\r\n"
    assert emu.active_project == 2
    assert one(emu.port, b"800,1,1\r\n") == b"800,8105\r\n"
    assert emu.active_project == 1


def test_800_with_an_unknown_job_is_8003_and_keeps_the_project(emu: Emulator) -> None:
    assert one(emu.port, b"800,1,3\r\n") == b"800,8003\r\n"
    assert emu.active_project == 1


@pytest.mark.parametrize("line", [b"800,1,0\r\n", b"800,1\r\n", b"800,1,x\r\n",
                                  b"800,0,1\r\n", b"800,1,1,1\r\n", b"800,1,-1\r\n"])  # fmt: skip
def test_800_malformed_is_8002(emu: Emulator, line: bytes) -> None:
    assert one(emu.port, line) == b"800,8002\r\n"
    assert emu.active_project == 1


def test_switching_project_aborts_open_tasks_but_keeps_them(emu: Emulator) -> None:
    assert one(emu.port, start_line(1, b"p1")) == b"801,8100,0\r\n"
    assert one(emu.port, b"802,1,1\r\n") == b"802,8101\r\n"
    assert one(emu.port, b"800,1,1\r\n") == b"800,8105\r\n"  # same project: no-op
    assert 1 in emu.open_tasks
    assert one(emu.port, b"800,1,2\r\n") == b"800,8105\r\n"
    assert emu.open_tasks == {}
    (record,) = emu.history
    assert record.aborted and record.abort_reason == "project switched"
    assert record.judge is None and len(record.items) == 2 and record.project == 1
    assert one(emu.port, b"803,1\r\n") == b"803,8005\r\n"


# -- 8003 / 8004 / 8005 / 8006 ---------------------------------------------------------


def test_no_active_project_answers_8003_until_800() -> None:
    with Emulator(cell(active_project=0), host=HOST) as emulator:
        assert emulator.active_project is None
        port = emulator.port
        for line, code in ((start_line(), b"801"), (b"802,1,1\r\n", b"802"),
                           (b"803,1\r\n", b"803"), (b"804,1,S\r\n", b"804"),
                           (b"805,1,S\r\n", b"805")):  # fmt: skip
            assert one(port, line) == code + b",8003\r\n"
        assert one(port, b"800,1,2\r\n") == b"800,8105\r\n"
        assert one(port, start_line()) == b"801,8100,0\r\n"


def test_unconfigured_part_id_is_8004(emu: Emulator) -> None:
    for line, code in ((start_line(3), b"801"), (b"802,3,1\r\n", b"802"),
                       (b"803,3\r\n", b"803"), (b"804,3,S\r\n", b"804"),
                       (b"805,3,S\r\n", b"805"), (start_line(99), b"801")):  # fmt: skip
        assert one(emu.port, line) == code + b",8004\r\n"


def test_no_open_task_is_8005(emu: Emulator) -> None:
    assert one(emu.port, b"802,1,1\r\n") == b"802,8005\r\n"
    assert one(emu.port, b"803,1\r\n") == b"803,8005\r\n"
    assert one(emu.port, b"804,1,S\r\n") == b"804,8005\r\n"
    # ... and again after the task was closed.
    assert wire(emu.port, start_line(), b"803,1\r\n", b"803,1\r\n", b"802,1,1\r\n") == [
        b"801,8100,0\r\n", b"803,8102,1,0,0,0\r\n", b"803,8005\r\n", b"802,8005\r\n",
    ]  # fmt: skip


def test_feature_the_part_does_not_have_is_8006(emu: Emulator) -> None:
    assert one(emu.port, start_line(1)) == b"801,8100,0\r\n"
    assert one(emu.port, b"802,1,4\r\n") == b"802,8006\r\n"
    assert one(emu.port, b"802,1,999\r\n") == b"802,8006\r\n"
    assert one(emu.port, b"802,1,3\r\n") == b"802,8101\r\n"
    assert one(emu.port, start_line(2)) == b"801,8100,0\r\n"
    assert one(emu.port, b"802,2,5\r\n") == b"802,8101\r\n"
    assert one(emu.port, b"802,2,6\r\n") == b"802,8006\r\n"


def test_feature_configured_with_a_status_answers_it() -> None:
    data = {"parts": {"1": {"features": {"1": {"status": 8007, "items": [item("a", 0.0)]}}}}}
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        assert wire(emulator.port, start_line(), b"802,1,1\r\n", b"803,1\r\n") == [
            b"801,8100,0\r\n", b"802,8007\r\n", b"803,8102,1,0,0,0\r\n",
        ]  # fmt: skip
        assert emulator.history[-1].items == ()


def test_805_for_an_sn_not_in_history_is_8004(emu: Emulator) -> None:
    assert one(emu.port, b"805,1,nothing\r\n") == b"805,8004\r\n"
    # An SN that is only on the open task is not in the history yet.
    assert wire(emu.port, start_line(1, sn=b"OPEN"), b"805,1,OPEN\r\n") == [
        b"801,8100,0\r\n", b"805,8004\r\n",
    ]  # fmt: skip


# -- malformed and unknown -------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        (b"999,1\r\n", b"999,8002\r\n"),
        (b"806,1,1\r\n", b"806,8002\r\n"),
        (b"0\r\n", b"0,8002\r\n"),
        (b"abc,1\r\n", b"0,8002\r\n"),
        (b"12345678901,1\r\n", b"0,8002\r\n"),  # too long to echo as a code
        (b"\xff\xfe\r\n", b"0,8002\r\n"),  # not ASCII
        (b",,,\r\n", b"0,8002\r\n"),
    ],
)
def test_unknown_command_code_is_echoed_with_8002(emu: Emulator, line: bytes, reply: bytes) -> None:
    assert one(emu.port, line) == reply


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        (b"801,1,zcl,,1\r\n", b"801,8002\r\n"),  # too few fields
        (b"801,1,zcl,," + b"1," * 9 + b"1\r\n", b"801,8002\r\n"),  # too many
        (b"801,0,zcl,,1," + CUSTOMS + b"\r\n", b"801,8002\r\n"),  # part ID 0
        (b"801,100,zcl,,1," + CUSTOMS + b"\r\n", b"801,8002\r\n"),  # part ID 100
        (b"801,1,,,1," + CUSTOMS + b"\r\n", b"801,8002\r\n"),  # empty name
        (b"801,1," + b"n" * 21 + b",,1," + CUSTOMS + b"\r\n", b"801,8002\r\n"),
        (b"801,1,a-b,,1," + CUSTOMS + b"\r\n", b"801,8002\r\n"),
        (b"801,1,a,s n,1," + CUSTOMS + b"\r\n", b"801,8002\r\n"),
        (b"801,1,a," + b"s" * 31 + b",1," + CUSTOMS + b"\r\n", b"801,8002\r\n"),
        (b"801,1,a,,1,1,2,3,4,5,6,7,2147483648\r\n", b"801,8002\r\n"),
        (b"801,1,a,,1.5," + CUSTOMS + b"\r\n", b"801,8002\r\n"),
        (b"802,1,0\r\n", b"802,8002\r\n"),
        (b"802,1,1000\r\n", b"802,8002\r\n"),
        (b"802,1\r\n", b"802,8002\r\n"),
        (b"803\r\n", b"803,8002\r\n"),
        (b"803,1,1\r\n", b"803,8002\r\n"),
        (b"804,1,\r\n", b"804,8002\r\n"),  # 804 needs an SN
        (b"805,1,\r\n", b"805,8002\r\n"),
        (b"805,x,S\r\n", b"805,8002\r\n"),
    ],
)
def test_malformed_requests_are_8002(emu: Emulator, line: bytes, reply: bytes) -> None:
    assert one(emu.port, line) == reply


def test_malformed_is_answered_before_any_state_check() -> None:
    with Emulator(cell(active_project=0), host=HOST) as emulator:
        port = emulator.port
        # No project is active (8003) and part 100 does not exist (8004): 8002 wins.
        assert one(port, b"802,100,1\r\n") == b"802,8002\r\n"
        assert one(port, b"801,1,zcl,,1\r\n") == b"801,8002\r\n"
        assert one(port, b"805,1,\r\n") == b"805,8002\r\n"
    with Emulator(host=HOST) as emulator:
        # No task is open (8005), but the Index_Num is out of range.
        assert one(emulator.port, b"802,1,0\r\n") == b"802,8002\r\n"


def test_signed_and_zero_padded_integers_are_decimal(emu: Emulator) -> None:
    assert one(emu.port, b"801,+1,zcl,,-5," + CUSTOMS + b"\r\n") == b"801,8100,0\r\n"
    assert one(emu.port, b"802,01,003\r\n") == b"802,8101\r\n"


# -- 801 rules -------------------------------------------------------------------------


def test_801_while_a_task_is_open_aborts_it_into_the_history(emu: Emulator) -> None:
    assert wire(emu.port, start_line(1, b"first", b"S1"), b"802,1,1\r\n",
                start_line(1, b"second"), b"802,1,2\r\n", b"803,1\r\n") == [
        b"801,8100,0\r\n", b"802,8101\r\n", b"801,8100,0\r\n", b"802,8101\r\n",
        b"803,8102,1,0,0,0\r\n",
    ]  # fmt: skip
    aborted, finished = emu.history
    assert aborted.aborted and aborted.abort_reason == "restarted by 801"
    assert (aborted.name, aborted.sn, aborted.judge) == ("first", "S1", None)
    assert aborted.features == (1,)
    assert [i.name for i in aborted.items] == ["F1_distance", "F1_flatness"]
    assert not finished.aborted and finished.name == "second" and finished.features == (2,)
    assert finished.number == aborted.number + 1
    # An aborted task is never shown by 805.
    assert one(emu.port, b"805,1,S1\r\n") == b"805,8004\r\n"


def test_pinned_name_other_name_is_8004() -> None:
    data = {"parts": {"1": {"name": "bracket", "features": {"1": {"items": [item("a", 0.0)]}}}}}
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        assert one(emulator.port, start_line(1, b"other")) == b"801,8004\r\n"
        assert one(emulator.port, start_line(1, b"Bracket")) == b"801,8004\r\n"  # case counts
        assert emulator.open_tasks == {}
        assert one(emulator.port, start_line(1, b"bracket")) == b"801,8100,0\r\n"
        # A wrong name does not touch the open task either.
        assert one(emulator.port, start_line(1, b"other")) == b"801,8004\r\n"
        assert emulator.open_tasks[1].name == "bracket"


def test_part_restricted_to_a_project() -> None:
    data = {
        "projects": [1, 2],
        "parts": {"1": {"projects": [2], "features": {"1": {"items": [item("a", 0.0)]}}}},
    }
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        assert one(emulator.port, start_line()) == b"801,8004\r\n"
        assert one(emulator.port, b"800,1,2\r\n") == b"800,8105\r\n"
        assert one(emulator.port, start_line()) == b"801,8100,0\r\n"


def test_qc_mode_1_or_2_sets_other_values_keep(emu: Emulator) -> None:
    modes = []
    for qc in (2, 0, 7, 1, -1):
        assert wire(emu.port, start_line(qc=qc), b"803,1\r\n")[0] == b"801,8100,0\r\n"
        modes.append(emu.history[-1].qc_mode)
    assert modes == [2, 2, 2, 1, 1]


def test_continuous_mode_rounds() -> None:
    data = {"parts": {"1": {"rounds": 3, "features": {"1": {"items": [item("a", 0.0)]}}}}}
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        port = emulator.port
        answers = []
        for _ in range(4):
            answers.append(one(port, start_line()))
            assert one(port, b"803,1\r\n") == b"803,8102,1,0,0,0\r\n"
        assert answers == [b"801,8100,1\r\n", b"801,8100,1\r\n", b"801,8100,0\r\n",
                           b"801,8100,1\r\n"]  # fmt: skip
        assert [r.round for r in emulator.history] == [1, 2, 3, 1]
        # An aborted task does not use up a round: the repeated 801 is the same round.
        assert one(port, start_line()) == b"801,8100,1\r\n"  # round 2, aborted below
        assert one(port, start_line()) == b"801,8100,1\r\n"  # round 2 again
        assert emulator.open_tasks[1].round == 2


def test_continuous_mode_through_krl() -> None:
    data = {"parts": {"7": {"rounds": 2, "features": {"1": {"items": [item("a", 0.0)]}}}}}
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        session_for(emulator)
        modes = []
        for _ in range(5):  # bounded: the loop must end on round 2
            mode, status = mmkuka.MSR_Start_Measure(7, "p", "", 1)
            assert status == 8100
            assert mmkuka.MSR_Measure_Feature(7, 1) == 8101
            assert mmkuka.MSR_End_Measure(7).MSR_Status == 8102
            modes.append(mode)
            if mode == 0:
                break
        assert modes == [1, 0]


# -- 802 / 803 / 804 / 805 -------------------------------------------------------------


def test_judge_and_failed_counts_per_tolerance_band() -> None:
    items = [
        item("in", 0.0),
        item("edge", 0.05),  # exactly tol1: not beyond it
        item("b1", 0.06),  # beyond tol1
        item("b2", -0.15),  # beyond tol1 and tol2 (sign does not matter)
        item("b3", 0.25),  # beyond all three
        item("b3neg", -1.0),
    ]
    data = {"parts": {"1": {"features": {"1": {"items": items[:3]},
                                         "2": {"items": items[3:]}}}}}  # fmt: skip
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        port = emulator.port
        assert wire(port, start_line(), b"802,1,1\r\n", b"802,1,2\r\n", b"803,1\r\n")[-1] == (
            b"803,8102,0,4,3,2\r\n"
        )
        record = emulator.history[-1]
        assert [i.beyond for i in record.items] == [0, 0, 1, 2, 3, 3]
        assert record.judge == 0 and record.failed_count == (4, 3, 2)
        assert [round(i.value, 9) for i in record.items] == [1.0, 1.05, 1.06, 0.85, 1.25, 0.0]
        # Only the first feature: one item beyond tol1 -> NG.
        assert wire(port, start_line(), b"802,1,1\r\n", b"803,1\r\n")[-1] == (
            b"803,8102,0,1,0,0\r\n"
        )


def test_judge_1_when_no_item_is_beyond_tol1_and_with_no_feature(emu: Emulator) -> None:
    assert wire(emu.port, start_line(), b"803,1\r\n")[-1] == b"803,8102,1,0,0,0\r\n"
    assert emu.history[-1].items == ()


def test_measuring_a_feature_again_replaces_its_values() -> None:
    data = {"parts": {"1": {"features": {"1": {"items": [
        {"name": "r", "tol1": 1, "tol2": 2, "tol3": 3, "random": {"sigma": 1.0}}]}}}}}  # fmt: skip
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        wire(emulator.port, start_line(), b"802,1,1\r\n", b"802,1,1\r\n", b"803,1\r\n")
        record = emulator.history[-1]
        assert len(record.items) == 1 and record.features == (1,)


def test_804_sets_the_sn_later_804_overrides_and_803_stores_it(emu: Emulator) -> None:
    assert wire(emu.port, start_line(1, sn=b"FIRST"), b"804,1,second\r\n", b"804,1,ert\r\n",
                b"803,1\r\n") == [b"801,8100,0\r\n", b"804,8103\r\n", b"804,8103\r\n",
                                  b"803,8102,1,0,0,0\r\n"]  # fmt: skip
    assert emu.history[-1].sn == "ert"
    assert one(emu.port, b"805,1,ert\r\n") == b"805,8104\r\n"
    assert one(emu.port, b"805,1,FIRST\r\n") == b"805,8004\r\n"
    assert one(emu.port, b"805,1,second\r\n") == b"805,8004\r\n"


def test_805_after_empty_sn_then_804_then_803(emu: Emulator) -> None:
    # The seed's order: 801 with an empty SN, 804 "ert" on the open task, 803 stores it.
    lines = [start_line(1), b"802,1,1\r\n", b"804,1,ert\r\n", b"803,1\r\n", b"805,1,ert\r\n"]
    replies = [one(emu.port, line) for line in lines]  # one connection each, KUKA style
    assert replies == [b"801,8100,0\r\n", b"802,8101\r\n", b"804,8103\r\n",
                       b"803,8102,1,0,0,0\r\n", b"805,8104\r\n"]  # fmt: skip
    assert emu.main_view is not None and emu.main_view.sn == "ert"
    # The SN belongs to part 1: viewing it as part 2 finds nothing.
    assert one(emu.port, b"805,2,ert\r\n") == b"805,8004\r\n"


def test_805_selects_the_latest_part_with_that_sn(emu: Emulator) -> None:
    for name in (b"one", b"two"):
        wire(emu.port, start_line(1, name, b"SAME"), b"803,1\r\n")
    assert one(emu.port, b"805,1,SAME\r\n") == b"805,8104\r\n"
    assert emu.main_view is not None and emu.main_view.name == "two"


def test_state_is_keyed_by_part_id_not_by_connection(emu: Emulator) -> None:
    with socket.create_connection((HOST, emu.port), timeout=5) as a:
        a.sendall(start_line(1))
        assert a.recv(100) == b"801,8100,0\r\n"
        # Another connection sees (and closes) the same task.
        assert one(emu.port, b"803,1\r\n") == b"803,8102,1,0,0,0\r\n"
        a.sendall(b"803,1\r\n")
        assert a.recv(100) == b"803,8005\r\n"


# -- random deviations -----------------------------------------------------------------


RANDOM_CELL = {
    "seed": 5,
    "parts": {"1": {"rounds": 2, "features": {"1": {"items": [
        {"name": "r", "nominal": 3.0, "tol1": 0.1, "tol2": 0.2, "tol3": 0.3,
         "random": {"sigma": 0.1, "mean": 0.0, "seed": 9}}]}}}},
}  # fmt: skip


def _measure(data: dict[str, Any], sn: bytes, rounds: int = 1) -> list[float]:
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        for _ in range(rounds):
            wire(emulator.port, start_line(1, b"p", sn), b"802,1,1\r\n", b"803,1\r\n")
        return [r.items[0].value for r in emulator.history]


def test_random_deviation_is_reproducible() -> None:
    first = _measure(RANDOM_CELL, b"SN1", rounds=2)
    assert first == _measure(RANDOM_CELL, b"SN1", rounds=2)
    assert first[0] != first[1]  # the round is part of the seed
    assert first[0] != _measure(RANDOM_CELL, b"SN2")[0]
    assert first[0] != _measure({**RANDOM_CELL, "seed": 6}, b"SN1")[0]


def test_random_without_sn_differs_per_task_but_reruns_alike() -> None:
    data = {**RANDOM_CELL, "parts": {"1": {"features": RANDOM_CELL["parts"]["1"]["features"]}}}
    values = _measure(data, b"", rounds=3)
    assert len(set(values)) == 3
    assert values == _measure(data, b"", rounds=3)


# -- framing and connections -------------------------------------------------------------


@pytest.mark.parametrize("end", [b"\r\n", b"\r", b"\n"])
def test_every_default_request_terminator(emu: Emulator, end: bytes) -> None:
    assert one(emu.port, b"800,1,1" + end) == b"800,8105\r\n"


def test_request_split_into_single_bytes_and_pipelined_requests(emu: Emulator) -> None:
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        for byte in b"800,1,2\r\n":
            sock.sendall(bytes([byte]))
        got = b""
        while not got.endswith(b"\r\n"):
            chunk = sock.recv(100)
            assert chunk
            got += chunk
        assert got == b"800,8105\r\n"
        # Three requests in one segment, mixed terminators: three replies in order.
        sock.sendall(b"800,1,1\r800,1,3\n\x00 800,1,2 \r\n")
        want = b"800,8105\r\n800,8003\r\n800,8105\r\n"
        got = b""
        while len(got) < len(want):
            chunk = sock.recv(100)
            assert chunk
            got += chunk
        assert got == want


def test_blank_records_are_skipped(emu: Emulator) -> None:
    assert wire(emu.port, b"\r\n\r\n\n800,1,1\r\n") == [b"800,8105\r\n"]


def test_krl_persistent_session_uses_one_connection(emu: Emulator) -> None:
    session_for(emu, persistent=True)
    assert mmkuka.MSR_Start_Measure(1, "p", "", 1).MSR_Status == 8100
    for index in (1, 2, 3):
        assert mmkuka.MSR_Measure_Feature(1, index) == 8101
    assert mmkuka.MSR_End_Measure(1).MSR_Status == 8102
    mmkuka.current_session().close()
    assert len({x.conn for x in emu.exchanges}) == 1


def test_kuka_style_opens_a_connection_per_command(emu: Emulator) -> None:
    session_for(emu)
    mmkuka.MSR_Start_Measure(1, "p", "", 1)
    mmkuka.MSR_End_Measure(1)
    assert len({x.conn for x in emu.exchanges}) == 2


# -- profile override on both sides ----------------------------------------------------


def test_profile_override_applies_to_decode_and_encode(tmp_path: Path) -> None:
    text = (
        'request_terminator = "\\r"\nreply_terminator = "\\n"\n'
        "[commands.MSR_Measure_Feature]\ncode = 902\n"
        "[commands.MSR_Start_Measure]\nreply = []\n"
        'request = ["RobotID", "Piece_Name", "Piece_SN"]\n'
    )
    path = tmp_path / "profile.toml"
    path.write_text(text, encoding="utf-8")
    with Emulator(host=HOST, profile=str(path)) as emulator:
        assert wire(emulator.port, b"801,1,p,\r", b"902,1,1\r", b"802,1,1\r",
                    eol=b"\n") == [b"801,8100\n", b"902,8101\n", b"802,8002\n"]  # fmt: skip
        session_for(emulator, profile=str(path))
        assert mmkuka.MSR_Start_Measure(1, "p", "").MSR_Status == 8100
        assert mmkuka.MSR_Measure_Feature(1, 2) == 8101
        assert mmkuka.MSR_End_Measure(1).MSR_Status == 8102


def test_profile_object_is_accepted() -> None:
    profile = profile_from_mapping({"commands": {"MSR_SW_PROJ": {"success": 8199}}})
    with Emulator(host=HOST, profile=profile) as emulator:
        assert one(emulator.port, b"800,1,1\r\n") == b"800,8199\r\n"


# -- calibration wiring ----------------------------------------------------------------


def _floats(line: bytes) -> list[float]:
    return [float(v) for v in line.strip().split(b",")[3:]]


def test_701_loop_on_one_connection(emu: Emulator) -> None:
    points = emu.calibration.settings.points
    pose = b"0,0,0,0,0,0,0,0,0,0,0,0"  # X..C, A1..A6: the 14-field default
    with socket.create_connection((HOST, emu.port), timeout=5) as sock:
        stream = sock.makefile("rb")
        sock.sendall(b"701,0," + pose + b"\r\n")
        replies = [stream.readline()]
        for _ in range(len(points) + 2):  # bounded: done 1 after the last point
            if replies[-1].split(b",")[2] == b"1":
                break
            sock.sendall(b"701,1," + b",".join(replies[-1].strip().split(b",")[3:]) + b"\r\n")
            replies.append(stream.readline())
        stream.close()
    # The first reply is what a fresh driver of the same settings answers.
    args = {"State": 0, **{n: 0.0 for n in ("X", "Y", "Z", "A", "B", "C")}}
    status, outputs = CalibrationDriver(emu.calibration.settings).handle(args)
    assert replies[0] == emu.codec.encode_reply("MM_Calib", status, outputs)
    assert all(r.startswith(b"701,7101,") for r in replies)
    assert replies[-1].split(b",")[2] == b"1" and len(replies) == len(points) + 1
    assert _floats(replies[-1]) == [0.0] * 12  # back to the reported start pose
    assert emu.calibration.finished
    assert len(emu.calibration.reported) == len(points)


def test_701_that_does_not_decode_is_7001(emu: Emulator) -> None:
    assert one(emu.port, b"701,x\r\n") == b"701,7001\r\n"
    assert one(emu.port, b"701,3," + b"0," * 11 + b"0\r\n") == b"701,7001\r\n"
    assert one(emu.port, b"701,0," + b"a," * 11 + b"0\r\n") == b"701,7001\r\n"
    assert one(emu.port, b"701,0," + b"0," * 12 + b"0\r\n") == b"701,7001\r\n"  # 15 fields


def test_701_state_1_without_a_run_is_7001(emu: Emulator) -> None:
    assert one(emu.port, b"701,1," + b"0," * 11 + b"0\r\n") == b"701,7001\r\n"


def test_cell_calibration_table_is_used() -> None:
    data = {"calibration": {"count": 2, "max_failures": 0}}
    with Emulator(cell_from_mapping(data), host=HOST) as emulator:
        assert len(emulator.calibration.settings.points) == 2
        assert emulator.calibration.settings.max_failures == 0


# -- inspection ------------------------------------------------------------------------


def test_exchanges_record_requests_replies_and_times(emu: Emulator) -> None:
    wire(emu.port, b"800,1,1\r\n", b"999\r\n")
    one(emu.port, start_line())
    first, second, third = emu.exchanges
    assert (first.request, first.reply, first.routine, first.status) == (
        b"800,1,1", b"800,8105\r\n", "MSR_SW_PROJ", 8105,
    )  # fmt: skip
    assert (second.request, second.reply, second.routine, second.status) == (
        b"999", b"999,8002\r\n", None, 8002,
    )  # fmt: skip
    assert first.conn == second.conn != third.conn
    assert first.peer.startswith("127.0.0.1:") and first.fault is None
    for x in (first, second, third):
        assert x.replied_at is not None and x.received_at <= x.replied_at
    assert first.received_at <= second.received_at <= third.received_at


def test_reset_forgets_state_history_and_exchanges(emu: Emulator) -> None:
    wire(emu.port, b"800,1,2\r\n", start_line(), b"803,1\r\n", start_line())
    emu.inject("MSR_SW_PROJ", "close")
    emu.reset()
    assert emu.exchanges == [] and emu.history == [] and emu.open_tasks == {}
    assert emu.active_project == 1 and emu.faults.faults == []
    assert one(emu.port, b"800,1,1\r\n") == b"800,8105\r\n"


def test_history_record_as_dict(emu: Emulator) -> None:
    wire(emu.port, start_line(1, b"p", b"S"), b"802,1,1\r\n", b"803,1\r\n")
    data = emu.history[0].as_dict()
    assert data["sn"] == "S" and data["judge"] == 1 and data["items"][0]["feature"] == 1


# -- the cell file ---------------------------------------------------------------------


# Where the package is (a checkout, or an installed copy in CI).
BUNDLED_CELLS = Path(mmkuka.emulator.__file__).resolve().parent / "cells"


def test_example_cell_file_loads_and_runs() -> None:
    example = load_cell("example")
    assert example.source == str(BUNDLED_CELLS / "example.toml")
    assert example.name == "example-cell" and example.projects == (1, 2)
    assert example.parts[2].name == "bracket" and example.parts[2].rounds == 3
    assert example.delays == {"MSR_Measure_Feature": 0.05}
    with Emulator("example", host=HOST) as emulator:
        lines = [start_line(1), b"802,1,1\r\n", b"802,1,2\r\n", b"803,1\r\n"]
        assert wire(emulator.port, *lines)[-1] == b"803,8102,0,1,1,0\r\n"
        assert len(emulator.calibration.settings.points) == 6


def test_bundled_cells_are_named_and_a_path_is_always_a_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert bundled_cell_names() == ("built-in", "example", "teaching")
    assert load_cell("built-in") is default_cell()
    assert load_cell("teaching").name == "teaching-cell"
    # A file of the user's named like a bundled cell is reached by its path only.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "teaching.toml").write_text('name = "mine"\n', encoding="utf-8")
    (tmp_path / "teaching").write_text('name = "mine too"\n', encoding="utf-8")
    assert load_cell("teaching.toml").name == "mine"
    assert load_cell("./teaching").name == "mine too"
    assert load_cell(Path("teaching")).name == "mine too"
    assert load_cell("teaching").name == "teaching-cell"


def test_an_unknown_cell_name_lists_the_bundled_ones() -> None:
    with pytest.raises(mmkuka.ConfigError) as info:
        load_cell("teachng")
    assert str(info.value) == (
        "cell 'teachng': not a bundled cell (bundled: built-in, example, teaching); "
        "a cell file is named by its path, e.g. teachng.toml or ./teachng"
    )


BAD_CELLS = [
    ("nmae = 1", "unknown key(s) ['nmae']"),
    ("projects = []", "projects: must be a non-empty list"),
    ("projects = [1, 1]", "listed twice"),
    ("projects = [1]\nactive_project = 2", "active_project 2 is not in projects"),
    ("[parts.100]", "key '100' must be a part ID 1..99"),
    ("[parts.x]", "key 'x' must be a part ID 1..99"),
    ("[parts.1]\nname = 'a-b'", "[parts.1] name"),
    ("[parts.1]\nrounds = 0", "[parts.1] rounds: 0 must be an integer 1..1000000"),
    ("[parts.1]\nprojects = [3]", "[3] not in the cell's projects"),
    ("[parts.1]\ncolour = 1", "[parts.1]: unknown key(s) ['colour']"),
    ("[parts.1.features.0]", "feature Index_Num 1..999"),
    ("[parts.1.features.1]", "needs a non-empty 'items' array"),
    ("[[parts.1.features.1.items]]\nname = 'a'\ntol1 = 0.2\ntol2 = 0.1\ntol3 = 0.3",
     "0 < tol1 < tol2 < tol3"),
    ("[[parts.1.features.1.items]]\nname = 'a'\ntol1 = 0.1\ntol2 = 0.2",
     "missing key 'tol3'"),
    ("[[parts.1.features.1.items]]\nname = 'a'\ntol1 = 1\ntol2 = 2\ntol3 = 3\n"
     "deviation = 0.1\nrandom = {sigma = 1}", "either 'deviation' (fixed) or 'random'"),
    ("[[parts.1.features.1.items]]\nname = 'a'\ntol1 = 1\ntol2 = 2\ntol3 = 3\n"
     "random = {sigma = -1}", "random.sigma: -1.0 must be >= 0"),
    ("[[parts.1.features.1.items]]\nname = 'a'\ntol1 = 1\ntol2 = 2\ntol3 = 3\n"
     "[[parts.1.features.1.items]]\nname = 'a'\ntol1 = 1\ntol2 = 2\ntol3 = 3",
     "item names must be unique"),
    ("[delays]\nMSR_Nothing = 1", "[delays] MSR_Nothing: not a KRL routine"),
    ("[delays]\nMSR_SW_PROJ = -1", "must be seconds"),
    ("[[faults]]\nfault = 'explode'", "Fault kind 'explode' is unknown"),
    ("[[faults]]\ncommand = 'MSR_SW_PROJ'", "missing key 'fault'"),
    ("[[faults]]\nfault = 'delay'\nseconds = 'x'", "faults[0]"),
    ("[[faults]]\nfault = 'garbage'\ndata = '\u0100'", "faults[0] data"),
    ("name = ", "invalid TOML"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "message"), BAD_CELLS)
def test_bad_cell_files_name_file_key_and_problem(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad_cell.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(mmkuka.ConfigError) as info:
        load_cell(path)
    assert str(path) in str(info.value)
    assert message in str(info.value)


def test_bad_calibration_table_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text("[calibration]\npoints_per_ring = 3\n", encoding="utf-8")
    with pytest.raises(mmkuka.ConfigError, match=r"cell\.toml: \[calibration\]"):
        Emulator(path)


def test_missing_and_oversize_cell_files(tmp_path: Path) -> None:
    with pytest.raises(mmkuka.ConfigError, match="cannot read cell file"):
        load_cell(tmp_path / "nope.toml")
    big = tmp_path / "big.toml"
    big.write_bytes(b"#" * (4 * 1024 * 1024 + 1))
    with pytest.raises(mmkuka.ConfigError, match="larger than"):
        load_cell(big)


def test_emulator_argument_checks() -> None:
    with pytest.raises(ValueError, match="port"):
        Emulator(port=70000)
    with pytest.raises(ValueError, match="idle_timeout"):
        Emulator(idle_timeout=0)
