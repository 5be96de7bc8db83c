"""A small driver for headless Chromium over the Chrome DevTools Protocol (tests only).

Why this and not Playwright or Selenium: the protocol is the browser's own, so it
cannot drift from the installed ``chromium`` package (Playwright pins its own browser
build, which cannot be downloaded here; Selenium needs a matching ``chromedriver``);
and it needs nothing the ``web`` extra does not already bring: aiohttp's WebSocket
client talks to the browser. What the tests need is small: open a page, evaluate
JavaScript, click and type like a user (real input events), take a screenshot.

Everything is bounded: the browser start, every protocol call and every wait has a
deadline, and :meth:`Browser.close` always ends the process. The browser only ever
connects to loopback: ``--host-resolver-rules`` makes every host name unresolvable
and the tests open ``http://127.0.0.1:PORT/`` pages.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import aiohttp

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
"""The system browser (Debian's ``chromium`` package), or None when missing."""

FLAGS = (
    "--headless",
    "--no-sandbox",  # root in a container: the sandbox cannot start
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-features=Translate,MediaRouter,OptimizationHints",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",  # only 127.0.0.1 resolves
    "--hide-scrollbars",
    "--force-device-scale-factor=1",
)


class BrowserError(Exception):
    """The browser did not start, a call failed, or a wait ran out."""


class Browser:
    """One headless Chromium with one page, driven synchronously.

    Args:
        profile: a fresh, empty directory for ``--user-data-dir``.
        width, height: the viewport in CSS pixels.
        timeout: seconds for the start and for each protocol call.
    """

    def __init__(self, profile: Path, width: int = 1440, height: int = 900, timeout: float = 30):
        if CHROMIUM is None:
            raise BrowserError("chromium is not installed")
        self.timeout = timeout
        self.events: list[dict[str, Any]] = []
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._stderr = (profile / "chromium.log").open("wb")
        self._proc = subprocess.Popen(
            [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
             f"--window-size={width},{height}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._stderr,
        )  # fmt: skip
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="cdp", daemon=True)
        self._thread.start()
        self._session: aiohttp.ClientSession | None = None
        self._ws: aiohttp.ClientWebSocketResponse | None = None
        try:
            port = self._devtools_port(profile / "DevToolsActivePort")
            url = self._page_socket(port)
            self._run(self._connect(url))
            self.call("Page.enable")
            self.call("Runtime.enable")
            self.call(
                "Emulation.setDeviceMetricsOverride",
                width=width, height=height, deviceScaleFactor=1, mobile=False,
            )  # fmt: skip
        except BaseException:
            self.close()
            raise

    # -- start ------------------------------------------------------------------------

    def _devtools_port(self, path: Path) -> int:
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise BrowserError(f"chromium exited with {self._proc.returncode}")
            with contextlib.suppress(OSError, ValueError, IndexError):
                return int(path.read_text().split()[0])
            time.sleep(0.05)
        raise BrowserError(f"chromium wrote no {path.name} within {self.timeout} s")

    def _page_socket(self, port: int) -> str:
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError, ValueError):
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                    targets = json.load(r)
                for target in targets:
                    if target.get("type") == "page":
                        return str(target["webSocketDebuggerUrl"])
            time.sleep(0.05)
        raise BrowserError("chromium offers no page target")

    async def _connect(self, url: str) -> None:
        self._session = aiohttp.ClientSession()
        self._ws = await self._session.ws_connect(url, max_msg_size=0)
        self._loop.create_task(self._receive())

    async def _receive(self) -> None:
        assert self._ws is not None
        async for message in self._ws:
            if message.type != aiohttp.WSMsgType.TEXT:
                continue
            data = json.loads(message.data)
            future = self._waiting.pop(data.get("id", -1), None)
            if future is not None and not future.done():
                future.set_result(data)
            elif "method" in data:
                self.events.append(data)
        for future in self._waiting.values():
            if not future.done():
                future.set_exception(BrowserError("the DevTools connection closed"))

    def _run(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(self.timeout)

    # -- protocol ---------------------------------------------------------------------

    async def _call(self, method: str, params: dict[str, Any]) -> dict[str, Any]:
        assert self._ws is not None
        number = next(self._ids)
        future: asyncio.Future[dict[str, Any]] = self._loop.create_future()
        self._waiting[number] = future
        await self._ws.send_str(json.dumps({"id": number, "method": method, "params": params}))
        return await asyncio.wait_for(future, self.timeout)

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """One protocol call; returns its result."""
        answer = self._run(self._call(method, params))
        if "error" in answer:
            raise BrowserError(f"{method}: {answer['error']}")
        return dict(answer.get("result", {}))

    def eval(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited)."""
        result = self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            raise BrowserError(f"{expression!r} raised {text}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 5.0) -> Any:
        """Poll until ``expression`` is truthy; returns its value.

        Raises:
            BrowserError: still falsy after ``timeout`` seconds.
        """
        deadline = time.monotonic() + timeout
        value = None
        while True:
            value = self.eval(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"still {value!r} after {timeout} s: {expression}")
            time.sleep(0.03)

    def goto(self, url: str, timeout: float = 10.0) -> None:
        """Open ``url`` and wait until its document and scripts are loaded."""
        self.call("Page.navigate", url=url)
        self.wait_for(
            f"location.href === {json.dumps(url)} && document.readyState === 'complete'",
            timeout,
        )

    def _center(self, selector: str) -> tuple[float, float]:
        box = self.eval(
            f"(() => {{ const el = document.querySelector({json.dumps(selector)});"
            " if (!el) return null; el.scrollIntoView({block: 'center'});"
            " const r = el.getBoundingClientRect();"
            " return [r.left + r.width / 2, r.top + r.height / 2, r.width * r.height]; })()"
        )
        if not box or not box[2]:
            raise BrowserError(f"no visible element {selector!r}")
        return float(box[0]), float(box[1])

    def click(self, selector: str) -> None:
        """Click the middle of an element with real mouse events."""
        x, y = self._center(selector)
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def fill(self, selector: str, text: str) -> None:
        """Replace an input's text as a user typing it would."""
        self.click(selector)
        self.eval(f"document.querySelector({json.dumps(selector)}).select()")
        self.call("Input.insertText", text=text)

    def choose(self, selector: str, value: str) -> None:
        """Pick an option of a ``<select>`` (and fire its change event, as a user does)."""
        done = self.eval(
            f"(() => {{ const el = document.querySelector({json.dumps(selector)});"
            f" el.value = {json.dumps(value)}; el.dispatchEvent(new Event('change'));"
            " return el.value; })()"
        )
        if done != value:
            raise BrowserError(f"{selector} has no option {value!r}")

    def screenshot(self, path: Path) -> Path:
        """Write a PNG of the whole page (beyond the viewport when it is longer)."""
        height = self.eval("document.documentElement.scrollHeight")
        width = self.eval("document.documentElement.clientWidth")
        shot = self.call(
            "Page.captureScreenshot", format="png", captureBeyondViewport=True,
            clip={"x": 0, "y": 0, "width": width, "height": height, "scale": 1},
        )  # fmt: skip
        path.write_bytes(base64.b64decode(shot["data"]))
        return path

    def errors(self) -> list[str]:
        """JavaScript exceptions and console errors seen so far."""
        found = []
        for event in self.events:
            if event["method"] == "Runtime.exceptionThrown":
                found.append(str(event["params"]["exceptionDetails"].get("text")))
            elif (
                event["method"] == "Runtime.consoleAPICalled"
                and event["params"].get("type") == "error"
            ):
                found.append(" ".join(str(a.get("value")) for a in event["params"]["args"]))
        return found

    # -- end --------------------------------------------------------------------------

    async def _disconnect(self) -> None:
        if self._ws is not None:
            await self._ws.close()
        if self._session is not None:
            await self._session.close()

    def close(self) -> None:
        """End the browser (always) and the DevTools connection."""
        with contextlib.suppress(Exception):
            if self._loop.is_running():
                self._run(self._disconnect())
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)
        if not self._loop.is_running():
            self._loop.close()
        self._stderr.close()
