"""The emulator's web view: a live page and a JSON control API, on the emulator's loop.

``Emulator(web="127.0.0.1:8080")`` / ``mmkuka emulator --web 8080`` serves, from the
emulator's own process and asyncio event loop (aiohttp, the ``web`` extra):

* ``/`` — the page (``mmkuka/emulator/web/``: plain HTML, CSS and JavaScript, no build
  step, nothing fetched from anywhere else): the cell, each part's open task and last
  result, the part data view that 805 switches to, the wire log, counters and a
  latency chart per command, and the control panel;
* ``/events`` — Server-Sent Events: a ``snapshot`` when a page connects, then an
  ``update`` every :attr:`WebView.tick_seconds` while anything changes;
* ``/api/...`` — the JSON API the page uses, for benches too (see docs/web-view.md).

How it stays off the TCP service's back:

* the emulator calls :meth:`Dashboard.add <mmkuka.emulator._webmodel.Dashboard.add>`
  (one append) for every exchange; everything else is batched in a tick;
* every update is encoded once and handed to every page's queue; a page's queue is
  bounded (:attr:`WebView.queue_limit` messages, :attr:`WebView.queue_bytes` bytes):
  a page whose browser does not keep up (its socket's send buffer is fixed at 256 KiB,
  so that shows soon) has its queue dropped, is sent a ``behind``
  event and a fresh ``snapshot`` once it reads again (it resynchronises); one that
  takes nothing for :attr:`WebView.stall_timeout` seconds is disconnected.

Security: loopback unless a host says otherwise. Requests whose ``Host`` is not a
loopback name are refused while the server listens on loopback (DNS rebinding).
Control requests (POST, DELETE) from another origin (``Origin`` or
``Sec-Fetch-Site`` say so) are refused, and so is a body that is not JSON. Beyond
loopback, control requests need the token (``X-Mmkuka-Token`` header), random unless
given, printed by ``mmkuka emulator`` at start.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hmac
import importlib.resources
import json
import logging
import secrets
import socket
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

from mmkuka._errors import ConfigError, InvalidArgument, LocalProtocolError, MissingDependency
from mmkuka._net import is_loopback
from mmkuka._proxy import parse_address
from mmkuka._status import describe
from mmkuka.emulator._faults import FAULT_KINDS, FAULT_OPTIONS, fault_from_mapping
from mmkuka.emulator._state import PART_ID_PARAM
from mmkuka.emulator._webmodel import LOG_SIZE, Dashboard, record_json

try:
    from aiohttp import web
except ImportError as exc:  # the optional extra is not installed
    raise MissingDependency(
        'the emulator\'s web view needs aiohttp: pip install "mmkuka[web]"'
    ) from exc

if TYPE_CHECKING:
    from mmkuka.emulator._server import Emulator

__all__ = ["TOKEN_HEADER", "WebView", "parse_web_address"]

log = logging.getLogger("mmkuka.emulator.web")

TOKEN_HEADER = "X-Mmkuka-Token"
"""The request header that carries the control token."""

_MAX_BODY = 64 * 1024
_KEEPALIVE_S = 15.0
# The kernel's send buffer of an event stream, fixed (no autotuning up to megabytes):
# a page that does not read is seen as behind after this much, not after 4 MiB.
_SSE_SNDBUF = 256 * 1024  # an SSE comment now and then keeps proxies and browsers patient
_STATIC = {
    "/": ("index.html", "text/html"),
    "/app.js": ("app.js", "text/javascript"),
    "/style.css": ("style.css", "text/css"),
    "/favicon.svg": ("favicon.svg", "image/svg+xml"),
}
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)
_ABORT_REASON = "aborted from the web view"

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def parse_web_address(value: object) -> tuple[str, int]:
    """``"[HOST:]PORT"``, a port number or ``(host, port)`` -> ``(host, port)``.

    A bare port means 127.0.0.1.

    Raises:
        ValueError: naming the value and the accepted forms.
    """
    forms = 'give "[HOST:]PORT", a port 0..65535 or (host, port)'
    if isinstance(value, bool):
        raise ValueError(f"web={value!r}: {forms}")
    if isinstance(value, int):
        if not 0 <= value <= 65535:
            raise ValueError(f"web={value!r}: the port must be 0..65535")
        return "127.0.0.1", value
    if isinstance(value, tuple) and len(value) == 2:
        host, port = value
        if not isinstance(host, str) or not host.strip():
            raise ValueError(f"web={value!r}: the host must be a non-empty string")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"web={value!r}: the port must be an integer 0..65535")
        return host, port
    if isinstance(value, str):
        try:
            return parse_address(value)
        except ValueError as exc:  # its message starts with the text itself
            raise ValueError(f"web={value!r}: {str(exc).split(': ', 1)[-1]}") from None
    raise ValueError(f"web={value!r}: {forms}")


def _sse(event: str, data: object) -> bytes:
    # json.dumps never writes a line break, so one data: line carries the message.
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    return f"event: {event}\ndata: {text}\n\n".encode()


class _BadRequest(Exception):
    """An API request that is refused: the status and a message for the caller."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"error": message, "status": status}, status=status)


