"""The web view in a real browser: headless Chromium driven over DevTools (issue 14).

Few and fast: one browser for the module, one emulator per test, every wait bounded
(a few seconds). What a user sees: the page loads with the cell; a KRL cycle run here
updates it without a reload; an 805 switches it to the part's data; a fault armed
from the page's form makes the next robot call fail as armed. A screenshot taken
during a cycle is written to the test's tmp dir (its path is printed); with
``MMKUKA_UPDATE_SCREENSHOTS=1`` it also replaces ``docs/images/emulator-web*.png``.

Skipped, with the reason, when ``chromium`` is not installed (``.ci/run`` installs it).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("aiohttp", reason="the web view needs the web extra (aiohttp)")

from cdp import CHROMIUM, Browser

import mmkuka
from mmkuka.emulator import Cell, Emulator, cell_from_mapping

pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="headless Chromium is not installed (apt-get install chromium; .ci/run does)",
)

HOST = "127.0.0.1"
DOCS_IMAGES = Path(__file__).resolve().parents[2] / "docs" / "images"
WAIT = 5.0  # seconds: an update reaches the page within 0.5 s; this is the bound


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Browser]:
    made = Browser(tmp_path_factory.mktemp("chromium-profile"))
    try:
        yield made
    finally:
        made.close()


def bench_cell() -> Cell:
    """Two named parts, one of which measures NG: a page with something to show."""
    item = {"tol1": 0.05, "tol2": 0.10, "tol3": 0.20}
    return cell_from_mapping(
        {
            "name": "bench-cell",
            "projects": [1, 2],
            "parts": {
                "1": {"name": "bracket", "features": {
                    "1": {"name": "hole A", "items": [
                        {"name": "diameter", "nominal": 12.0, "deviation": 0.012, **item},
                        {"name": "position", "nominal": 0.0, "deviation": -0.021, **item}]},
                    "2": {"name": "slot", "items": [
                        {"name": "width", "nominal": 8.0, "random": {"sigma": 0.02}, **item}]},
                    "3": {"name": "edge", "items": [
                        {"name": "flatness", "nominal": 0.0, "deviation": 0.004, "tol1": 0.02,
                         "tol2": 0.04, "tol3": 0.08}]}}},
                "2": {"name": "housing", "features": {
                    "1": {"name": "bore", "items": [
                        {"name": "diameter", "nominal": 30.0, "deviation": 0.064, **item}]},
                    "2": {"name": "face", "items": [
                        {"name": "height", "nominal": 45.0, "deviation": -0.01, **item}]}}},
            },
        },
        source="bench-cell.toml",
    )  # fmt: skip


@pytest.fixture
def emu() -> Iterator[Emulator]:
    with Emulator(bench_cell(), web=(HOST, 0)) as made:
        yield made


@pytest.fixture
def page(browser: Browser, emu: Emulator) -> Browser:
    assert emu.web is not None
    browser.events.clear()
    browser.goto(emu.web.url)
    browser.wait_for("Number(document.body.dataset.snapshots) >= 1", WAIT)
    return browser


def krl(emu: Emulator) -> Any:
    return mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host=HOST, port=emu.port, install=False)


def text(page: Browser, selector: str) -> str:
    return str(page.eval(f"document.querySelector({selector!r})?.textContent ?? ''"))


def wait_text(page: Browser, selector: str, wanted: str) -> None:
    page.wait_for(
        f"(document.querySelector({selector!r})?.textContent ?? '').includes({wanted!r})", WAIT
    )


def save(page: Browser, tmp_path: Path, name: str) -> Path:
    shot = page.screenshot(tmp_path / name)
    print(f"screenshot: {shot}")
    if os.environ.get("MMKUKA_UPDATE_SCREENSHOTS") == "1":
        DOCS_IMAGES.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, DOCS_IMAGES / name)
    return shot


def test_the_page_loads_with_the_cell(page: Browser, emu: Emulator) -> None:
    assert text(page, "#fact-cell") == "bench-cell"
    assert text(page, "#fact-tcp") == f"{HOST}:{emu.port}"
    assert page.eval("[...document.querySelectorAll('.part')].map(p => p.dataset.part)") == [
        "1",
        "2",
    ]
    assert "hole A" in text(page, "#part-1") and "diameter" in text(page, "#part-1")
    assert page.eval(
        "[...document.querySelectorAll('#projects button')]"
        ".map(b => b.textContent + ':' + b.getAttribute('aria-pressed'))"
    ) == ["Job 1:true", "Job 2:false"]
    assert text(page, "#conn-status").strip() == "Live"
    assert page.eval("document.getElementById('conn-status').dataset.state") == "live"
    assert page.errors() == []


def test_a_krl_cycle_updates_the_page_without_reload(
    page: Browser, emu: Emulator, tmp_path: Path
) -> None:
    page.eval("window.notReloaded = true")
    session = krl(emu)
    for n in range(2):  # earlier parts, for the recent list and the chart
        session.MSR_Start_Measure(2, "housing", f"H10{n}", 1)
        session.MSR_Measure_Feature(2, 1)
        session.MSR_Measure_Feature(2, 2)
        session.MSR_End_Measure(2)
    wait_text(page, "#last-2", "NG")
    assert session.MSR_Start_Measure(1, "bracket", "B200", 2, 1, 2, 3, 4, 5, 6, 7, 8)[1] == 8100
    wait_text(page, "#task-1", "B200")
    assert "Qc_Mode 2 partial" in text(page, "#task-1")
    assert "1, 2, 3, 4, 5, 6, 7, 8" in text(page, "#task-1")
    assert session.MSR_Measure_Feature(1, 1) == 8101
    assert session.MSR_Measure_Feature(1, 2) == 8101
    assert session.MSR_Measure_Feature(2, 1) == 8005  # an error in the log
    wait_text(page, "#task-1 .task-features", "2/3")
    wait_text(page, "#log-body", "802,8005")
    assert page.eval("document.querySelector('#log-body tr.error').textContent").count("8005")
    page.wait_for("document.querySelector('#counters [data-routine=MSR_Measure_Feature] .calls')"
                  ".textContent === '7'", WAIT)  # fmt: skip
    save(page, tmp_path, "emulator-web.png")  # mid-cycle: task open, 2 of 3 features
    session.MSR_Measure_Feature(1, 3)
    _, _, status = session.MSR_End_Measure(1)
    assert status == 8102
    wait_text(page, "#last-1", "B200")
    assert "OK" in text(page, "#last-1")
    assert page.eval("window.notReloaded") is True
    assert page.errors() == []


def test_805_switches_the_data_view(page: Browser, emu: Emulator, tmp_path: Path) -> None:
    session = krl(emu)
    for sn in ("H300", "H301"):
        session.MSR_Start_Measure(2, "housing", sn, 1)
        session.MSR_Measure_Feature(2, 1)
        session.MSR_Measure_Feature(2, 2)
        session.MSR_End_Measure(2)
    assert page.eval("document.getElementById('main').dataset.view") == "cell"
    assert session.MSR_View_Piece_Data(2, "H300") == 8104
    page.wait_for("document.getElementById('main').dataset.view === 'data'", WAIT)
    wait_text(page, "#record-sn", "H300")
    assert "805" in text(page, ".record-source")
    assert "NG" in text(page, "#data-record")
    save(page, tmp_path, "emulator-web-data.png")
    # The page's own search finds the other one.
    page.fill("#search-sn", "301")
    page.click("#search button[type=submit]")
    wait_text(page, "#record-sn", "H301")
    assert page.errors() == []


def test_a_fault_armed_from_the_page_applies_to_the_next_call(page: Browser, emu: Emulator) -> None:
    session = krl(emu)
    session.MSR_Start_Measure(1, "bracket", "F1", 1)
    page.choose("#f-kind", "status")
    page.choose("#f-command", "MSR_Measure_Feature")
    page.fill("#f-count", "1")
    page.fill("#f-opt-status", "8006")
    page.click("#f-arm")
    wait_text(page, "#faults", "status")
    wait_text(page, "#control-msg", "armed")
    assert session.MSR_Measure_Feature(1, 1) == 8006
    assert session.MSR_Measure_Feature(1, 1) == 8101  # count 1: used up
    page.choose("#f-kind", "close")
    page.choose("#f-command", "MSR_End_Measure")
    page.click("#f-arm")
    wait_text(page, "#faults", "close")
    assert session.MSR_End_Measure(1)[2] == -99  # a communication fault
    page.click("#projects button[data-project='2']")  # through the state machine
    page.wait_for(
        "document.querySelector('#projects button[data-project=\"2\"]')"
        ".getAttribute('aria-pressed') === 'true'",
        WAIT,
    )
    assert emu.active_project == 2
    assert page.errors() == []
