"""The web HMI's HTTP side: the page, a server-sent event stream of every change, operator login,
commands, the journal. Starlette on uvicorn; the page is plain HTML/JS/SVG from ``static/``.

Operators log in on the page. Where the cell network wants credentials (``login="zenoh"``), each
operator gets a Zenoh session of their own, opened with their user name and password, so the cell's
access control judges every command by the person who sent it, and the journal records that name.
Without (``login="name"``, an open cell such as the simulated one) the name is only recorded, and
commands go through the HMI's own session. A browser holds an opaque, HttpOnly, SameSite=Strict
cookie naming its operator session; commands must come as JSON, which a cross-site form cannot send.
"""

from __future__ import annotations

import asyncio
import json
import re
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from cellctl.core.errors import CellError
from cellctl.runtime import log
from cellctl.runtime.hmi.client import HmiClient, NoReply
from cellctl.runtime.hmi.keys import CellKeys
from cellctl.webhmi.hub import Hub

_log = log.get(__name__)

STATIC = Path(__file__).resolve().parent / "static"
COOKIE = "cellctl_hmi"
_CELL = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_COMMAND = re.compile(r"^[a-z]{1,32}$")
_JOB = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
MAX_SESSIONS = 64
KEEPALIVE_S = 15.0


@dataclass
class Operator:
    name: str
    client: HmiClient
    own_session: bool  # closed at logout


@dataclass
class Operators:
    """Who is logged in on which browser, and the Zenoh session their commands go through."""

    login: str  # "zenoh": a Zenoh session per operator with their password; "name": the name only
    shared: HmiClient
    open_session: Callable[[str, str], HmiClient]  # (user, password) -> a session as that principal
    sessions: dict[str, Operator] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def log_in(self, name: str, password: str) -> str:
        if not name or len(name) > 64 or not name.isprintable() or name.strip() != name:
            raise CellError("login refused: the operator name must be 1 to 64 printable characters")
        with self.lock:
            if len(self.sessions) >= MAX_SESSIONS:
                raise CellError(f"login refused: {MAX_SESSIONS} operators are logged in on this HMI already")
        if self.login == "zenoh":
            if not password:
                raise CellError("login refused: this cell network wants a password")
            try:
                client = self.open_session(name, password)
            except CellError as exc:
                raise CellError(f"login refused for {name}: the cell network did not accept these credentials "
                                f"({str(exc).split(': ', 1)[-1]})") from None
            op = Operator(name, client, True)
        else:
            op = Operator(name, self.shared, False)
        token = secrets.token_urlsafe(32)
        with self.lock:
            self.sessions[token] = op
        _log.info("operator logged in", operator=name, own_session=op.own_session)
        return token

    def get(self, token: str | None) -> Operator | None:
        with self.lock:
            return self.sessions.get(token or "")

    def log_out(self, token: str | None) -> None:
        with self.lock:
            op = self.sessions.pop(token or "", None)
        if op is not None and op.own_session:
            op.client.close()

    def close(self) -> None:
        with self.lock:
            ops, self.sessions = list(self.sessions.values()), {}
        for op in ops:
            if op.own_session:
                try:
                    op.client.close()
                except Exception:
                    pass


def _json_body(request: Request, body: bytes) -> dict[str, Any]:
    if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
        raise CellError("send the request as application/json")
    try:
        obj = json.loads(body or b"{}")
    except json.JSONDecodeError as exc:
        raise CellError(f"request body is not JSON: {exc.msg}") from None
    if not isinstance(obj, dict):
        raise CellError("request body must be a JSON object")
    return obj


def _inline_page() -> str:
    """index.html with its style sheet and script in it: one request before the page can open its
    event stream, not three (the files stay separate in the package, and /static serves them too)."""
    html = (STATIC / "index.html").read_text(encoding="utf-8")
    css = (STATIC / "style.css").read_text(encoding="utf-8")
    js = (STATIC / "app.js").read_text(encoding="utf-8").replace("</script", "<\\/script")
    html = html.replace('<link rel="stylesheet" href="/static/style.css">', f"<style>\n{css}</style>")
    return html.replace('<script src="/static/app.js" defer></script>', "").replace(
        "</body>", f"<script>\n{js}</script>\n</body>")


