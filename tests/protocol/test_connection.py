"""The sans-IO connection, in memory: a robot-side and a server-side Connection fed each
other's bytes (split at every byte boundary), no sockets, no clocks, no threads."""

from __future__ import annotations

import pytest

from mmkuka import InvalidArgument, LocalProtocolError, RemoteProtocolError, RequestError
from mmkuka.protocol import (
    DEFAULT_PROFILE,
    NEED_DATA,
    Connection,
    ConnectionClosed,
    Refusal,
    Reply,
    Request,
    Role,
    WireCodec,
    default_codec,
    profile_from_mapping,
)

CYCLE: list[tuple[str, dict[str, object], int, dict[str, object]]] = [
    ("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 2}, 8105, {}),
    (
        "MSR_Start_Measure",
        {
            "RobotID": 1,
            "Piece_Name": "zcl",
            "Piece_SN": "ABC",
            "Qc_Mode": 2,
            **{f"Custom_int{i}": 10 * i for i in range(1, 9)},
        },
        8100,
        {"MSR_Continuous_Mode": 1},
    ),
    ("MSR_Measure_Feature", {"RobotID": 1, "Index_Num": 7}, 8101, {}),
    (
        "MSR_End_Measure",
        {"Robot_ID": 1},
        8102,
        {"Judge": 0, "Failed_Count1": 1, "Failed_Count2": 2, "Failed_Count3": 3},
    ),
    ("MSR_View_Piece_Data", {"Robot_Id": 1, "Piece_Sn": "ABC"}, 8004, {}),
]


def events(conn: Connection) -> list[object]:
    """Every event available now, up to NEED_DATA (bounded)."""
    out: list[object] = []
    for _ in range(100):
        event = conn.next_event()
        if event is NEED_DATA:
            return out
        out.append(event)
        if isinstance(event, ConnectionClosed):
            return out
    raise AssertionError("more than 100 events from one feed")


def feed_split(conn: Connection, data: bytes, cut: int) -> list[object]:
    out: list[object] = []
    for part in (data[:cut], data[cut:]):
        if part:  # b"" would mean "the peer closed"
            conn.receive_data(part)
            out += events(conn)
    return out


def as_received(data: bytes, cut: int) -> bytes:
    """The record's raw bytes: all of them, but when CR LF arrives split, the CR ends
    the record (CR alone is an end string) and the LF comes after it."""
    return data[:-1] if cut == len(data) - 1 and data.endswith(b"\r\n") else data


@pytest.mark.parametrize(("routine", "args", "status", "outputs"), CYCLE,
                         ids=[c[0] for c in CYCLE])  # fmt: skip
def test_a_round_trip_split_at_every_byte(
    routine: str, args: dict[str, object], status: int, outputs: dict[str, object]
) -> None:
    probe = Connection(Role.ROBOT)
    request_bytes = probe.send(probe.request(routine, args))
    codec = default_codec()
    reply_bytes = codec.encode_reply(routine, status, outputs)
    for cut in range(len(request_bytes) + 1):
        robot, server = Connection(Role.ROBOT), Connection(Role.SERVER)
        assert robot.send(robot.request(routine, args)) == request_bytes
        assert robot.outstanding == routine and not robot.reusable
        (request,) = feed_split(server, request_bytes, cut)
        assert isinstance(request, Request) and request.routine == routine
        assert request.raw == as_received(request_bytes, cut)
        assert {n: request.args[n] for n in args} == args
        for reply_cut in range(len(reply_bytes) + 1):
            robot2 = Connection(Role.ROBOT)
            robot2.send(robot2.request(routine, args))
            sent = server.send(Reply(routine, request.code, status, outputs, status == 0))
            assert sent == reply_bytes
            (reply,) = feed_split(robot2, sent, reply_cut)
            assert isinstance(reply, Reply)
            assert (reply.routine, reply.status) == (routine, status)
            assert reply.raw == as_received(reply_bytes, reply_cut)
            if reply.ok:
                assert {n: reply.outputs[n] for n in outputs} == outputs
            assert robot2.reusable and robot2.outstanding is None


def test_one_byte_at_a_time_with_nul_padding_and_split_crlf() -> None:
    robot = Connection(Role.ROBOT)
    robot.send(robot.request("MSR_Measure_Feature", {"RobotID": 1, "Index_Num": 1}))
    stream = b"\x00\x00802,8101\r\n"
    seen: list[object] = []
    for byte in stream:
        robot.receive_data(bytes([byte]))
        seen += events(robot)
    # CR alone is an end string: the reply ends at the CR; the LF that follows is
    # part of no record and is dropped, so the connection stays reusable.
    assert len(seen) == 1 and isinstance(seen[0], Reply)
    assert seen[0].raw == stream[:-1] and seen[0].ok
    assert robot.reusable and robot.pending == 0


def test_server_takes_pipelined_requests_and_keeps_going_after_a_bad_one() -> None:
    server = Connection(Role.SERVER)
    server.receive_data(b"802,1,1\r\n802,1,0\r\n999,1\r\n803,1\r\n")
    first = server.next_event()
    assert isinstance(first, Request) and first.args["Index_Num"] == 1
    with pytest.raises(RequestError) as bad:
        server.next_event()
    assert (bad.value.echo, bad.value.status) == ("802", 8002)
    assert bad.value.routine == "MSR_Measure_Feature"
    assert bad.value.raw == b"802,1,0\r\n"
    assert server.send(Refusal(bad.value.echo, bad.value.status)) == b"802,8002\r\n"
    with pytest.raises(RequestError) as unknown:
        server.next_event()
    assert (unknown.value.echo, unknown.value.routine) == ("999", None)
    last = server.next_event()
    assert isinstance(last, Request) and last.routine == "MSR_End_Measure"
    assert server.next_event() is NEED_DATA
    server.receive_data(b"")
    assert isinstance(server.next_event(), ConnectionClosed)


def test_a_non_numeric_head_is_echoed_as_0() -> None:
    server = Connection(Role.SERVER)
    server.receive_data(b"HELLO,1\r\n")
    with pytest.raises(RequestError) as bad:
        server.next_event()
    assert server.send(Refusal(bad.value.echo, bad.value.status)) == b"0,8002\r\n"


def test_robot_refuses_a_second_request_while_one_is_outstanding() -> None:
    robot = Connection(Role.ROBOT)
    robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))
    with pytest.raises(LocalProtocolError, match="still unanswered"):
        robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))


