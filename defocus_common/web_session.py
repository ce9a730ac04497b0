"""The browser pages' one security layer (aiohttp), shared by the agent's field page and the server's results page.

In order: a loopback listener answers only to loopback host names (no DNS rebinding); every response carries a
strict Content-Security-Policy (scripts and styles from this server only, no framing); everything but the page,
its two static files and the login needs a session, which a rig's token buys (an HttpOnly, SameSite=Strict
cookie); every request that changes state also needs the session's CSRF token in ``X-CSRF-Token`` and, where the
browser sends one, an ``Origin`` of this server. A failed login waits :data:`FAILED_LOGIN_DELAY_S`.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import secrets
import time
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import web

from defocus_common.cli.args import describe
from defocus_common.errors import InputError

logger = logging.getLogger(__name__)

SESSION_COOKIE = "defocus_session"
CSRF_HEADER = "X-CSRF-Token"
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1", "[::1]"})
STATIC_TYPES = {".js": "application/javascript", ".css": "text/css", ".html": "text/html"}
HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}
REPORT_POLICY = "default-src 'none'; img-src 'self'; style-src 'unsafe-inline'; frame-ancestors 'none'"
"""A result's report.html is the depth server's page: its own styles, none of its scripts."""
FAILED_LOGIN_DELAY_S = 0.5
MALFORMED_LOG_EVERY_S = 60.0
"""Malformed logins are logged in one line at most this often (the rig's log lives on an SD card)."""
SESSION_SCRIPT = "session.js"
"""The pages' shared script (login form, fetch with the CSRF token), served beside each page's own."""

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]
SESSIONS = web.AppKey("sessions", dict)
"""Session id → (the rig it is for, its CSRF token)."""
LOGIN = web.AppKey("login", object)
"""token → the rig it is for, or None."""
LOOPBACK = web.AppKey("loopback", bool)
PUBLIC = web.AppKey("public", frozenset)
MALFORMED_LOGINS = web.AppKey("malformed_logins", dict)
"""``logged_at``: when the last line about a malformed login was logged (monotonic s); ``untold``: how many came
since."""
"""(method, path) pairs open without a session: the page, its static files, the login."""


class Conflict(InputError):
    """What was asked cannot be done now (a capture running, a job that has ended): HTTP 409."""