def _int(body: dict[str, Any], key: str, lo: int, hi: int) -> int | None:
    value = body.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise _BadRequest(400, f"{key}={value!r} must be an integer {lo}..{hi}")
    return value


def _query_int(request: web.Request, key: str, lo: int, hi: int) -> int | None:
    text = request.query.get(key)
    if text is None or text == "":
        return None
    if not (text.isascii() and text.isdigit()) or not lo <= int(text) <= hi:
        raise _BadRequest(400, f"query {key}={text!r} must be an integer {lo}..{hi}")
    return int(text)


class _Page:
    """One open page: its bounded queue of encoded messages, and how it fares."""

    def __init__(self, number: int, peer: str, transport: asyncio.Transport | None) -> None:
        self.number = number
        self.peer = peer
        self.transport = transport
        self.queue: collections.deque[bytes] = collections.deque()
        self.bytes = 0
        self.wake = asyncio.Event()
        self.resync: str | None = None  # "behind" or "reset": send a snapshot next
        self.resyncs = 0
        self.dropped = 0
        self.sent = 0

    def push(self, data: bytes, limit: int, byte_limit: int) -> None:
        if self.resync is not None:  # a snapshot is due anyway
            self.dropped += 1
        elif len(self.queue) >= limit or self.bytes + len(data) > byte_limit:
            # Never more than the limit: drop what is held and resynchronise later.
            self.dropped += len(self.queue) + 1
            self.queue.clear()
            self.bytes = 0
            self.resync = "behind"
            self.resyncs += 1
            log.info("page #%d (%s) fell behind; it will be resynchronised", self.number, self.peer)
        else:
            self.queue.append(data)
            self.bytes += len(data)
        self.wake.set()

    def json(self) -> dict[str, Any]:
        return {
            "page": self.number,
            "peer": self.peer,
            "queued": len(self.queue),
            "queued_bytes": self.bytes,
            "sent": self.sent,
            "dropped": self.dropped,
            "resyncs": self.resyncs,
            "behind": self.resync == "behind",
        }