def test_invalid_arguments_are_refused_before_any_byte() -> None:
    robot = Connection(Role.ROBOT)
    with pytest.raises(InvalidArgument):
        robot.request("MSR_Measure_Feature", {"RobotID": 100, "Index_Num": 1})
    assert robot.outstanding is None and robot.reusable


def test_bytes_before_the_request_make_the_send_fail_and_nothing_goes_out() -> None:
    robot = Connection(Role.ROBOT)
    robot.receive_data(b"803,8102,0,5,5,5\r\n")  # a banner, or a stale reply
    with pytest.raises(RemoteProtocolError, match="before any request was sent") as error:
        robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))
    assert error.value.raw == b"803,8102,0,5,5,5\r\n"
    assert not robot.reusable


@pytest.mark.parametrize(
    ("reply", "why"),
    [
        (b"803,-99\r\n", "robot-side only"),
        (b"803,8100\r\n", "the success code of MSR_Start_Measure"),
        (b"802,8102,1,0,0,0\r\n", "echoes command '802'"),
        (b"803,8102,1,0\r\n", "carries 2 output field"),
    ],
)
def test_replies_the_robot_must_not_believe(reply: bytes, why: str) -> None:
    robot = Connection(Role.ROBOT)
    robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))
    robot.receive_data(reply)
    with pytest.raises(RemoteProtocolError, match=why) as error:
        robot.next_event()
    assert error.value.raw == reply and not robot.reusable


def test_an_unknown_error_status_is_passed_through() -> None:
    robot = Connection(Role.ROBOT)
    robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))
    robot.receive_data(b"803,8999\r\n")
    reply = robot.next_event()
    assert isinstance(reply, Reply) and (reply.status, reply.ok) == (8999, False)
    assert reply.outputs["Judge"] == 0


