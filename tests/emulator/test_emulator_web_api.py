"""The web view's JSON API and event stream, without a browser (issue 14).

Every control endpoint with good and bad input (a bad one gets a 4xx with a message
and changes nothing), the origin, host and token rules, the event stream (updates,
805's view switch, a page that never reads), the CLI flag and the missing extra.
All on 127.0.0.1, port 0; every wait is bounded.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("aiohttp", reason="the web view needs the web extra (aiohttp)")

from webutil import SseReader, api

import mmkuka
from mmkuka._errors import MissingDependency
from mmkuka.emulator import FAULT_KINDS, Emulator
from mmkuka.emulator._faults import FAULT_OPTIONS
from mmkuka.emulator._web import parse_web_address

HOST = "127.0.0.1"
WEB = Path(mmkuka.__file__).parent / "emulator" / "web"


@pytest.fixture
def emu() -> Iterator[Emulator]:
    with Emulator(web=(HOST, 0)) as made:
        yield made


def krl(emu: Emulator) -> Any:
    return mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host=HOST, port=emu.port, install=False)


def web_port(emu: Emulator) -> int:
    assert emu.web is not None
    return emu.web.port


def faults(emu: Emulator) -> list[dict[str, Any]]:
    status, body = api(web_port(emu), "GET", "/api/faults")
    assert status == 200
    return list(body["faults"])


# -- reading ----------------------------------------------------------------------------


def test_state_has_the_cell_and_the_live_state(emu: Emulator) -> None:
    session = krl(emu)
    assert session.MSR_Start_Measure(1, "zcl", "ABC", 2, 10, 20, 30, 40, 50, 60, 70, 80)[1] == 8100
    assert session.MSR_Measure_Feature(1, 1) == 8101
    status, state = api(web_port(emu), "GET", "/api/state")
    assert status == 200
    assert state["cell"]["projects"] == [1, 2]
    assert [p["part_id"] for p in state["cell"]["parts"]] == [1, 2]
    assert state["state"]["active_project"] == 1
    task = state["state"]["open_tasks"]["1"]
    assert (task["name"], task["sn"], task["qc_mode"]) == ("zcl", "ABC", 2)
    assert task["customs"] == [10, 20, 30, 40, 50, 60, 70, 80]
    assert task["continuous_mode"] == 0 and task["features"] == [1]
    assert {k for k in state["fault_kinds"]} == set(FAULT_KINDS)
    assert state["server"]["tcp"] == f"{HOST}:{emu.port}"
    assert state["server"]["token_required"] is False


def test_log_and_counters_decode_both_directions(emu: Emulator) -> None:
    session = krl(emu)
    assert session.MSR_Measure_Feature(1, 1) == 8005
    deadline = time.monotonic() + 5
    log: list[dict[str, Any]] = []
    while time.monotonic() < deadline and not log:  # counted at the next tick
        log = api(web_port(emu), "GET", "/api/log")[1]["log"]
        time.sleep(0.05)
    (entry,) = log
    assert entry["request"] == "802,1,1"
    assert entry["request_text"] == "MSR_Measure_Feature RobotID=1 Index_Num=1"
    assert entry["reply"] == "802,8005\\r\\n"
    assert entry["status"] == 8005 and entry["ok"] is False
    assert "8005 ERROR (measurement task not started)" in entry["reply_text"]
    counters = api(web_port(emu), "GET", "/api/state")[1]["counters"]
    assert counters == {"by_command": {"MSR_Measure_Feature": {"8005": 1}}, "total": 1}
    assert api(web_port(emu), "GET", "/api/log?limit=0")[1] == {"log": []}
    status, body = api(web_port(emu), "GET", "/api/log?limit=-1")
    assert status == 400 and "limit" in body["error"]


def test_parts_search_by_sn(emu: Emulator) -> None:
    session = krl(emu)
    for sn in ("ABC1", "ABC2", "XYZ"):
        session.MSR_Start_Measure(1, "p", sn, 1)
        session.MSR_Measure_Feature(1, 1)
        session.MSR_End_Measure(1)
    port = web_port(emu)
    found = api(port, "GET", "/api/parts?sn=abc")[1]["parts"]
    assert [r["sn"] for r in found] == ["ABC2", "ABC1"]  # any case, newest first
    assert found[0]["items"][0]["name"] == "F1_distance"
    assert api(port, "GET", "/api/parts?sn=XYZ&part=2")[1]["parts"] == []
    for query in ("sn=a,b", "sn=" + "A" * 31, "part=abc", "part=100", "limit=0"):
        status, body = api(port, "GET", f"/api/parts?{query}")
        assert status == 400, query
        assert body["error"], query


# -- faults -------------------------------------------------------------------------------


def test_fault_by_code_applies_to_the_next_request_for_count_times(emu: Emulator) -> None:
    port = web_port(emu)
    session = krl(emu)
    session.MSR_Start_Measure(1, "p", "S", 1)
    status, body = api(
        port, "POST", "/api/faults", {"fault": "status", "command": 802, "count": 2, "status": 8006}
    )
    assert status == 201, body
    assert body["faults"][0]["left"] == 2
    assert session.MSR_Measure_Feature(1, 1) == 8006
    assert faults(emu)[0]["fired"] == 1
    assert session.MSR_Measure_Feature(1, 1) == 8006
    assert session.MSR_Measure_Feature(1, 1) == 8101  # count used up
    assert faults(emu) == []


def test_a_communication_fault_gives_minus_99(emu: Emulator) -> None:
    status, _ = api(
        web_port(emu),
        "POST",
        "/api/faults",
        {"fault": "close", "command": "MSR_SW_PROJ", "count": 1},
    )
    assert status == 201
    session = krl(emu)
    assert session.MSR_SW_PROJ(1, 2) == -99
    assert session.MSR_SW_PROJ(1, 2) == 8105


@pytest.mark.parametrize("kind", FAULT_KINDS)
def test_every_kind_the_cell_file_can_set_is_accepted(emu: Emulator, kind: str) -> None:
    values = {"seconds": 0.5, "chunk": 2, "pause": 0.01, "data": "\u00ffxx\r\n", "echo": "999",
              "size": 5, "status": 8021}  # fmt: skip
    body = {"fault": kind, "command": "MSR_End_Measure", "part": 1, "count": 3, "after": 1,
            "process": True} | {name: values[name] for name in FAULT_OPTIONS[kind]}  # fmt: skip
    status, answer = api(web_port(emu), "POST", "/api/faults", body)
    assert status == 201, answer
    (armed,) = answer["faults"]
    assert (armed["fault"], armed["command"], armed["code"]) == (kind, "MSR_End_Measure", 803)
    assert (armed["part"], armed["count"], armed["after"], armed["process"]) == (1, 3, 1, True)
    assert armed["options"] == {name: values[name] for name in FAULT_OPTIONS[kind]}
    assert emu.faults.faults[0].kind == kind


def test_fault_options_name_every_kind() -> None:
    assert set(FAULT_OPTIONS) == set(FAULT_KINDS)


BAD_FAULTS: list[tuple[Any, int, str]] = [
    ({}, 400, "give a fault"),
    ({"fault": "melt"}, 400, "Fault kind 'melt' is unknown"),
    ({"command": 802}, 400, "missing key 'fault'"),
    ({"fault": "status", "command": 999}, 400, "neither a KRL routine nor a command code"),
    ({"fault": "status", "command": "MSR_Fly"}, 400, "not a KRL routine"),
    ({"fault": "status", "command": True}, 400, "neither a KRL routine nor a command code"),
    ({"fault": "status", "count": 0}, 400, "count=0"),
    ({"fault": "status", "part": 100}, 400, "part=100"),
    ({"fault": "delay", "seconds": -1}, 400, "seconds"),
    ({"fault": "garbage", "data": "\u20ac"}, 400, "U+0000..U+00FF"),
    ({"fault": "status", "process": "yes"}, 400, "true or false"),
    ({"fault": "status", "colour": "red"}, 400, "unknown key(s) ['colour']"),
    (["status"], 400, "must be a JSON object"),
]


@pytest.mark.parametrize(("body", "code", "message"), BAD_FAULTS)
def test_bad_fault_is_refused_and_changes_nothing(
    emu: Emulator, body: Any, code: int, message: str
) -> None:
    status, answer = api(web_port(emu), "POST", "/api/faults", body)
    assert status == code, answer
    assert message in answer["error"]
    assert faults(emu) == [] and emu.faults.faults == []


@pytest.mark.parametrize(
    ("raw", "headers", "code", "message"),
    [
        (b"{not json", {"Content-Type": "application/json"}, 400, "not valid JSON"),
        (b'{"fault": "status"}', {"Content-Type": "text/plain"}, 415, "must be JSON"),
        (b" " * 70_000 + b"{}", {"Content-Type": "application/json"}, 413, "over 65536 bytes"),
    ],
)
def test_body_that_is_not_json_is_refused(
    emu: Emulator, raw: bytes, headers: dict[str, str], code: int, message: str
) -> None:
    status, answer = api(web_port(emu), "POST", "/api/faults", raw=raw, headers=headers)
    assert status == code, answer
    assert message in answer["error"]
    assert emu.faults.faults == []


def test_clear_and_remove_faults(emu: Emulator) -> None:
    port = web_port(emu)
    for kind in ("no_reply", "close", "delay"):
        assert api(port, "POST", "/api/faults", {"fault": kind, "command": 805})[0] == 201
    status, body = api(port, "DELETE", "/api/faults/1")
    assert status == 200 and "close" in body["removed"]
    assert [f["fault"] for f in faults(emu)] == ["no_reply", "delay"]
    for index in ("2", "x", "-1"):
        status, body = api(port, "DELETE", f"/api/faults/{index}")
        assert status == 404 and "2 armed" in body["error"], index
    assert len(emu.faults.faults) == 2
    assert api(port, "DELETE", "/api/faults") == (200, {"faults": []})
    assert emu.faults.faults == []


# -- project, tasks, reset ----------------------------------------------------------------


def test_project_switch_goes_through_the_state_machine(emu: Emulator) -> None:
    session = krl(emu)
    session.MSR_Start_Measure(1, "p", "OPEN", 1)
    status, body = api(web_port(emu), "POST", "/api/project", {"project": 2})
    assert status == 200, body
    assert body == {"status": 8105, "active_project": 2, "aborted_parts": [1]}
    assert emu.active_project == 2
    (record,) = emu.history
    assert record.aborted and record.abort_reason == "project switched"  # as an 800 does
    assert session.MSR_Measure_Feature(1, 1) == 8005  # the next request sees it


@pytest.mark.parametrize(
    ("body", "code", "message"),
    [
        ({"project": 7}, 409, "project 7 is not in the cell's projects [1, 2]"),
        ({"project": "2"}, 400, "project='2' must be an integer"),
        ({"project": True}, 400, "project=True must be an integer"),
        ({"project": 0}, 400, "must be an integer 1.."),
        ({}, 400, "give the project"),
        ({"project": 2, "job": 2}, 400, "unknown key(s) ['job']"),
    ],
)
def test_bad_project_changes_nothing(emu: Emulator, body: Any, code: int, message: str) -> None:
    krl(emu).MSR_Start_Measure(1, "p", "OPEN", 1)
    status, answer = api(web_port(emu), "POST", "/api/project", body)
    assert status == code, answer
    assert message in answer["error"]
    assert emu.active_project == 1 and 1 in emu.open_tasks and emu.history == []


def test_abort_open_tasks(emu: Emulator) -> None:
    session = krl(emu)
    session.MSR_Start_Measure(1, "p", "A", 1)
    session.MSR_Start_Measure(2, "p", "B", 1)
    port = web_port(emu)
    status, body = api(port, "POST", "/api/tasks/abort", {"part": 7})
    assert status == 400 and "part=7 is not in the cell" in body["error"]
    assert set(emu.open_tasks) == {1, 2}
    status, body = api(port, "POST", "/api/tasks/abort", {"part": 2})
    assert status == 200 and [r["sn"] for r in body["aborted"]] == ["B"]
    assert set(emu.open_tasks) == {1}
    status, body = api(port, "POST", "/api/tasks/abort")
    assert status == 200 and [r["abort_reason"] for r in body["aborted"]] == [
        "aborted from the web view"
    ]
    assert emu.open_tasks == {}
    assert session.MSR_End_Measure(1)[2] == 8005


def test_reset_rearms_the_cell_faults_and_forgets_the_counters(tmp_path: Path) -> None:
    cell = tmp_path / "cell.toml"
    cell.write_text(
        '[parts.1.features.1]\nitems = [{name = "a", tol1 = 0.1, tol2 = 0.2, tol3 = 0.3}]\n'
        '[[faults]]\nfault = "status"\ncommand = "MSR_View_Piece_Data"\ncount = 1\n'
    )
    with Emulator(cell, web=0) as emu:
        port = web_port(emu)
        session = krl(emu)
        assert session.MSR_View_Piece_Data(1, "X") == 8007  # the cell's fault, used up
        session.MSR_Start_Measure(1, "p", "S", 1)
        assert api(port, "POST", "/api/reset", {"what": 1})[0] == 400
        assert emu.open_tasks != {}
        status, body = api(port, "POST", "/api/reset")
        assert (status, body) == (200, {"reset": True})
        assert emu.open_tasks == {} and emu.history == []
        assert [f.kind for f in emu.faults.faults] == ["status"]
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            if api(port, "GET", "/api/state")[1]["counters"]["total"] == 0:
                break
            time.sleep(0.05)
        assert api(port, "GET", "/api/state")[1]["counters"]["total"] == 0


# -- origin, host, token ------------------------------------------------------------------


def test_control_from_another_origin_is_refused(emu: Emulator) -> None:
    port = web_port(emu)
    body = {"fault": "close"}
    for headers in (
        {"Origin": "http://evil.example"},
        {"Origin": f"http://localhost.evil.example:{port}"},
        {"Origin": "null"},
        {"Sec-Fetch-Site": "cross-site"},
    ):
        status, answer = api(port, "POST", "/api/faults", body, headers=headers)
        assert status == 403, headers
        assert "refused" in answer["error"]
        status, _ = api(port, "POST", "/api/reset", headers=headers)
        assert status == 403
    assert emu.faults.faults == []
    same = {"Origin": f"http://{HOST}:{port}", "Sec-Fetch-Site": "same-origin"}
    assert api(port, "POST", "/api/faults", body, headers=same)[0] == 201


def test_a_foreign_host_name_is_refused_on_loopback(emu: Emulator) -> None:
    port = web_port(emu)  # a DNS-rebinding page would send its own host name
    status, body = api(port, "GET", "/api/state", headers={"Host": f"evil.example:{port}"})
    assert status == 403 and "not a loopback name" in body["error"]
    assert api(port, "GET", "/", headers={"Host": f"localhost:{port}"})[0] == 200
    assert api(port, "GET", "/", headers={"Host": f"[::1]:{port}"})[0] == 200


def test_control_needs_the_token_when_one_is_set() -> None:
    with Emulator(web=0, web_token="s3cret-token") as emu:
        port = web_port(emu)
        body = {"fault": "close"}
        status, answer = api(port, "POST", "/api/faults", body)
        assert status == 401 and "X-Mmkuka-Token" in answer["error"]
        status, answer = api(port, "POST", "/api/faults", body, headers={"X-Mmkuka-Token": "nope"})
        assert status == 401 and "wrong token" in answer["error"]
        assert emu.faults.faults == []
        assert api(port, "GET", "/api/state")[0] == 200  # reading needs none
        ok = api(port, "POST", "/api/faults", body, headers={"X-Mmkuka-Token": "s3cret-token"})
        assert ok[0] == 201
        bearer = api(
            port, "DELETE", "/api/faults", headers={"Authorization": "Bearer s3cret-token"}
        )
        assert bearer[0] == 200 and emu.faults.faults == []


def test_beyond_loopback_a_token_is_made() -> None:
    # Not started: nothing binds beyond loopback in a test.
    assert Emulator(web="0.0.0.0:0").web.token  # type: ignore[union-attr]
    assert Emulator(web="127.0.0.1:0").web.token is None  # type: ignore[union-attr]
    assert Emulator(web="0.0.0.0:0", web_token="given-token").web.token == "given-token"  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="web_token"):
        Emulator(web=0, web_token="short")


@pytest.mark.parametrize(
    ("value", "expected"),
    [(8080, (HOST, 8080)), ("8080", (HOST, 8080)), ("0.0.0.0:81", ("0.0.0.0", 81)),
     ("[::1]:0", ("::1", 0)), (("localhost", 5), ("localhost", 5))],
)  # fmt: skip
def test_web_addresses(value: object, expected: tuple[str, int]) -> None:
    assert parse_web_address(value) == expected


@pytest.mark.parametrize(
    "value", [True, -1, 70000, "host:", ":80", "a:b", ("", 1), (HOST, "1"), 1.5]
)
def test_bad_web_addresses(value: object) -> None:
    with pytest.raises(ValueError, match="web="):
        parse_web_address(value)


def test_unknown_endpoint_and_method_answer_json(emu: Emulator) -> None:
    port = web_port(emu)
    status, body = api(port, "GET", "/api/nothing")
    assert status == 404 and body["error"] == "no API endpoint /api/nothing"
    status, body = api(port, "PUT", "/api/faults", {"fault": "close"})
    assert status == 405 and "PUT is not allowed" in body["error"]


# -- the page's files -----------------------------------------------------------------------


def test_the_page_is_served_with_its_assets_and_nothing_from_elsewhere(emu: Emulator) -> None:
    port = web_port(emu)
    status, html = api(port, "GET", "/")
    assert status == 200 and "<title>mmkuka emulator</title>" in html
    for asset in ("/app.js", "/style.css", "/favicon.svg"):
        status, text = api(port, "GET", asset)
        assert status == 200 and text == (WEB / asset[1:]).read_text(encoding="utf-8")
    for path in WEB.iterdir():  # offline: no CDN, no external font, no remote script
        # An XML namespace is a name, not a fetch.
        text = path.read_text(encoding="utf-8").replace('xmlns="http://www.w3.org/2000/svg"', "")
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", text, re.I), path.name


# -- the event stream ---------------------------------------------------------------------


def test_updates_are_pushed_and_805_switches_the_view(emu: Emulator) -> None:
    reader = SseReader(web_port(emu))
    try:
        snapshot = reader.wait_for("snapshot")
        assert snapshot["state"]["main_view"] is None
        session = krl(emu)
        session.MSR_Start_Measure(1, "p", "SN805", 1)
        session.MSR_Measure_Feature(1, 1)
        session.MSR_End_Measure(1)
        assert session.MSR_View_Piece_Data(1, "SN805") == 8104
        update: dict[str, Any] = {}
        for _ in range(50):  # an update every tick while anything changes
            update = reader.wait_for("update", timeout=5)
            if "view" in update:
                break
        view = update["view"]
        assert view["record"]["sn"] == "SN805" and view["record"]["judge"] == 1
    finally:
        reader.close()


def test_a_page_that_never_reads_never_slows_the_robot(emu: Emulator) -> None:
    assert emu.web is not None
    emu.web.queue_limit = 3
    emu.web.tick_seconds = 0.05
    stalled = SseReader(web_port(emu), rcvbuf=4096)  # sends its GET, then reads nothing
    try:
        deadline = time.monotonic() + 5
        while not emu.web.pages and time.monotonic() < deadline:
            time.sleep(0.02)
        session = krl(emu)
        session.MSR_Start_Measure(1, "p", "S", 1)
        statuses: list[int] = []
        give_up = time.monotonic() + 60
        for _ in range(50_000):  # bounded; stops once the page is behind (~1500 calls)
            statuses.append(session.MSR_Measure_Feature(1, 1))
            if time.monotonic() > give_up:
                break
            page = emu.web.pages[0]
            assert page["queued"] <= emu.web.queue_limit
            if page["resyncs"] and len(statuses) >= 50:
                break
        assert set(statuses) == {8101}
        assert emu.web.pages[0]["resyncs"] >= 1
        # Once it reads again it is told, and resynchronised with a fresh snapshot.
        behind = stalled.wait_for("behind", timeout=10)
        assert behind["dropped"] >= 1
        snapshot = stalled.wait_for("snapshot", timeout=10)
        assert snapshot["counters"]["total"] >= len(statuses)
    finally:
        stalled.close()


def test_a_page_stalled_for_too_long_is_disconnected_and_stop_stays_prompt() -> None:
    with Emulator(web=0) as emu:
        assert emu.web is not None
        emu.web.stall_timeout = 0.5
        emu.web.tick_seconds = 0.05
        stalled = SseReader(emu.web.port, rcvbuf=4096)
        try:
            session = krl(emu)
            session.MSR_Start_Measure(1, "p", "S", 1)
            deadline = time.monotonic() + 20
            gone = False
            while time.monotonic() < deadline:
                assert session.MSR_Measure_Feature(1, 1) == 8101
                if emu.web.pages == [] and emu.web.dashboard.counters()["total"] > 100:
                    gone = True
                    break
            assert gone, emu.web.pages
            with pytest.raises((ConnectionError, TimeoutError, OSError)):
                for _ in range(100):
                    stalled.next_event(timeout=2)
        finally:
            stalled.close()
        open_page = SseReader(emu.web.port)
        open_page.wait_for("snapshot")
        started = time.monotonic()
    assert time.monotonic() - started < 10  # stop() with a page open
    open_page.close()


# -- start-up: the CLI flag and the missing extra -----------------------------------------


def test_without_aiohttp_the_message_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    monkeypatch.setitem(sys.modules, "aiohttp", None)  # import aiohttp now fails
    monkeypatch.delitem(sys.modules, "mmkuka.emulator._web", raising=False)
    with pytest.raises(MissingDependency, match=r'pip install "mmkuka\[web\]"') as caught:
        Emulator(web=0)
    assert isinstance(caught.value, ImportError)
    from mmkuka._cli import main

    assert main(["emulator", "--port", "0", "--web", "0"]) == 2
    assert capsys.readouterr().err == (
        'mmkuka emulator: the emulator\'s web view needs aiohttp: pip install "mmkuka[web]"\n'
    )


def test_cli_serves_the_web_view(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmkuka", "emulator", "--port", "0", "--web", f"{HOST}:0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(2)]
        match = re.fullmatch(r"web view: http://127\.0\.0\.1:(\d+)/\n", lines[1])
        assert match, lines
        status, html = api(int(match.group(1)), "GET", "/")
        assert status == 200 and "mmkuka emulator" in html
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err


def test_cli_bad_web_address() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "mmkuka", "emulator", "--port", "0", "--web", "nohost:"],
        capture_output=True, text=True, timeout=60, env={**os.environ},
    )  # fmt: skip
    assert done.returncode == 2
    assert "web='nohost:'" in done.stderr and "port" in done.stderr


def test_a_bench_drives_it_with_urllib(mmkuka_emulator_factory: Any) -> None:
    # The pytest bench of docs/web-view.md, with nothing but the standard library.
    import json
    import urllib.request

    emu = mmkuka_emulator_factory(web=0)

    def control(path: str, body: object) -> Any:
        request = urllib.request.Request(
            emu.web.url + path.lstrip("/"), data=json.dumps(body).encode(),
            headers={"Content-Type": "application/json"}, method="POST",
        )  # fmt: skip
        with urllib.request.urlopen(request) as answer:
            return json.load(answer)

    assert control("/api/faults", {"fault": "status", "command": 802, "count": 1})["faults"]
    session = krl(emu)
    session.MSR_Start_Measure(1, "p", "S", 1)
    assert session.MSR_Measure_Feature(1, 1) == 8007
    assert session.MSR_Measure_Feature(1, 1) == 8101
