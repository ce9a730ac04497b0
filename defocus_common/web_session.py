"""The browser pages' one security layer (aiohttp), shared by the agent's field page and the server's results page.

In order: a loopback listener answers only to loopback host names (no DNS rebinding); every response carries a
strict Content-Security-Policy (scripts and styles from this server only, no framing); everything but the page,
its two static files and the login needs a session, which a rig's token buys (an HttpOnly, SameSite=Strict
cookie); every request that changes state also needs the session's CSRF token in ``X-CSRF-Token`` and, where the
browser sends one, an ``Origin`` of this server. A failed login waits :data:`FAILED_LOGIN_DELAY_S`, and a
listener compares at most :data:`MAX_FAILED_LOGINS` wrong tokens in :data:`FAILED_LOGIN_WINDOW_S` (then refuses
every login for a while that doubles each time, :class:`LoginLimit`). A session ends after
:attr:`SessionPolicy.idle_s` unused or :attr:`SessionPolicy.lifetime_s` after its login, and runs at most
:attr:`SessionPolicy.concurrent` requests at once, :attr:`SessionPolicy.per_s` a second beyond a burst of as many
(the others wait their turn): a flood from one browser cannot take the CPU from the server beside the page.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import secrets
import ssl
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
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
REPORT_POLICY = (
    "default-src 'none'; img-src 'self'; style-src 'unsafe-inline'; frame-ancestors 'none'; "
    "form-action 'none'; base-uri 'none'"
)
"""A result's report.html is the depth server's page: its own styles, none of its scripts."""
FAILED_LOGIN_DELAY_S = 0.5
MALFORMED_LOG_EVERY_S = 60.0
"""Malformed logins are logged in one line at most this often (the rig's log lives on an SD card)."""
SESSION_SCRIPT, SESSION_STYLE = "session.js", "session.css"
"""The pages' shared script (login form, fetch with the CSRF token) and style (job tables as cards on a phone),
served beside each page's own."""

MAX_FAILED_LOGINS = 10
FAILED_LOGIN_WINDOW_S = 1.0
LOCKOUT_FIRST_S, LOCKOUT_MAX_S = 1.0, 30.0
"""A listener that saw :data:`MAX_FAILED_LOGINS` wrong tokens in :data:`FAILED_LOGIN_WINDOW_S` refuses every login
for ``LOCKOUT_FIRST_S``, twice as long each time it happens again within ``LOCKOUT_MAX_S``, at most that."""
STREAM_PATHS = frozenset({"/api/events"})
"""Long-lived requests (event streams), not counted in a session's concurrent requests."""


@dataclass(frozen=True)
class SessionPolicy:
    """How long a session lives, in seconds, how many of its requests run at once and how many a second."""

    idle_s: float = 8 * 3600.0
    lifetime_s: float = 24 * 3600.0
    concurrent: int = 4
    per_s: float = 50.0

    def __post_init__(self) -> None:
        for name in ("idle_s", "lifetime_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"session {name.removesuffix('_s')} time must be > 0 s, got {getattr(self, name)}")


DEFAULT_POLICY = SessionPolicy()


def session_policy(idle_h: float, max_h: float) -> SessionPolicy:
    """The policy of ``--session-idle-h`` and ``--session-max-h``."""
    return SessionPolicy(idle_s=idle_h * 3600.0, lifetime_s=max_h * 3600.0)


@dataclass
class Session:
    """A logged-in browser: its rig, its CSRF token, when it logged in and was last used (monotonic s)."""

    rig: str
    csrf: str
    created: float
    used: float
    slots: asyncio.Semaphore
    allowance: float
    """Requests this session may start now without waiting (refills at the policy's ``per_s``)."""
    counted_at: float

    def expired(self, policy: SessionPolicy, now: float) -> bool:
        """Unused for longer than the policy's idle time, or older than its lifetime."""
        return now - self.used > policy.idle_s or now - self.created > policy.lifetime_s

    async def turn(self, policy: SessionPolicy) -> None:
        """Wait until this session may start one more request."""
        now = time.monotonic()
        self.allowance = min(policy.per_s, self.allowance + (now - self.counted_at) * policy.per_s) - 1
        self.counted_at = now
        if self.allowance < 0:
            await asyncio.sleep(-self.allowance / policy.per_s)


class LoginLimit:
    """The failed logins of one listener (:data:`MAX_FAILED_LOGINS` a window, then a doubling lockout)."""

    def __init__(self) -> None:
        self.failures: deque[float] = deque()
        self.locked_until, self.lockout_s = -math.inf, 0.0

    def wait_s(self, now: float) -> float:
        """0 when a token may be compared now, else the seconds until one may."""
        while self.failures and now - self.failures[0] >= FAILED_LOGIN_WINDOW_S:
            self.failures.popleft()
        if now < self.locked_until:
            return self.locked_until - now
        if len(self.failures) >= MAX_FAILED_LOGINS:
            recent = now - self.locked_until < LOCKOUT_MAX_S
            self.lockout_s = min(2 * self.lockout_s, LOCKOUT_MAX_S) if recent and self.lockout_s else LOCKOUT_FIRST_S
            self.locked_until = now + self.lockout_s
            self.failures.clear()
            logger.warning("%d failed logins in %.0f s: every login refused for %.0f s", MAX_FAILED_LOGINS,
                           FAILED_LOGIN_WINDOW_S, self.lockout_s)  # fmt: skip
            return self.lockout_s
        return 0.0

    def failed(self, now: float) -> None:
        self.failures.append(now)


Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]
SESSIONS = web.AppKey("sessions", dict)
"""Session id → :class:`Session`."""
POLICY = web.AppKey("policy", SessionPolicy)
LIMIT = web.AppKey("login_limit", LoginLimit)
SECURE = web.AppKey("secure", bool)
"""The page is served over TLS: its cookie is ``Secure``."""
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
    login: Callable[[str], str | None],
    *,
    loopback: bool,
    page_package: str,
    page: str,
    static: tuple[str, ...],
    policy: SessionPolicy = DEFAULT_POLICY,
    secure: bool = False,
) -> web.Application:
    """An application whose page is ``page`` and static files ``static`` (names in ``page_package``, and
    :data:`SESSION_SCRIPT`, :data:`SESSION_STYLE`), with the login, logout and session routes; ``login(token)``
    names the rig a token is for (None: refused); ``loopback``: the listener is on a loopback address; ``secure``:
    it speaks TLS."""
    app = web.Application(middlewares=[_guard])
    app[SESSIONS], app[LOGIN], app[LOOPBACK] = {}, login, loopback
    app[POLICY], app[LIMIT], app[SECURE] = policy, LoginLimit(), secure
    app[MALFORMED_LOGINS] = {"logged_at": -math.inf, "untold": 0}
    files = (*static, SESSION_SCRIPT, SESSION_STYLE)
    app[PUBLIC] = frozenset({("GET", "/"), ("POST", "/api/login"), *(("GET", f"/static/{n}") for n in files)})

    async def serve_page(request: web.Request) -> web.Response:
        return _text(page_package, page)

    async def serve_static(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name in (SESSION_SCRIPT, SESSION_STYLE):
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


def page_tls(cert: Path | None, key: Path | None) -> ssl.SSLContext | None:
    """The TLS context of a page served with ``cert`` and ``key`` (PEM files, ``--tls-cert`` and ``--tls-key``), None
    for plain HTTP; an InputError naming the flags when only one is given or they cannot be loaded."""
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise InputError("--tls-cert and --tls-key go together")
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        context.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as error:
        raise InputError(f"--tls-cert, --tls-key: cannot load {cert} and {key} ({describe(error)})") from None
    return context


def page_url(host: str, port: int, tls: bool) -> str:
    """How a browser reaches a page on ``host``:``port``."""
    shown = f"[{host}]" if ":" in host else host
    return f"{'https' if tls else 'http'}://{shown}:{port}/"


def plaintext_warning(listen: str, loopback: bool, tls: bool) -> str | None:
    """A warning for a page that listens beyond this machine without TLS (None where it does not)."""
    if loopback or tls:
        return None
    return (f"the page on {listen} speaks plain HTTP beyond this machine: anyone on that network can read the "
            "rig's token as a browser logs in, and then use it on the depth server; give --tls-cert and "
            "--tls-key")  # fmt: skip


def rig_of(request: web.Request) -> str:
    """The rig of the request's session (the guard has checked there is one)."""
    return request.app[SESSIONS][request.cookies[SESSION_COOKIE]].rig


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
        session = _check(request)
        if session is None or request.path in STREAM_PATHS:
            response = await handler(request)
        else:
            async with session.slots:
                await session.turn(request.app[POLICY])
                response = await handler(request)
    except web.HTTPException as error:
        response = web.Response(status=error.status, text=error.text, content_type=error.content_type)
        if "Retry-After" in error.headers:
            response.headers["Retry-After"] = error.headers["Retry-After"]
    except (InputError, OSError) as error:
        response = web.json_response({"error": describe(error)}, status=409 if isinstance(error, Conflict) else 400)
    for name, value in HEADERS.items():
        response.headers.setdefault(name, value)
    return response


def _check(request: web.Request) -> Session | None:
    """The request's session (None for a public route), or the HTTP refusal."""
    app = request.app
    if app[LOOPBACK] and request.url.host not in LOOPBACK_NAMES:
        raise refused(web.HTTPMisdirectedRequest, "this page answers on its loopback address only")
    if request.method not in ("GET", "HEAD"):
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            raise refused(web.HTTPForbidden, "a request from another site is refused")
    if (request.method, request.path) in app[PUBLIC]:
        return None
    key = request.cookies.get(SESSION_COOKIE, "")
    session = app[SESSIONS].get(key)
    if session is None:
        raise refused(web.HTTPUnauthorized, "log in with the rig's token first")
    now, policy = time.monotonic(), app[POLICY]
    if session.expired(policy, now):
        del app[SESSIONS][key]
        raise refused(web.HTTPUnauthorized, "the session has expired; log in with the rig's token again")
    if request.method not in ("GET", "HEAD") and not hmac.compare_digest(
        request.headers.get(CSRF_HEADER, ""), session.csrf
    ):
        raise refused(web.HTTPForbidden, f"missing or wrong {CSRF_HEADER} (reload the page)")
    session.used = now
    return session


def _token_text(given: object, app: web.Application) -> str | None:
    """The token a login offers, where it is one: a non-blank string that UTF-8 can encode, without the spaces around
    it. Anything else (a lone
    surrogate, a number) is refused as a wrong token is, and the log says so in at most one line a minute."""
    if isinstance(given, str) and given.strip():
        try:
            given.encode("utf-8")
            return given.strip()  # a pasted token's line end or spaces, on both pages alike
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
    app = request.app
    given = (await json_body(request)).get("token")
    now = time.monotonic()
    wait_s = app[LIMIT].wait_s(now)
    if wait_s > 0:  # refused before any comparison: a flood of guesses at any concurrency compares none
        error = refused(web.HTTPTooManyRequests, f"too many failed logins here; try again in {math.ceil(wait_s)} s")
        error.headers["Retry-After"] = str(math.ceil(wait_s))
        raise error
    token = _token_text(given, app)
    rig = app[LOGIN](token) if token is not None else None
    if rig is None:
        app[LIMIT].failed(now)
        await asyncio.sleep(FAILED_LOGIN_DELAY_S)
        raise refused(web.HTTPUnauthorized, "that is not a rig's token here")
    policy, sessions = app[POLICY], app[SESSIONS]
    for key in [k for k, s in sessions.items() if s.expired(policy, now)]:  # the ended ones go at each login
        del sessions[key]
    key, csrf = secrets.token_urlsafe(32), secrets.token_urlsafe(32)
    sessions[key] = Session(rig, csrf, now, now, asyncio.Semaphore(policy.concurrent), policy.per_s, now)
    response = web.json_response({"csrf": csrf, "rig": rig})
    response.set_cookie(SESSION_COOKIE, key, httponly=True, samesite="Strict", path="/", secure=app[SECURE],
                        max_age=int(policy.lifetime_s))  # fmt: skip
    return response


async def _logout(request: web.Request) -> web.Response:
    request.app[SESSIONS].pop(request.cookies.get(SESSION_COOKIE, ""), None)
    response = web.json_response({"ok": True})
    response.del_cookie(SESSION_COOKIE, path="/")
    return response


async def _session(request: web.Request) -> web.Response:
    session = request.app[SESSIONS][request.cookies[SESSION_COOKIE]]
    return web.json_response({"csrf": session.csrf, "rig": session.rig})