def test_a_second_reply_makes_the_connection_unusable_for_the_next_request() -> None:
    robot = Connection(Role.ROBOT)
    robot.send(robot.request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1}))
    robot.receive_data(b"800,8105\r\n800,8105\r\n")
    assert isinstance(robot.next_event(), Reply)
    assert not robot.reusable and robot.pending == len(b"800,8105\r\n")
    with pytest.raises(RemoteProtocolError, match="no request outstanding"):
        robot.next_event()


def test_peer_closing_mid_record_and_over_the_limit_are_partial_remote_errors() -> None:
    robot = Connection(Role.ROBOT, limit=16)
    robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))
    robot.receive_data(b"803,8102,1")
    assert robot.next_event() is NEED_DATA
    robot.receive_data(b"")
    with pytest.raises(RemoteProtocolError, match="middle of a record") as cut:
        robot.next_event()
    assert cut.value.partial and cut.value.raw == b"803,8102,1"
    big = Connection(Role.ROBOT, limit=16)
    big.send(big.request("MSR_End_Measure", {"Robot_ID": 1}))
    with pytest.raises(RemoteProtocolError, match="BUFFSIZE limit 16") as over:
        big.receive_data(b"8" * 17)
    assert over.value.partial and over.value.raw == b"8" * 17 and not big.reusable


def test_clean_close_after_the_reply() -> None:
    robot = Connection(Role.ROBOT)
    robot.send(robot.request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1}))
    robot.receive_data(b"800,8105\r\n")
    robot.receive_data(b"")
    assert [type(e) for e in events(robot)] == [Reply, ConnectionClosed]
    assert robot.closed and not robot.reusable


def test_a_relay_decodes_pipelined_replies_in_order_and_unknown_ones_by_code() -> None:
    relay = Connection(Role.ROBOT, relay=True)
    relay.expect("MSR_Measure_Feature")
    relay.expect(None)  # a request that did not decode
    relay.receive_data(b"802,8101\r\n803,8102,1,0,0,0\r\n")
    first, second = events(relay)
    assert isinstance(first, Reply) and first.routine == "MSR_Measure_Feature"
    assert isinstance(second, Reply) and second.routine == "MSR_End_Measure"
    with pytest.raises(LocalProtocolError):
        Connection(Role.ROBOT).expect("MSR_SW_PROJ")


def test_a_profile_changes_both_sides_alike() -> None:
    profile = profile_from_mapping(
        {"request_terminator": "\r", "reply_terminator": "\n",
         "commands": {"MSR_End_Measure": {"reply": ["Failed_Count3", "Judge"]}}}
    )  # fmt: skip
    robot = Connection(Role.ROBOT, profile, eos=(b"\n",))
    server = Connection(Role.SERVER, profile, eos=(b"\r",))
    data = robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 4}))
    assert data == b"803,4\r"
    server.receive_data(data)
    request = server.next_event()
    assert isinstance(request, Request)
    sent = server.send(Reply("MSR_End_Measure", 803, 8102, {"Judge": 1, "Failed_Count3": 9}, True))
    assert sent == b"803,8102,9,1\n"
    robot.receive_data(sent)
    reply = robot.next_event()
    assert isinstance(reply, Reply)
    assert (reply.outputs["Judge"], reply.outputs["Failed_Count3"]) == (1, 9)


def test_roles_refuse_the_other_sides_events() -> None:
    server = Connection(Role.SERVER)
    with pytest.raises(LocalProtocolError):
        server.send(default_codec().request("MSR_SW_PROJ", {"Robot_Id": 1, "Job": 1}))
    robot = Connection(Role.ROBOT)
    with pytest.raises(LocalProtocolError):
        robot.send(Refusal("800", 8002))


def _outcome(step: object) -> object:
    """An event or an error, as something to compare."""
    if isinstance(step, Reply):
        return ("reply", step.routine, step.status, dict(step.outputs), step.raw)
    if isinstance(step, Exception):
        return (type(step).__name__, str(step), getattr(step, "raw", None))
    return step