class WebView:
    """The web page and JSON API of one :class:`~mmkuka.emulator.Emulator`.

    Made by ``Emulator(web=...)``, started and stopped with it; use it through
    ``emulator.web``.

    Args:
        emulator: the emulator it shows and controls.
        address: ``"[HOST:]PORT"``, a port, or ``(host, port)``.
        token: the token control requests must carry; None: none on loopback, a
            random one beyond it.

    Attributes:
        token: the control token, or None when control needs none.
        tick_seconds: how often updates are sent (batched) while anything changes.
        queue_limit: most messages queued per page before it counts as behind.
        queue_bytes: most bytes queued per page before it counts as behind.
        stall_timeout: seconds a page may take nothing before it is disconnected.
        dashboard: the :class:`~mmkuka.emulator._webmodel.Dashboard` (what is shown).

    Raises:
        ValueError: a bad address or token.
    """

    def __init__(self, emulator: Emulator, address: object, *, token: str | None = None) -> None:
        host, port = parse_web_address(address)
        if token is not None and (
            not isinstance(token, str) or not 8 <= len(token) <= 256 or not token.isprintable()
        ):
            length = len(token) if isinstance(token, str) else type(token).__name__
            raise ValueError(f"web_token ({length}) must be 8..256 printable characters")
        self.emulator = emulator
        self._requested = (host, port)
        self._host, self._port = host, port
        self.token = token if token is not None or is_loopback(host) else secrets.token_urlsafe(18)
        self.tick_seconds = 0.2
        self.queue_limit = 50
        self.queue_bytes = 4 * 1024 * 1024
        self.stall_timeout = 30.0
        self.dashboard = Dashboard(emulator)
        self._assets = {path: self._asset(name) for path, (name, _) in _STATIC.items()}
        self._pages: set[_Page] = set()
        self._page_numbers = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._ticker: asyncio.Task[None] | None = None
        self._closing = False

    @staticmethod
    def _asset(name: str) -> bytes:
        return (
            importlib.resources.files("mmkuka.emulator").joinpath("web").joinpath(name).read_bytes()
        )

    def __repr__(self) -> str:
        return f"WebView({self.url}, {len(self._pages)} page(s))"

    @property
    def host(self) -> str:
        """The bound address (after start), else the one asked for."""
        return self._host

    @property
    def port(self) -> int:
        """The bound port (after start), else the one asked for."""
        return self._port

    @property
    def url(self) -> str:
        """The page's address (without the token)."""
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"http://{host}:{self._port}/"

    @property
    def closing(self) -> bool:
        """True once :meth:`stop` began: pages end their streams."""
        return self._closing

    @property
    def pages(self) -> list[dict[str, Any]]:
        """Each open page: queued messages and bytes, sent, dropped, resyncs, behind."""
        pages = list(self._pages)  # one C-level copy: safe from another thread
        return [page.json() for page in sorted(pages, key=lambda p: p.number)]

    # -- lifetime (called by the emulator) ----------------------------------------

    def start(self, loop: asyncio.AbstractEventLoop | None) -> None:
        """Bind and serve on ``loop`` (the emulator's, running in its thread).

        Raises:
            OSError: the address cannot be bound.
        """
        if loop is None:
            raise RuntimeError("the emulator's event loop is not running")
        self._loop = loop
        # Listening first: no exchange served from now on is missed by the counters.
        self.emulator.listeners.append(self.dashboard.add)
        try:
            asyncio.run_coroutine_threadsafe(self._start(), loop).result(timeout=30)
        except BaseException:
            self.emulator.listeners.remove(self.dashboard.add)
            self._loop = None
            raise
        where = "loopback" if is_loopback(self._host) else "NOT loopback: control needs the token"
        log.info("web view on %s (%s)", self.url, where)

    def stop(self) -> None:
        """Close every page and the web server; idempotent."""
        loop, self._loop = self._loop, None
        with contextlib.suppress(ValueError):
            self.emulator.listeners.remove(self.dashboard.add)
        if loop is None or loop.is_closed():
            return
        try:
            asyncio.run_coroutine_threadsafe(self._stop(), loop).result(timeout=15)
        except (RuntimeError, TimeoutError, asyncio.TimeoutError):  # pragma: no cover
            log.exception("web view did not stop cleanly")

    async def _start(self) -> None:
        app = web.Application(middlewares=[self._guard], client_max_size=_MAX_BODY)
        app.on_response_prepare.append(self._headers)
        for path in _STATIC:
            app.router.add_get(path, self._static)
        app.router.add_get("/events", self._events)
        app.router.add_get("/api/state", self._api_state)
        app.router.add_get("/api/log", self._api_log)
        app.router.add_get("/api/parts", self._api_parts)
        app.router.add_get("/api/faults", self._api_faults)
        app.router.add_post("/api/faults", self._api_arm)
        app.router.add_delete("/api/faults", self._api_clear)
        app.router.add_delete("/api/faults/{index}", self._api_remove)
        app.router.add_post("/api/project", self._api_project)
        app.router.add_post("/api/tasks/abort", self._api_abort)
        app.router.add_post("/api/reset", self._api_reset)
        runner = web.AppRunner(app, access_log=None, shutdown_timeout=2.0)
        await runner.setup()
        try:
            try:
                sock = self._bind()
            except OSError as exc:
                host, port = self._requested
                raise OSError(
                    exc.errno, f"cannot bind the web view to {host}:{port}: {exc.strerror}"
                ) from None
            try:
                site = web.SockSite(runner, sock)
                await site.start()
            except BaseException:
                sock.close()
                raise
        except BaseException:
            await runner.cleanup()
            raise
        self._runner = runner
        self._ticker = asyncio.get_running_loop().create_task(self._tick_loop())

    def _bind(self) -> socket.socket:
        host, port = self._requested
        # One address only: "localhost" with port 0 would give each address its own port.
        family, _, _, _, sockaddr = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(sockaddr)
            sock.listen(64)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        bound = sock.getsockname()
        self._host, self._port = str(bound[0]), int(bound[1])
        return sock

    async def _stop(self) -> None:
        self._closing = True
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
        for page in list(self._pages):
            page.wake.set()
            if page.queue and page.transport is not None:
                page.transport.abort()  # a stalled page must not hold the shutdown
        if self._runner is not None:
            await self._runner.cleanup()

    # -- updates --------------------------------------------------------------------

    async def _tick_loop(self) -> None:
        while True:
            await asyncio.sleep(self.tick_seconds)
            try:
                self._tick()
            except Exception:  # a bug here must not end the updates
                log.exception("web view update failed")

    def _tick(self) -> None:
        if self.dashboard.reset_seen():
            for page in self._pages:
                page.resync = page.resync or "reset"
                page.wake.set()
        update = self.dashboard.tick(pages=bool(self._pages))
        if update is not None:
            self._broadcast(_sse("update", update))

    def _broadcast(self, data: bytes) -> None:
        for page in self._pages:
            page.push(data, self.queue_limit, self.queue_bytes)

    def _server_json(self) -> dict[str, Any]:
        return {
            "tcp": f"{self.emulator.host}:{self.emulator.port}",
            "web": self.url,
            "token_required": self.token is not None,
            "tick_seconds": self.tick_seconds,
            "log_size": LOG_SIZE,
        }

    def snapshot(self) -> dict[str, Any]:
        """Everything the page shows, as ``GET /api/state`` returns it."""
        made = self.dashboard.snapshot(self._server_json())
        made["pages"] = self.pages
        return made

    # -- HTTP plumbing --------------------------------------------------------------

    async def _headers(self, request: web.Request, response: web.StreamResponse) -> None:
        headers = response.headers
        headers["X-Content-Type-Options"] = "nosniff"
        headers["Referrer-Policy"] = "no-referrer"  # the token may be in the page's URL
        headers["X-Frame-Options"] = "DENY"
        headers.setdefault("Cache-Control", "no-store")
        if request.path == "/":
            headers["Content-Security-Policy"] = _CSP

    def _host_allowed(self, request: web.Request) -> bool:
        if not is_loopback(self._host):
            return True
        host = request.host
        name = host.rsplit(":", 1)[0] if host.count(":") == 1 or "]" in host else host
        return is_loopback(name.strip("[]"))

    def _refuse_control(self, request: web.Request) -> web.Response | None:
        origin = request.headers.get("Origin")
        if origin is not None and origin.lower() != f"http://{request.host}".lower():
            return _error(403, f"control requests from another origin ({origin}) are refused")
        site = request.headers.get("Sec-Fetch-Site")
        if site is not None and site not in ("same-origin", "none"):
            return _error(403, f"control requests from another site ({site}) are refused")
        if self.token is not None:
            given = request.headers.get(TOKEN_HEADER, "")
            if not given:
                auth = request.headers.get("Authorization", "")
                given = auth[7:] if auth.startswith("Bearer ") else ""
            if not given:
                return _error(
                    401,
                    f"control needs the token printed at start: send it in the {TOKEN_HEADER} "
                    "header (the page takes it from ?token=...)",
                )
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return _error(401, "wrong token: use the one printed at start")
        return None

    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        if not self._host_allowed(request):
            return _error(
                403,
                f"Host {request.host!r} is not a loopback name: use http://127.0.0.1:{self._port}/",
            )
        if request.method not in ("GET", "HEAD"):
            refused = self._refuse_control(request)
            if refused is not None:
                log.warning(
                    "web control %s %s from %s refused: %s",
                    request.method,
                    request.path,
                    request.remote,
                    refused.text,
                )
                return refused
        try:
            return await handler(request)
        except _BadRequest as exc:
            return _error(exc.status, exc.message)
        except web.HTTPException as exc:
            if not request.path.startswith("/api/"):
                raise
            message = exc.text or exc.reason
            if exc.status == 413:
                message = f"request body over {_MAX_BODY} bytes"
            elif exc.status == 405:
                message = f"{request.method} is not allowed on {request.path}"
            elif exc.status == 404:
                message = f"no API endpoint {request.path}"
            return _error(exc.status, message)

    async def _body(self, request: web.Request, allowed: frozenset[str] | None) -> dict[str, Any]:
        raw = await request.read()
        if not raw.strip():
            return {}
        if request.content_type != "application/json":
            raise _BadRequest(
                415,
                "the body must be JSON (Content-Type: application/json), "
                f"not {request.content_type!r}",
            )
        try:
            body = json.loads(raw)
        except (ValueError, RecursionError) as exc:
            raise _BadRequest(400, f"the body is not valid JSON: {exc}") from None
        if not isinstance(body, dict):
            raise _BadRequest(400, f"the body must be a JSON object, not {type(body).__name__}")
        if allowed is not None:
            unknown = sorted(set(body) - allowed)
            if unknown:
                raise _BadRequest(
                    400, f"unknown key(s) {unknown}; allowed: {sorted(allowed) or 'none'}"
                )
        return body

    def _announce(self, request: web.Request, what: str) -> None:
        log.info("web control from %s: %s", request.remote, what)
        self._broadcast(_sse("control", {"what": what, "peer": request.remote}))

    # -- pages ----------------------------------------------------------------------

    async def _static(self, request: web.Request) -> web.StreamResponse:
        path = request.path
        _, content_type = _STATIC[path]
        return web.Response(
            body=self._assets[path],
            content_type=content_type,
            charset="utf-8" if content_type.startswith("text/") else None,
            headers={"Cache-Control": "no-cache"},
        )

    async def _events(self, request: web.Request) -> web.StreamResponse:
        response = web.StreamResponse(
            headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store"}
        )
        sock = request.transport.get_extra_info("socket") if request.transport else None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SSE_SNDBUF)
        await response.prepare(request)
        self._page_numbers += 1
        page = _Page(self._page_numbers, str(request.remote), request.transport)
        self._pages.add(page)
        log.info("page #%d opened from %s", page.number, page.peer)
        note = "closed by the browser"
        try:
            await self._send(page, response, b"retry: 1000\n\n" + _sse("snapshot", self.snapshot()))
            while not self.closing:
                data = await self._next(page)
                if data is not None:
                    await self._send(page, response, data)
        except asyncio.TimeoutError:
            note = f"took nothing for {self.stall_timeout:g} s: disconnected"
            if page.transport is not None:
                page.transport.abort()
        except (ConnectionError, RuntimeError) as exc:  # reset, or the transport closed
            note = f"connection lost: {exc or type(exc).__name__}"
        finally:
            self._pages.discard(page)
            log.info("page #%d (%s) %s", page.number, page.peer, note)
        return response

    async def _next(self, page: _Page) -> bytes | None:
        """What to send next: queued updates, a snapshot (resync) or a keep-alive."""
        if not page.queue and page.resync is None:
            page.wake.clear()
            try:
                await asyncio.wait_for(page.wake.wait(), _KEEPALIVE_S)
            except asyncio.TimeoutError:
                return b": keep-alive\n\n"
            return None  # woken: look again (or stop)
        if page.resync is not None:
            reason, page.resync = page.resync, None
            data = _sse("snapshot", self.snapshot())
            return _sse("behind", {"dropped": page.dropped}) + data if reason == "behind" else data
        data = b"".join(page.queue)
        page.queue.clear()
        page.bytes = 0
        return data

    async def _send(self, page: _Page, response: web.StreamResponse, data: bytes) -> None:
        await asyncio.wait_for(response.write(data), self.stall_timeout)
        page.sent += 1

    # -- the API: reading -----------------------------------------------------------

    async def _api_state(self, request: web.Request) -> web.StreamResponse:
        return web.json_response(self.snapshot())

    async def _api_log(self, request: web.Request) -> web.StreamResponse:
        limit = _query_int(request, "limit", 0, LOG_SIZE)
        return web.json_response(
            {"log": self.dashboard.log_json(LOG_SIZE if limit is None else limit)}
        )

    async def _api_parts(self, request: web.Request) -> web.StreamResponse:
        sn = request.query.get("sn", "")
        if len(sn) > 30 or not (sn.isascii() and (sn.isalnum() or not sn)):
            raise _BadRequest(400, f"query sn={sn[:40]!r} must be 0..30 ASCII letters or digits")
        part = _query_int(request, "part", 1, 99)
        limit = _query_int(request, "limit", 1, 500) or 50
        records = self.emulator.state.find(sn, part, limit)
        return web.json_response({"parts": [record_json(r) for r in records]})

    async def _api_faults(self, request: web.Request) -> web.StreamResponse:
        return web.json_response({"faults": self.dashboard.faults_json()})

    # -- the API: control -----------------------------------------------------------

    def _routine(self, command: object) -> str | None:
        """A routine name, a command code (number or digits) -> the routine."""
        if command is None or (isinstance(command, str) and not command.isdigit()):
            return command  # a routine name: fault_from_mapping checks it
        profile = self.emulator.profile
        code = command if isinstance(command, int) and not isinstance(command, bool) else None
        if isinstance(command, str):
            code = int(command)
        made = profile.by_code.get(code) if code is not None else None
        if made is None:
            known = ", ".join(f"{c.code} ({c.routine})" for c in profile.commands.values())
            raise _BadRequest(
                400,
                f"command={command!r} is neither a KRL routine nor a command code; codes: {known}",
            )
        return made.routine

    async def _api_arm(self, request: web.Request) -> web.StreamResponse:
        body = await self._body(request, None)  # fault_from_mapping names unknown keys
        if not body:
            raise _BadRequest(
                400, f'give a fault: {{"fault": one of {", ".join(FAULT_KINDS)}, ...}}'
            )
        table = dict(body)
        if "command" in table:
            table["command"] = self._routine(table["command"])
        try:
            fault = fault_from_mapping(table, "fault")
        except ConfigError as exc:
            raise _BadRequest(400, str(exc)) from None
        options = {name: getattr(fault, name) for name in FAULT_OPTIONS[fault.kind]}
        if fault.process is not None:
            options["process"] = fault.process
        armed = self.emulator.inject(
            fault.command, fault.kind, part=fault.part, count=fault.count, after=fault.after,
            **options,
        )  # fmt: skip
        self._announce(request, f"fault armed: {armed.describe()}")
        return web.json_response(
            {"armed": armed.describe(), "faults": self.dashboard.faults_json()}, status=201
        )

    async def _api_clear(self, request: web.Request) -> web.StreamResponse:
        await self._body(request, frozenset())
        self.emulator.clear_faults()
        self._announce(request, "every fault cleared")
        return web.json_response({"faults": []})

    async def _api_remove(self, request: web.Request) -> web.StreamResponse:
        await self._body(request, frozenset())
        text = request.match_info["index"]
        armed = self.emulator.faults.faults
        if not (text.isascii() and text.isdigit()) or int(text) >= len(armed):
            raise _BadRequest(
                404, f"no armed fault {text!r}: {len(armed)} armed (indexes 0..{len(armed) - 1})"
            )
        fault = armed[int(text)]
        self.emulator.faults.remove(fault)
        self._announce(request, f"fault removed: {fault.describe()}")
        return web.json_response(
            {"removed": fault.describe(), "faults": self.dashboard.faults_json()}
        )

    async def _api_project(self, request: web.Request) -> web.StreamResponse:
        body = await self._body(request, frozenset({"project"}))
        if "project" not in body:
            raise _BadRequest(400, 'give the project: {"project": <Job ID>}')
        project = _int(body, "project", 1, 2**31 - 1)
        state = self.emulator.state
        before = state.active_project
        # Through the state machine, exactly as a robot's 800 (the part ID of 800 is
        # not checked: the switch is global).
        try:
            made = self.emulator.codec.request(
                "MSR_SW_PROJ", {PART_ID_PARAM["MSR_SW_PROJ"]: 1, "Job": project}
            )
        except (InvalidArgument, LocalProtocolError) as exc:
            raise _BadRequest(400, str(exc)) from None
        with state.lock:
            open_before = set(state.open_tasks)
            status, _ = state.handle(made)
            aborted = sorted(open_before - set(state.open_tasks))
        success = self.emulator.profile.commands["MSR_SW_PROJ"].success
        if status != success:
            projects = list(self.emulator.cell.projects)
            raise _BadRequest(
                409,
                f"project {project} is not in the cell's projects {projects} "
                f"(800 would answer {status}: {describe(status)}); the active project stays "
                f"{before}",
            )
        self._announce(request, f"project {project} active (was {before})")
        return web.json_response(
            {"status": status, "active_project": project, "aborted_parts": aborted}
        )

    async def _api_abort(self, request: web.Request) -> web.StreamResponse:
        body = await self._body(request, frozenset({"part"}))
        part = _int(body, "part", 1, 99)
        if part is not None and part not in self.emulator.cell.parts:
            raise _BadRequest(
                400, f"part={part} is not in the cell (parts {sorted(self.emulator.cell.parts)})"
            )
        records = self.emulator.state.abort_tasks(_ABORT_REASON, part)
        which = "every open task" if part is None else f"part {part}'s open task"
        self._announce(request, f"{which} aborted ({len(records)})")
        return web.json_response({"aborted": [record_json(r) for r in records]})

    async def _api_reset(self, request: web.Request) -> web.StreamResponse:
        await self._body(request, frozenset())
        self.emulator.reset()
        self._announce(request, "emulator reset: state, history, counters, cell faults re-armed")
        return web.json_response({"reset": True})