def session_app(
    login: Callable[[str], str | None], *, loopback: bool, page_package: str, page: str, static: tuple[str, ...]
) -> web.Application:
    """An application whose page is ``page`` and static files ``static`` (names in ``page_package``, and
    :data:`SESSION_SCRIPT`), with the login, logout and session routes; ``login(token)`` names the rig a token is
    for (None: refused); ``loopback``: the listener is on a loopback address."""
    app = web.Application(middlewares=[_guard])
    app[SESSIONS], app[LOGIN], app[LOOPBACK] = {}, login, loopback
    app[MALFORMED_LOGINS] = {"logged_at": -math.inf, "untold": 0}
    files = (*static, SESSION_SCRIPT)
    app[PUBLIC] = frozenset({("GET", "/"), ("POST", "/api/login"), *(("GET", f"/static/{n}") for n in files)})

    async def serve_page(request: web.Request) -> web.Response:
        return _text(page_package, page)

    async def serve_static(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name == SESSION_SCRIPT:
            return _text("defocus_common", name)
        if name not in static:
            raise web.HTTPNotFound()
        return _text(page_package, name)

    app.router.add_get("/", serve_page)
    app.router.add_get("/static/{name}", serve_static)
    app.router.add_post("/api/login", _login)
    app.router.add_post("/api/logout", _logout)
    app.router.add_get("/api/session", _session)
    return app


RESULT_TYPES = {".png": "image/png", ".html": "text/html", ".json": "application/json"}


def result_file_response(path: Path) -> web.FileResponse:
    """A result file as a browser should take it: pictures and the report shown (the report without its script,
    :data:`REPORT_POLICY`), anything else downloaded."""
    kind = RESULT_TYPES.get(path.suffix, "application/octet-stream")
    headers = {"Content-Type": kind, "Content-Security-Policy": REPORT_POLICY}
    if kind == "application/octet-stream":
        headers["Content-Disposition"] = f'attachment; filename="{path.name}"'
    return web.FileResponse(path, headers=headers)


def listen_address(listen: str) -> tuple[str, int, bool]:
    """A page's ``HOST:PORT`` (``[::1]:8470`` for IPv6) as (host, port, whether it is this machine only)."""
    import ipaddress

    host, _, port = listen.rpartition(":")
    host = host.strip("[]")
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    return host, int(port), loopback


def rig_of(request: web.Request) -> str:
    """The rig of the request's session (the guard has checked there is one)."""
    return request.app[SESSIONS][request.cookies[SESSION_COOKIE]][0]


async def json_body(request: web.Request) -> dict[str, Any]:
    """The request's JSON object body; 415 for another type (a cross-site form cannot send JSON), 400 for bad JSON."""
    if request.content_type != "application/json":
        raise refused(web.HTTPUnsupportedMediaType, "send JSON (Content-Type: application/json)")
    try:
        body = await request.json()
    except ValueError:
        raise refused(web.HTTPBadRequest, "the body is not JSON") from None
    if not isinstance(body, dict):
        raise refused(web.HTTPBadRequest, "the body must be a JSON object")
    return body


def refused(kind: type[web.HTTPException], message: str) -> web.HTTPException:
    return kind(text=json.dumps({"error": message}), content_type="application/json")


def _text(package: str, name: str) -> web.Response:
    kind = STATIC_TYPES[name[name.rindex(".") :]]
    text = resources.files(package).joinpath(name).read_text(encoding="utf-8")
    return web.Response(text=text, content_type=kind, charset="utf-8")


@web.middleware
async def _guard(request: web.Request, handler: Handler) -> web.StreamResponse:
    try:
        _check(request)
        response = await handler(request)
    except web.HTTPException as error:
        response = web.Response(status=error.status, text=error.text, content_type=error.content_type)
    except (InputError, OSError) as error:
        response = web.json_response({"error": describe(error)}, status=409 if isinstance(error, Conflict) else 400)
    for name, value in HEADERS.items():
        response.headers.setdefault(name, value)
    return response


def _check(request: web.Request) -> None:
    app = request.app
    if app[LOOPBACK] and request.url.host not in LOOPBACK_NAMES:
        raise refused(web.HTTPMisdirectedRequest, "this page answers on its loopback address only")
    if request.method not in ("GET", "HEAD"):
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            raise refused(web.HTTPForbidden, "a request from another site is refused")
    if (request.method, request.path) in app[PUBLIC]:
        return
    session = app[SESSIONS].get(request.cookies.get(SESSION_COOKIE, ""))
    if session is None:
        raise refused(web.HTTPUnauthorized, "log in with the rig's token first")
    if request.method not in ("GET", "HEAD") and not hmac.compare_digest(
        request.headers.get(CSRF_HEADER, ""), session[1]
    ):
        raise refused(web.HTTPForbidden, f"missing or wrong {CSRF_HEADER} (reload the page)")


def _token_text(given: object, app: web.Application) -> str | None:
    """The token a login offers, where it is one: a non-empty string that UTF-8 can encode. Anything else (a lone
    surrogate, a number) is refused as a wrong token is, and the log says so in at most one line a minute."""
    if isinstance(given, str) and given:
        try:
            given.encode("utf-8")
            return given
        except UnicodeEncodeError:
            pass
    record, now = app[MALFORMED_LOGINS], time.monotonic()
    if now - record["logged_at"] < MALFORMED_LOG_EVERY_S:
        record["untold"] += 1
    else:
        more = f" (and {record['untold']} more since the last line)" if record["untold"] else ""
        logger.warning("a login offered a malformed token (not a UTF-8 string)%s; refused as a wrong one", more)
        record.update(logged_at=now, untold=0)
    return None


async def _login(request: web.Request) -> web.Response:
    token = _token_text((await json_body(request)).get("token"), request.app)
    rig = request.app[LOGIN](token) if token is not None else None
    if rig is None:
        await asyncio.sleep(FAILED_LOGIN_DELAY_S)
        raise refused(web.HTTPUnauthorized, "that is not a rig's token here")
    session, csrf = secrets.token_urlsafe(32), secrets.token_urlsafe(32)
    request.app[SESSIONS][session] = (rig, csrf)
    response = web.json_response({"csrf": csrf, "rig": rig})
    response.set_cookie(SESSION_COOKIE, session, httponly=True, samesite="Strict", path="/")
    return response


async def _logout(request: web.Request) -> web.Response:
    request.app[SESSIONS].pop(request.cookies.get(SESSION_COOKIE, ""), None)
    response = web.json_response({"ok": True})
    response.del_cookie(SESSION_COOKIE, path="/")
    return response


async def _session(request: web.Request) -> web.Response:
    rig, csrf = request.app[SESSIONS][request.cookies[SESSION_COOKIE]]
    return web.json_response({"csrf": csrf, "rig": rig})
