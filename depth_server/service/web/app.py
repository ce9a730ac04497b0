"""The results page's application: the scenes, jobs and results of the session's rig, behind the pages' one
security layer (:mod:`defocus_common.web_session`) and with the gRPC API's rig isolation: every lookup goes through
the job queue and the scene store with the session's rig, so another rig's job is as unknown here as over gRPC.
Result files are found by name in the job's result listing, never by joining a path from the request."""

from __future__ import annotations

import asyncio
from typing import Any

from aiohttp import web

from defocus_common.ids import RigName
from defocus_common.results import ResultSummary, result_file, result_paths
from defocus_common.web_session import (
    DEFAULT_POLICY,
    Conflict,
    SessionPolicy,
    result_file_response,
    rig_of,
    session_app,
)
from depth_server.service.auth import Authenticator
from depth_server.service.errors import FailedPrecondition, InvalidArgument, NotFound, PermissionDenied
from depth_server.service.job_record import JobRecord, JobState
from depth_server.service.jobs import MAX_PAGE_SIZE, JobQueue
from depth_server.service.scenes import SceneStore

JOBS = web.AppKey("jobs", JobQueue)
SCENES = web.AppKey("scenes", SceneStore)


def make_app(
    jobs: JobQueue,
    scenes: SceneStore,
    auth: Authenticator,
    *,
    loopback: bool,
    policy: SessionPolicy = DEFAULT_POLICY,
    secure: bool = False,
) -> web.Application:
    """The results page over the server's own job queue and scene store; ``auth`` maps a token to its rig;
    ``secure``: served over TLS."""

    def login(token: str) -> str | None:
        return auth.rig([("authorization", f"Bearer {token}")])

    app = session_app(login, loopback=loopback, page_package="depth_server.service.web", page="page.html",
                      static=("page.js", "page.css"), policy=policy, secure=secure)  # fmt: skip
    app[JOBS], app[SCENES] = jobs, scenes
    app.router.add_get("/api/jobs", _jobs)
    app.router.add_get("/api/scenes", _scenes)
    app.router.add_post("/api/jobs/{job}/cancel", _cancel)
    app.router.add_get("/api/jobs/{job}/summary", _summary)
    app.router.add_get("/results/{job}/{name}", _result_file)
    return app


def _job(record: JobRecord, files: list[str]) -> dict[str, Any]:
    return {"job_id": record.job_id, "scene_id": record.scene_id, "state": record.state, "error": record.error,
            "stage": record.stage, "step": record.step, "steps": record.steps, "created_at": record.created_at,
            "finished_at": record.finished_at, "attempts": record.attempts, "files": files}  # fmt: skip


def _files(jobs: JobQueue, record: JobRecord) -> list[str]:
    return [p.name for p in result_paths(jobs.result_dir(record.job_id))] if record.state == JobState.FINISHED else []


def _finished(request: web.Request) -> JobRecord:
    record = _record(request)
    if record.state != JobState.FINISHED:
        raise Conflict(f"job {record.job_id} is {record.state}, not finished")
    return record


async def _jobs(request: web.Request) -> web.Response:
    jobs = request.app[JOBS]

    def listing() -> list[dict[str, Any]]:
        found, token = [], ""
        while True:
            page, token = jobs.list(rig_of(request), MAX_PAGE_SIZE, token)
            found += [_job(record, _files(jobs, record)) for record, _ in page]
            if not token:
                return found

    return web.json_response({"rig": rig_of(request), "jobs": await asyncio.to_thread(listing)})


async def _scenes(request: web.Request) -> web.Response:
    return web.json_response({"scenes": request.app[SCENES].scene_ids(RigName(rig_of(request)))})


def _record(request: web.Request) -> JobRecord:
    try:
        return request.app[JOBS].get(rig_of(request), request.match_info["job"])
    except (NotFound, PermissionDenied, InvalidArgument):  # another rig's job is as unknown as none
        raise web.HTTPNotFound() from None


async def _cancel(request: web.Request) -> web.Response:
    record = _record(request)
    try:
        cancelled = await asyncio.to_thread(request.app[JOBS].cancel, rig_of(request), record.job_id)
    except FailedPrecondition as error:
        raise Conflict(str(error)) from None
    return web.json_response(_job(cancelled, []))


async def _summary(request: web.Request) -> web.Response:
    record = _finished(request)
    summary = await asyncio.to_thread(ResultSummary.from_folder, request.app[JOBS].result_dir(record.job_id))
    return web.json_response({**summary.to_json(), "lines": summary.lines()})


async def _result_file(request: web.Request) -> web.StreamResponse:
    record = _record(request)
    path = result_file(request.app[JOBS].result_dir(record.job_id), request.match_info["name"])
    if path is None or record.state != JobState.FINISHED:
        raise web.HTTPNotFound()
    return result_file_response(path)