def _drive(conn: Connection, chunks: list[bytes], combined: bool) -> list[object]:
    """Feed ``chunks`` one at a time; every event (or the first error) after each."""
    out: list[object] = []
    for chunk in chunks:
        try:
            if combined:
                first = conn.receive(chunk)
                if first is NEED_DATA:
                    continue
                out.append(_outcome(first))
                if isinstance(first, ConnectionClosed):
                    continue
            else:
                conn.receive_data(chunk)
            for _ in range(10):  # bounded: a stream here holds at most two records
                event = conn.next_event()
                if event is NEED_DATA:
                    break
                out.append(_outcome(event))
                if isinstance(event, ConnectionClosed):
                    break
        except (RemoteProtocolError, RequestError) as exc:
            out.append(_outcome(exc))
            break
    return [*out, ("state", conn.reusable, conn.pending, conn.has_record(), conn.closed)]


RECEIVED = [
    b"803,8102,1,2,3,4\r\n",
    b"\x00\x00803,8102,1,2,3,4\x00\r\n",
    b"\r\n803,8102,1,2,3,4\r\n",  # a blank record first
    b"803,8102,1,2,3,4\r\n803,8102,1,2,3,4\r\n",  # an extra reply
    b"803,8102,1,2,3,4\r",  # CR alone ends it
    b"803,8102,1,0\r\n",  # too few outputs
    b"802,8101\r\n",  # another command's echo
    b"803,81\xff2\r\n",  # not ASCII
    b"803," + b"8" * 40 + b"\r\n",  # over the limit
    b"803,8102,1,2",  # unfinished, then closed
]


@pytest.mark.parametrize("stream", RECEIVED, ids=range(len(RECEIVED)))
def test_receive_is_receive_data_then_next_event(stream: bytes) -> None:
    """The one-step receive() gives what the two steps give, split at every byte, with
    and without the peer closing after the stream."""
    for cut in range(len(stream) + 1):
        for close in (False, True):
            chunks = [part for part in (stream[:cut], stream[cut:]) if part]
            if close:
                chunks.append(b"")
            seen = []
            for combined in (True, False):
                robot = Connection(Role.ROBOT, limit=32)
                robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))
                seen.append(_drive(robot, chunks, combined))
            assert seen[0] == seen[1], (cut, close)


REQUESTS = [  # each with what it gives as one chunk, the peer then closing
    (b"802,1,2\r\n", ["request", "closed"]),
    (b"\x00\x00802,1,2\x00\r\n", ["request", "closed"]),
    (b"\r\n802,1,2\r\n", ["request", "closed"]),  # a blank record first
    (b"802,1,2\r\n803,1\r\n", ["request", "request", "closed"]),  # pipelined
    (b"802,1,2\r", ["request", "closed"]),  # CR alone ends it
    (b"802,1\r\n803,1\r\n", ["RequestError", "request", "closed"]),  # too few arguments
    (b"999,1\r\n", ["RequestError", "closed"]),  # an unknown command
    (b"802,1\xff,2\r\n", ["RequestError", "closed"]),  # not ASCII
    (b"802," + b"1" * 40 + b"\r\n", ["RemoteProtocolError"]),  # over the limit
    (b"802,1,2", ["RemoteProtocolError"]),  # unfinished, then closed
]


def _server_outcome(step: object) -> object:
    if isinstance(step, Request):
        return ("request", step.routine, dict(step.args), step.raw)
    if isinstance(step, ConnectionClosed):
        return ("closed",)
    return _outcome(step)


def _serve(conn: Connection, chunks: list[bytes], combined: bool) -> list[object]:
    """As _drive, for the server role: a refused request does not end the stream."""
    out: list[object] = []

    def step(first: bool, chunk: bytes) -> object:
        try:
            return conn.receive(chunk) if first else conn.next_event()
        except RequestError as exc:
            return _server_outcome(exc)

    try:
        for chunk in chunks:
            if not combined:
                conn.receive_data(chunk)
            for turn in range(10):  # bounded: a stream here holds at most two records
                event = step(combined and turn == 0, chunk)
                if event is NEED_DATA:
                    break
                out.append(_server_outcome(event))
                if isinstance(event, ConnectionClosed):
                    break
                if isinstance(event, Request):  # noted as asked, answered once
                    out.append(("outstanding", conn.outstanding))
                    conn.send(Reply(event.routine, 0, 8101, {}, True, b"x\r\n"))
    except RemoteProtocolError as exc:
        out.append(_outcome(exc))
    return [*out, ("state", conn.pending, conn.has_record(), conn.closed, conn.outstanding)]