def create_app(hub: Hub, operators: Operators, *, title: str = "cellctl", timeout: float = 5.0) -> Starlette:
    def err(status: int, message: str) -> JSONResponse:
        return JSONResponse({"ok": False, "error": message}, status_code=status)

    page = _inline_page()

    async def index(request: Request) -> Response:
        return HTMLResponse(page, headers={"Cache-Control": "no-store"})

    async def whoami(request: Request) -> Response:
        op = operators.get(request.cookies.get(COOKIE))
        return JSONResponse({"operator": op.name if op else None, "login": operators.login, "title": title})

    async def login(request: Request) -> Response:
        try:
            body = _json_body(request, await request.body())
            token = await run_in_threadpool(operators.log_in, str(body.get("operator", "")).strip(),
                                            str(body.get("password", "")))
        except CellError as exc:
            return err(401, str(exc))
        operators.log_out(request.cookies.get(COOKIE))
        resp = JSONResponse({"ok": True, "operator": operators.get(token).name})  # type: ignore[union-attr]
        resp.set_cookie(COOKIE, token, httponly=True, samesite="strict", path="/")
        return resp

    async def logout(request: Request) -> Response:
        await run_in_threadpool(operators.log_out, request.cookies.get(COOKIE))
        resp = JSONResponse({"ok": True})
        resp.delete_cookie(COOKIE, path="/")
        return resp

    async def command(request: Request) -> Response:
        cell, name = request.path_params["cell"], request.path_params["command"]
        if not _CELL.match(cell) or not _COMMAND.match(name):
            return err(400, "no such cell or command")
        op = operators.get(request.cookies.get(COOKIE))
        if op is None:
            return err(401, f"{name} not sent: log in first")
        try:
            args = _json_body(request, await request.body())
        except CellError as exc:
            return err(400, str(exc))
        try:
            reply = await run_in_threadpool(op.client.command, cell, name, args, op.name, timeout)
        except NoReply as exc:
            reply = {"ok": False, "error": f"{name} refused: {exc}"}
        except CellError as exc:
            reply = {"ok": False, "error": f"{name} not sent: {exc}"}
        reply.pop("_key", None)
        return JSONResponse({"command": name, "cell": cell, "operator": op.name, **reply})

    async def journal(request: Request) -> Response:
        cell = request.path_params["cell"]
        job = request.path_params.get("job")
        if not _CELL.match(cell) or (job is not None and not _JOB.match(job)):
            return err(400, "no such cell or job")
        params = []
        for k in ("after", "limit"):
            v = request.query_params.get(k)
            if v is not None:
                if not v.isdigit():
                    return err(400, f"{k} must be a whole number")
                params.append(f"{k}={v}")
        keys = CellKeys(cell)
        selector = (keys.journal_job(job) if job else keys.journal) + (f"?{';'.join(params)}" if params else "")
        try:
            reply = await run_in_threadpool(hub.client.request, selector, None, timeout)
        except CellError as exc:
            return err(504, str(exc))
        return JSONResponse(reply)

    async def plan_png(request: Request) -> Response:
        cell = request.path_params["cell"]
        if not _CELL.match(cell):
            return err(400, "no such cell")
        try:
            png = await run_in_threadpool(hub.client.get_bytes, CellKeys(cell).plan_png, timeout)
        except CellError as exc:
            return err(404, str(exc))
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def stream(request: Request) -> Response:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue = asyncio.Queue(maxsize=2000)

        def put(text: str) -> None:
            if queue.full():  # this browser is not keeping up: end its stream, it reconnects with a snapshot
                while not queue.empty():
                    queue.get_nowait()
                queue.put_nowait("")
            else:
                queue.put_nowait(text)

        def push(text: str) -> None:  # any thread
            loop.call_soon_threadsafe(put, text)

        snapshot = hub.subscribe(push)
        op = operators.get(request.cookies.get(COOKIE))
        snapshot.update(operator=op.name if op else None, login=operators.login, title=title)

        async def events():
            try:
                yield f"event: snapshot\ndata: {json.dumps(snapshot, default=str, separators=(',', ':'))}\n\n"
                while True:
                    try:
                        text = await asyncio.wait_for(queue.get(), KEEPALIVE_S)
                    except TimeoutError:
                        yield ": keepalive\n\n"
                        continue
                    if not text:
                        return
                    yield f"data: {text}\n\n"
            finally:
                hub.unsubscribe(push)

        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    routes = [
        Route("/", index),
        Route("/api/whoami", whoami),
        Route("/api/login", login, methods=["POST"]),
        Route("/api/logout", logout, methods=["POST"]),
        Route("/api/stream", stream),
        Route("/api/cells/{cell}/cmd/{command}", command, methods=["POST"]),
        Route("/api/cells/{cell}/journal", journal),
        Route("/api/cells/{cell}/journal/{job}", journal),
        Route("/api/cells/{cell}/plan.png", plan_png),
        Mount("/static", app=StaticFiles(directory=STATIC), name="static"),
    ]
    return Starlette(routes=routes)
