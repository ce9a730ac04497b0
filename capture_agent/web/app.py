"""``capture-agent ui``: the field page, an aiohttp application over a :class:`~capture_agent.web.console.FieldConsole`.

Security, in order: a loopback listener answers only to loopback host names (no DNS rebinding); every page and
file carries a strict Content-Security-Policy (scripts and styles from this server only, no framing); everything
but the page itself and the login needs the session cookie (HttpOnly, SameSite=Strict) that the rig's token buys;
every request that changes state also needs the session's CSRF token in ``X-CSRF-Token`` and, where the browser
sends one, an ``Origin`` of this server. Files are found by name in fixed tables or by listing the spool, never
by joining a path from the request. The page shows every string with ``textContent``.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import secrets
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import web

from capture_agent.web.console import Busy, FieldConsole
from capture_agent.web.thumbnails import thumbnail_png
from defocus_common.cli.args import describe
from defocus_common.errors import InputError

SESSION_COOKIE = "defocus_session"
CSRF_HEADER = "X-CSRF-Token"
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1", "[::1]"})
STATIC = {"page.js": "application/javascript", "page.css": "text/css"}
PUBLIC = frozenset({("GET", "/"), ("GET", "/static/page.js"), ("GET", "/static/page.css"), ("POST", "/api/login")})
HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}
FAILED_LOGIN_DELAY_S = 0.5

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]
CONSOLE = web.AppKey("console", FieldConsole)
TOKEN = web.AppKey("token", str)
LOOPBACK = web.AppKey("loopback", bool)
SESSIONS = web.AppKey("sessions", dict)
"""Session id → its CSRF token."""
TASKS = web.AppKey("tasks", set)
"""The captures and uploads running (kept referenced until they end)."""


def make_app(console: FieldConsole, token: str, *, loopback: bool = True) -> web.Application:
    """The field page's application. ``token``: what a browser presents to log in (the rig's); ``loopback``: the
    listener is on a loopback address, so only loopback host names are answered."""
    if len(token) < 16:
        raise InputError("the page's token must be at least 16 characters")
    app = web.Application(middlewares=[_guard])
    app[CONSOLE], app[TOKEN], app[LOOPBACK], app[SESSIONS], app[TASKS] = console, token, loopback, {}, set()
    app.router.add_get("/", _page)
    app.router.add_get("/static/{name}", _static)
    app.router.add_post("/api/login", _login)
    app.router.add_post("/api/logout", _logout)
    app.router.add_get("/api/session", _session)
    app.router.add_get("/api/state", _state)
    app.router.add_get("/api/events", _events)
    app.router.add_get("/api/jobs", _jobs)
    app.router.add_post("/api/capture", _capture)
    app.router.add_post("/api/upload", _upload)
    app.router.add_get("/thumb/{scene}/{kind}", _thumbnail)
    app.router.add_post("/api/solve", _solve)
    app.router.add_post("/api/results/{job}", _fetch_result)
    app.router.add_get("/results/{job}/{name}", _result_file)
    app.on_startup.append(_bind)
    app.on_shutdown.append(_close)
    return app


async def _close(app: web.Application) -> None:
    app[CONSOLE].close()  # the event streams end, so the server stops at once


async def _bind(app: web.Application) -> None:
    app[CONSOLE].bind(asyncio.get_running_loop())


@web.middleware
async def _guard(request: web.Request, handler: Handler) -> web.StreamResponse:
    try:
        _check(request)
        response = await handler(request)
    except web.HTTPException as error:
        response = web.Response(status=error.status, text=error.text, content_type=error.content_type)
    except (InputError, OSError) as error:
        response = web.json_response({"error": describe(error)}, status=409 if isinstance(error, Busy) else 400)
    for name, value in HEADERS.items():
        response.headers.setdefault(name, value)
    return response


def _check(request: web.Request) -> None:
    app = request.app
    if app[LOOPBACK] and request.url.host not in LOOPBACK_NAMES:
        raise _refused(web.HTTPMisdirectedRequest, "this page answers on its loopback address only")
    if request.method not in ("GET", "HEAD"):
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            raise _refused(web.HTTPForbidden, "a request from another site is refused")
    if (request.method, request.path) in PUBLIC:
        return
    csrf = app[SESSIONS].get(request.cookies.get(SESSION_COOKIE, ""))
    if csrf is None:
        raise _refused(web.HTTPUnauthorized, "log in with the rig's token first")
    if request.method not in ("GET", "HEAD") and not hmac.compare_digest(request.headers.get(CSRF_HEADER, ""), csrf):
        raise _refused(web.HTTPForbidden, f"missing or wrong {CSRF_HEADER} (reload the page)")


def _refused(kind: type[web.HTTPException], message: str) -> web.HTTPException:
    return kind(text=json.dumps({"error": message}), content_type="application/json")


async def _page(request: web.Request) -> web.Response:
    return web.Response(text=_resource("page.html"), content_type="text/html", charset="utf-8")


async def _static(request: web.Request) -> web.Response:
    name = request.match_info["name"]
    if name not in STATIC:
        raise web.HTTPNotFound()
    return web.Response(text=_resource(name), content_type=STATIC[name], charset="utf-8")


def _resource(name: str) -> str:
    return resources.files("capture_agent.web").joinpath(name).read_text(encoding="utf-8")


async def _json_body(request: web.Request) -> dict[str, Any]:
    if request.content_type != "application/json":
        raise _refused(web.HTTPUnsupportedMediaType, "send JSON (Content-Type: application/json)")
    try:
        body = await request.json()
    except ValueError:
        raise _refused(web.HTTPBadRequest, "the body is not JSON") from None
    if not isinstance(body, dict):
        raise _refused(web.HTTPBadRequest, "the body must be a JSON object")
    return body


async def _login(request: web.Request) -> web.Response:
    body = await _json_body(request)
    given = body.get("token")
    if not isinstance(given, str) or not hmac.compare_digest(given.encode(), request.app[TOKEN].encode()):
        await asyncio.sleep(FAILED_LOGIN_DELAY_S)
        raise _refused(web.HTTPUnauthorized, "that is not this rig's token")
    session, csrf = secrets.token_urlsafe(32), secrets.token_urlsafe(32)
    request.app[SESSIONS][session] = csrf
    response = web.json_response({"csrf": csrf})
    response.set_cookie(SESSION_COOKIE, session, httponly=True, samesite="Strict", path="/")
    return response


async def _logout(request: web.Request) -> web.Response:
    request.app[SESSIONS].pop(request.cookies.get(SESSION_COOKIE, ""), None)
    response = web.json_response({"ok": True})
    response.del_cookie(SESSION_COOKIE, path="/")
    return response


async def _session(request: web.Request) -> web.Response:
    return web.json_response({"csrf": request.app[SESSIONS][request.cookies[SESSION_COOKIE]]})


async def _state(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].state))


async def _jobs(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].jobs))


async def _events(request: web.Request) -> web.StreamResponse:
    response = web.StreamResponse(headers={"Content-Type": "text/event-stream", **HEADERS})
    await response.prepare(request)
    await response.write(b": connected\n\n")
    async for event in request.app[CONSOLE].subscribe():
        await response.write(f"data: {json.dumps(event)}\n\n".encode())
    return response


def _start(request: web.Request, what: str, work: Callable[[], Any]) -> web.Response:
    request.app[CONSOLE].reserve(what)  # Busy while one runs
    task = asyncio.ensure_future(asyncio.to_thread(work))
    request.app[TASKS].add(task)
    task.add_done_callback(request.app[TASKS].discard)
    return web.json_response({"started": True}, status=202)


async def _capture(request: web.Request) -> web.Response:
    name = (await _json_body(request)).get("scene")
    if not isinstance(name, str) or not name.strip() or len(name) > 64:
        raise InputError("scene: give the scene a name of 1 to 64 characters")
    return _start(request, "capture", lambda: request.app[CONSOLE].capture(name, reserved=True))


async def _upload(request: web.Request) -> web.Response:
    return _start(request, "upload", lambda: request.app[CONSOLE].upload(reserved=True))


async def _thumbnail(request: web.Request) -> web.Response:
    folder = request.app[CONSOLE].scene_folder(request.match_info["scene"])
    if folder is None:
        raise web.HTTPNotFound()
    png = await asyncio.to_thread(thumbnail_png, folder, request.match_info["kind"])
    if png is None:
        raise web.HTTPNotFound()
    return web.Response(body=png, content_type="image/png")


def serve_page(rig_file: Path, listen: str, *, simulate: bool = False, say: Callable[[str], None] = print) -> None:
    """Serve the field page of the rig in ``rig_file`` on ``listen`` (``HOST:PORT``) until Ctrl-C or SIGTERM. The
    page's token is the rig's (rig.toml's [server] token_file, else $DEFOCUS_TOKEN); a rig without one gets a new
    token, said once."""
    import ipaddress

    from capture_agent.connection import read_token
    from capture_agent.rig import read_rig

    rig = read_rig(rig_file)
    token, source = read_token(rig.token_file), str(rig.token_file or "$DEFOCUS_TOKEN")
    if token is None:
        token, source = secrets.token_urlsafe(18), "this run (printed here once)"
        say(f"token for the page: {token}")
    host, _, port = listen.rpartition(":")
    host = host.strip("[]")
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    app = make_app(FieldConsole(rig, simulate=simulate), token, loopback=loopback)
    shown = f"[{host}]" if ":" in host else host
    say(f"field page on http://{shown}:{port}/ (log in with the token from {source}; Ctrl-C stops)")
    web.run_app(app, host=host, port=int(port), print=None, handle_signals=True)


async def _solve(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].solve))


async def _fetch_result(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].result, request.match_info["job"]))


REPORT_POLICY = "default-src 'none'; img-src 'self'; style-src 'unsafe-inline'; frame-ancestors 'none'"
"""report.html is the depth server's page: its own styles, none of its scripts."""
RESULT_TYPES = {".png": "image/png", ".html": "text/html", ".json": "application/json"}


async def _result_file(request: web.Request) -> web.StreamResponse:
    path = request.app[CONSOLE].result_file(request.match_info["job"], request.match_info["name"])
    if path is None:
        raise web.HTTPNotFound()
    kind = RESULT_TYPES.get(path.suffix, "application/octet-stream")
    headers = {"Content-Type": kind, "Content-Security-Policy": REPORT_POLICY}
    if kind == "application/octet-stream":
        headers["Content-Disposition"] = f'attachment; filename="{path.name}"'
    return web.FileResponse(path, headers=headers)
