"""Arguments no rule foresaw (issue 17 item 8): always an InvalidArgument, never another type.

An integer of 5,000 digits cannot even be turned into text under Python's default
int-to-str limit, so a message that quoted it would raise ValueError from inside the
error; a float-range overflow (10**400) would raise OverflowError.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest

from mmkuka import FailedCount, InvalidArgument, KrlSession

MakeSession = Callable[..., KrlSession]
HUGE = 10**5000
PORT_NOBODY_LISTENS_ON = 1  # nothing is ever sent: the arguments are refused first


@pytest.mark.parametrize("value", [HUGE, -HUGE], ids=["huge", "minus-huge"])
def test_a_huge_integer_is_refused_with_a_short_message(
    make_session: MakeSession, value: int
) -> None:
    session = make_session(PORT_NOBODY_LISTENS_ON)
    with pytest.raises(InvalidArgument) as excinfo:
        session.MSR_Measure_Feature(1, value)
    message = str(excinfo.value)
    assert excinfo.value.parameter == "MSR_Measure_Feature.Index_Num"
    assert "int of about 5001 digits" in message and len(message) < 200
    assert "integer 1..999" in message
    repr(excinfo.value)  # and its repr works too


def test_ext_beyond_float_range_is_an_invalid_argument(make_session: MakeSession) -> None:
    session = make_session(PORT_NOBODY_LISTENS_ON)
    for ext in (10**400, float("inf"), float("nan")):
        with pytest.raises(InvalidArgument) as excinfo:
            session.MM_Calib(2, 1, 0, ext)
        assert excinfo.value.parameter == "Ext"
        assert "finite number" in str(excinfo.value)


def test_wait_time_beyond_float_range_is_an_invalid_argument(make_session: MakeSession) -> None:
    session = make_session(PORT_NOBODY_LISTENS_ON)
    with pytest.raises(InvalidArgument, match="Wait_time"):
        session.MM_Calib(2, 1, 10**400, 0)


def test_failed_count_is_a_full_sequence_with_krl_indexes() -> None:
    counts = FailedCount([4, 0, 5])
    assert (counts[1], counts[2], counts[3]) == (4, 0, 5)
    assert list(reversed(counts)) == [5, 0, 4]
    assert 5 in counts and 7 not in counts
    assert counts.index(5) == 3 and counts.index(4) == 1  # KRL index of the count
    assert counts.count(0) == 1 and len(counts) == 3
    assert counts == (4, 0, 5) and counts == [4, 0, 5]
    with pytest.raises(ValueError, match="7 is not in"):
        counts.index(7)
    with pytest.raises(IndexError, match=r"KRL indexes it 1\.\.3"):
        counts[0]