class _Remembering(WireCodec):
    """A codec that remembers the requests it decoded (as a server that sees the same
    lines again may): receive() then takes a line seen before from it."""

    def __init__(self) -> None:
        super().__init__(DEFAULT_PROFILE)
        self.decoded: dict[bytes, Request] = {}
        self.recalled = 0

    def recall(self, raw: bytes) -> Request | None:
        known = self.decoded.get(raw)
        self.recalled += known is not None
        return known

    def decode_request(self, record: bytes, raw: bytes = b"") -> Request:
        request = super().decode_request(record, raw)
        if raw:
            self.decoded[raw] = request
        return request


@pytest.mark.parametrize(("stream", "kinds"), REQUESTS, ids=range(len(REQUESTS)))
def test_server_receive_is_receive_data_then_next_event(stream: bytes, kinds: list[str]) -> None:
    """The same, on the server side: requests, refusals and pipelined records; and with
    a codec that remembers, after every line of the stream was seen once."""
    whole = _serve(Connection(Role.SERVER, limit=32), [stream, b""], combined=True)
    assert [x[0] for x in whole[:-1] if x[0] != "outstanding"] == kinds  # type: ignore[index]
    remembering = _Remembering()  # every line of every stream seen once
    for seen_before, _ in REQUESTS:
        _serve(Connection(Role.SERVER, remembering, limit=32), [seen_before], combined=False)
    for codec in (DEFAULT_PROFILE, remembering):
        for cut in range(len(stream) + 1):
            for close in (False, True):
                chunks = [part for part in (stream[:cut], stream[cut:]) if part]
                if close:
                    chunks.append(b"")
                seen = [
                    _serve(Connection(Role.SERVER, codec, limit=32), chunks, c)
                    for c in (True, False)
                ]
                assert seen[0] == seen[1], (codec, cut, close)
    # A chunk that is a whole line seen before is recalled, not framed again.
    assert (remembering.recalled > 0) == ("request" in kinds)


def test_receive_on_the_server_side_and_before_any_request() -> None:
    """receive() also serves the other cases (the two-step path, one call)."""
    server = Connection(Role.SERVER)
    request = server.receive(b"802,1,2\r\n")
    assert isinstance(request, Request) and request.routine == "MSR_Measure_Feature"
    robot = Connection(Role.ROBOT)
    with pytest.raises(RemoteProtocolError, match="before any request was sent"):
        robot.receive(b"803,8102,0,5,5,5\r\n")  # unasked: it cannot be a reply
    with pytest.raises(LocalProtocolError, match="closed or failed"):
        robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))


def test_reset_connection_behaves_as_a_new_one() -> None:
    """reset() after any end (closed mid-record, failed, answered) gives the behaviour of
    a new object, both roles: the same events for the same streams."""
    used_server = Connection(Role.SERVER, limit=32)
    used_robot = Connection(Role.ROBOT, limit=32)
    for (stream, _), received in zip(REQUESTS, RECEIVED, strict=True):
        # Leave each in a messy state: bytes held, mid-record close, a failure.
        _serve(used_server, [b"802,1,2\r\n803,", stream[:5], b""], combined=True)
        used_robot.send(used_robot.request("MSR_End_Measure", {"Robot_ID": 1}))
        _drive(used_robot, [received[:7]], combined=False)
        used_server.reset()
        used_robot.reset()
        chunks = [stream[:4], stream[4:], b""]
        assert _serve(used_server, chunks, True) == _serve(
            Connection(Role.SERVER, limit=32), chunks, True
        )
        fresh = Connection(Role.ROBOT, limit=32)
        for robot in (used_robot, fresh):
            robot.send(robot.request("MSR_End_Measure", {"Robot_ID": 1}))
        assert _drive(used_robot, [received, b""], True) == _drive(fresh, [received, b""], True)
        used_server.reset()
        used_robot.reset()
