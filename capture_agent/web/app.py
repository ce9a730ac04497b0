"""``capture-agent ui``: the field page, an aiohttp application over a :class:`~capture_agent.web.console.FieldConsole`
behind the pages' one security layer (:mod:`defocus_common.web_session`): the rig's token buys a session; files are
found by name in the spool's listing, never by joining a path from the request; the page shows every string with
``textContent``."""

from __future__ import annotations

import asyncio
import hmac
import json
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Any

from aiohttp import web

from capture_agent.rig import parse_focus_step
from capture_agent.web.console import FieldConsole
from capture_agent.web.thumbnails import thumbnail_png
from defocus_common.errors import InputError
from defocus_common.web_session import (
    DEFAULT_POLICY,
    HEADERS,
    SessionPolicy,
    json_body,
    result_file_response,
    session_app,
)

CONSOLE = web.AppKey("console", FieldConsole)
TASKS = web.AppKey("tasks", set)
"""The captures and uploads running (kept referenced until they end)."""


def make_app(
    console: FieldConsole,
    token: str,
    *,
    loopback: bool = True,
    policy: SessionPolicy = DEFAULT_POLICY,
    secure: bool = False,
) -> web.Application:
    """The field page's application. ``token``: what a browser presents to log in (the rig's); ``loopback``: the
    listener is on a loopback address, so only loopback host names are answered; ``secure``: served over TLS."""
    if len(token) < 16:
        raise InputError("the page's token must be at least 16 characters")

    def login(given: str) -> str | None:
        return "rig" if hmac.compare_digest(given.encode(), token.encode()) else None

    app = session_app(login, loopback=loopback, page_package="capture_agent.web", page="page.html",
                      static=("page.js", "page.css"), policy=policy, secure=secure)  # fmt: skip
    app[CONSOLE], app[TASKS] = console, set()
    app.router.add_get("/api/state", _state)
    app.router.add_get("/api/events", _events)
    app.router.add_get("/api/jobs", _jobs)
    app.router.add_get("/api/camera", _camera)
    app.router.add_post("/api/capture", _capture)
    app.router.add_post("/api/upload", _upload)
    app.router.add_post("/api/solve", _solve)
    app.router.add_post("/api/results/{job}", _fetch_result)
    app.router.add_get("/thumb/{scene}/{kind}", _thumbnail)
    app.router.add_get("/results/{job}/{name}", _result_file)
    app.on_startup.append(_bind)
    app.on_shutdown.append(_close)
    return app


async def _bind(app: web.Application) -> None:
    app[CONSOLE].bind(asyncio.get_running_loop())


async def _close(app: web.Application) -> None:
    app[CONSOLE].close()  # the event streams end, so the server stops at once


async def _state(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].state))


async def _jobs(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].jobs))


async def _camera(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].camera))


async def _events(request: web.Request) -> web.StreamResponse:
    response = web.StreamResponse(headers={"Content-Type": "text/event-stream", **HEADERS})
    await response.prepare(request)
    await response.write(b": connected\n\n")
    async for event in request.app[CONSOLE].subscribe():
        heartbeat = event["kind"] == "heartbeat"
        await response.write(b": heartbeat\n\n" if heartbeat else f"data: {json.dumps(event)}\n\n".encode())
    return response


def _start(request: web.Request, what: str, work: Callable[[], Any]) -> web.Response:
    request.app[CONSOLE].reserve(what)  # Busy while one runs
    task = asyncio.ensure_future(asyncio.to_thread(work))
    request.app[TASKS].add(task)
    task.add_done_callback(request.app[TASKS].discard)
    return web.json_response({"started": True}, status=202)


async def _capture(request: web.Request) -> web.Response:
    body = await json_body(request)
    name, focus_step = body.get("scene"), body.get("focus_step")
    if not isinstance(name, str) or not name.strip() or len(name) > 64:
        raise InputError("scene: give the scene a name of 1 to 64 characters")
    if focus_step is not None:
        parse_focus_step(focus_step, "focus_step")  # refused here, before the capture is reserved
    return _start(request, "capture",
                  lambda: request.app[CONSOLE].capture(name, focus_step=focus_step, reserved=True))  # fmt: skip


async def _upload(request: web.Request) -> web.Response:
    return _start(request, "upload", lambda: request.app[CONSOLE].upload(reserved=True))


async def _solve(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].solve))


async def _fetch_result(request: web.Request) -> web.Response:
    return web.json_response(await asyncio.to_thread(request.app[CONSOLE].result, request.match_info["job"]))


async def _thumbnail(request: web.Request) -> web.Response:
    folder = request.app[CONSOLE].scene_folder(request.match_info["scene"])
    if folder is None:
        raise web.HTTPNotFound()
    png = await asyncio.to_thread(thumbnail_png, folder, request.match_info["kind"])
    if png is None:
        raise web.HTTPNotFound()
    return web.Response(body=png, content_type="image/png")


async def _result_file(request: web.Request) -> web.StreamResponse:
    path = request.app[CONSOLE].result_file(request.match_info["job"], request.match_info["name"])
    if path is None:
        raise web.HTTPNotFound()
    return result_file_response(path)


def serve_page(
    rig_file: Path,
    listen: str,
    *,
    simulate: bool = False,
    policy: SessionPolicy = DEFAULT_POLICY,
    tls_cert: Path | None = None,
    tls_key: Path | None = None,
    say: Callable[[str], None] = print,
    warn: Callable[[str], None] = print,
) -> None:
    """Serve the field page of the rig in ``rig_file`` on ``listen`` (``HOST:PORT``) until Ctrl-C or SIGTERM, over
    TLS when given ``tls_cert`` and ``tls_key``. The page's token is the rig's (rig.toml's [server] token_file, else
    $DEFOCUS_TOKEN); a rig without one gets a new token, said once."""
    from capture_agent.connection import read_token
    from capture_agent.rig import read_rig
    from defocus_common.web_session import listen_address, page_tls, page_url, plaintext_warning

    rig = read_rig(rig_file)
    tls = page_tls(tls_cert, tls_key)
    token, source = read_token(rig.token_file), str(rig.token_file or "$DEFOCUS_TOKEN")
    if token is None:
        token, source = secrets.token_urlsafe(18), "this run (printed here once)"
        say(f"token for the page: {token}")
    host, port, loopback = listen_address(listen)
    app = make_app(FieldConsole(rig, simulate=simulate), token, loopback=loopback, policy=policy,
                   secure=tls is not None)  # fmt: skip
    if (warning := plaintext_warning(listen, loopback, tls is not None)) is not None:
        warn(warning)
    say(f"field page on {page_url(host, port, tls is not None)} (log in with the token from {source}; Ctrl-C stops)")
    # handler_cancellation: a closed connection ends its handler at once, so a closed event stream drops its
    # subscriber then, not at its next event
    web.run_app(app, host=host, port=port, ssl_context=tls, print=None, handle_signals=True,
                handler_cancellation=True)  # fmt: skip
