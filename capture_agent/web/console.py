"""What the field page shows and does, without the web: the rig's devices and bracket, one capture at a time with its
per-frame progress, the spool, uploads, and the server's jobs for this rig. Every change is an event
(:meth:`FieldConsole.subscribe`); the blocking work (devices, decoding, gRPC) runs in worker threads.
"""

from __future__ import annotations

import asyncio
import dataclasses
import threading
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any, TypeVar

from capture_agent.client import DepthClient, RetryPolicy
from capture_agent.connection import ConnectionOptions, ServerRefused, connect
from capture_agent.job_status import JobNotFinished, JobState
from capture_agent.rig import Rig, parse_focus_step
from capture_agent.spool import Spool, upload_pending
from capture_agent.web.thumbnails import thumbnail_kinds
from defocus_common.cli.args import describe
from defocus_common.errors import InputError
from defocus_common.ids import JOB_ID
from defocus_common.results import ResultSummary, result_file, result_paths
from defocus_common.solve_options import SolveRequest
from defocus_common.web_session import Conflict

T = TypeVar("T")
SERVER_TIMEOUT_S = 5.0
"""A call to the depth server waits this long (and is tried twice) before the page says the server is away; the
page asks again at its next refresh or button."""


EVENT_HEARTBEAT_S = 15.0
"""An event stream with nothing to say writes a comment this often: a reader gone without closing (a phone that
left the Wi-Fi) is found by the write that fails."""


class ServerAway(Exception):
    """The depth server did not answer or refused; the message says why, in the user's words."""


class Busy(Conflict):
    """A capture or an upload is already running: one at a time."""


@dataclasses.dataclass
class Activity:
    """What runs now (``capture`` or ``upload``, or ""), its stage and steps, and how the last one ended."""

    running: str = ""
    stage: str = ""
    done: int = 0
    total: int = 0
    started_at: float = 0.0
    last: dict[str, Any] = dataclasses.field(default_factory=dict)


class FieldConsole:
    """The rig behind the page. ``simulate``: the simulated rig on the shipped RGB-D frame instead of hardware."""

    def __init__(self, rig: Rig, *, simulate: bool = False, server: ConnectionOptions | None = None) -> None:
        self.rig, self.simulate = rig, simulate
        self.server = server or ConnectionOptions(
            rig_file=rig.path, timeout_s=SERVER_TIMEOUT_S, keepalive_s=5.0, retry=RetryPolicy(attempts=2)
        )
        self.spool = Spool(rig.spool_dir)
        self.activity = Activity()
        self.last_capture: dict[str, Any] = {}
        self.server_state: dict[str, Any] = {"reachable": None, "detail": "not asked yet"}
        self._lock = threading.Lock()
        self._solve_lock = threading.Lock()
        self._solves: dict[str, str] = {}
        """Server scene id → the job this page last submitted for its default solve."""
        self._fetching: dict[str, threading.Lock] = {}
        """Job id → the lock its result's fetch holds."""
        self._subscribers: set[asyncio.Queue[dict[str, Any] | None]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None

    # --- events -------------------------------------------------------------------------------

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """The loop whose subscribers get events sent from worker threads."""
        self._loop = loop

    async def subscribe(self, heartbeat_s: float = EVENT_HEARTBEAT_S) -> AsyncIterator[dict[str, Any]]:
        """Every event from now on: ``{"kind": "progress"|"state", ...}``, and ``{"kind": "heartbeat"}`` after
        ``heartbeat_s`` without one (so that a stream whose reader has gone is found by its next write)."""
        queue: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue(maxsize=256)
        self._subscribers.add(queue)
        try:
            while True:
                try:
                    event = await asyncio.wait_for(queue.get(), heartbeat_s)
                except TimeoutError:
                    event = {"kind": "heartbeat"}
                if event is None:
                    return
                yield event
        finally:
            self._subscribers.discard(queue)

    def close(self) -> None:
        """End every subscription (the server is stopping); call it on the loop."""
        for queue in list(self._subscribers):
            _offer(queue, None)

    def _emit(self, event: dict[str, Any]) -> None:
        if self._loop is None:
            return
        for queue in list(self._subscribers):
            self._loop.call_soon_threadsafe(_offer, queue, event)

    # --- what the page reads ------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """Devices, bracket, spool, the running activity, the last capture and the server, as JSON values."""
        from capture_agent.devices import detect_devices

        simulated = {"camera": "simulated DSLR", "realsense": "simulated RealSense"}
        devices = simulated if self.simulate else detect_devices()
        spool = self.spool.state()
        bracket = self.rig.bracket
        return {
            "rig": str(self.rig.path),
            "simulated": self.simulate,
            "devices": devices,
            "bracket": {"f_numbers": list(bracket.f_numbers), "iso": bracket.iso,
                        "base_exposure_s": bracket.base_exposure_s,
                        "lens_mm": self.rig.lens.focal_length_m * 1000, "focus_m": self.rig.lens.focus_distance_m,
                        "focus_step": str(bracket.focus_step or "off")},
            "spool": {"dir": str(self.spool.root), **spool.to_json()},
            "activity": dataclasses.asdict(self.activity),
            "last_capture": self.last_capture,
            "server": dict(self.server_state),
        }  # fmt: skip

    def camera(self) -> dict[str, Any]:
        """The camera's details (battery, lens, mode, … where it reports them; blocking: it opens the camera), or
        why not; refused while a capture holds the camera."""
        from capture_agent.camera.base import CameraError
        from capture_agent.devices import camera_details

        if self.activity.running == "capture":
            raise Busy("the capture holds the camera; ask again once it ends")
        if self.simulate:
            return {"ok": True, "details": {"camera": "simulated DSLR (no settings to report)"}}
        try:
            return {"ok": True, "details": camera_details()}
        except (CameraError, OSError) as error:
            return {"ok": False, "error": describe(error)}

    def scene_folder(self, scene_id: str) -> Path | None:
        """The spool's folder of ``scene_id`` (pending/ or done/), found by listing, never by joining a path."""
        spool = self.spool.state()
        return next((p for p in [*spool.pending, *spool.done] if p.name == scene_id), None)

    # --- what the page does -------------------------------------------------------------------

    def reserve(self, what: str) -> None:
        """Mark ``what`` (``capture`` or ``upload``) running, so that a second one is refused (:class:`Busy`) from
        now on, before its thread starts; the call that runs it then passes ``reserved=True``."""
        with self._lock:
            if self.activity.running:
                raise Busy(f"a {self.activity.running} is running; wait for it to end")
            self.activity = Activity(running=what, started_at=time.time(), last=self.activity.last)
        self._emit({"kind": "state"})

    def _end(self, outcome: dict[str, Any]) -> None:
        with self._lock:
            self.activity = Activity(last=outcome)
        self._emit({"kind": "state"})

    def _progress(self, stage: str, done: int, total: int) -> None:
        self.activity.stage, self.activity.done, self.activity.total = stage, done, total
        self._emit({"kind": "progress", "stage": stage, "done": done, "total": total})

    def capture(self, name: str, *, focus_step: str | None = None, reserved: bool = False) -> dict[str, Any]:
        """Bracket one scene into the spool, as ``capture-agent capture`` does (blocking: run it in a thread).
        ``focus_step``: "near 2", "far 1", "off", … as ``--focus-step`` takes it (None: rig.toml's)."""
        from capture_agent.capture import capture_scene, left_by_interrupt
        from capture_agent.devices import open_devices

        if not isinstance(name, str) or not name.strip():
            raise InputError("scene: a name for the scene is needed (letters, digits, . _ -)")
        rig = self.rig
        if focus_step is not None:
            step = parse_focus_step(focus_step, "focus_step")
            rig = dataclasses.replace(rig, bracket=dataclasses.replace(rig.bracket, focus_step=step))
        if not reserved:
            self.reserve("capture")
        before = set(self.spool.state().partial)
        try:
            camera, depth, settings = open_devices(rig, simulate=self.simulate, say=lambda line: None)
            try:
                report = capture_scene(camera, depth, settings, self.spool, name, progress=self._progress)
            finally:
                camera.close()
        except Exception as error:
            outcome = {"what": "capture", "ok": False, "error": describe(error),
                       "kept": left_by_interrupt(self.spool, before)}  # fmt: skip
            self._end(outcome)
            return outcome
        outcome = {"what": "capture", "ok": True, "scene_id": report.scene_id, "warnings": report.warnings,
                   "seconds": report.timings.get("total_s", 0.0),
                   "frames": thumbnail_kinds(report.scene_dir)}  # fmt: skip
        self.last_capture = outcome
        self._end(outcome)
        return outcome

    def upload(self, *, reserved: bool = False) -> dict[str, Any]:
        """Upload every pending scene (blocking); the server away is an outcome, not an error."""
        if not reserved:
            self.reserve("upload")
        sent: list[dict[str, str]] = []
        skipped: list[dict[str, str]] = []

        def upload_all(client: DepthClient) -> None:
            def send(path: Path) -> str:
                return client.upload(path, lambda done, total: self._progress(f"upload {path.name}", done, total))

            upload_pending(self.spool, send, lambda path, sid: sent.append({"scene": path.name, "scene_id": sid}),
                           lambda path, reason: skipped.append({"scene": path.name, "reason": reason}))  # fmt: skip

        try:
            self._ask(upload_all, lambda _: "upload accepted")
        except ServerAway as away:
            outcome = {"what": "upload", "ok": False, "error": str(away), "uploaded": sent, "skipped": skipped}
        else:
            outcome = {"what": "upload", "ok": True, "uploaded": sent, "skipped": skipped}
        self._end(outcome)
        return outcome

    def jobs(self) -> dict[str, Any]:
        """This rig's jobs on the server (blocking), or why the server did not answer."""
        try:
            statuses = self._ask(lambda client: [s.to_json() for s in client.jobs()], lambda s: f"{len(s)} job(s)")
        except ServerAway as away:
            return {"reachable": False, "error": str(away), "jobs": []}
        return {"reachable": True, "jobs": statuses}

    def solve(self) -> dict[str, Any]:
        """Submit the default solve of the most recent upload (blocking); its job id, or why not. While the job this
        page submitted for that scene is queued or running, a repeated click gets the same job."""
        with self._solve_lock:
            uploaded = self.spool.uploaded()
            if not uploaded:
                raise InputError("nothing uploaded yet: capture, then Upload now")
            scene_id = uploaded[-1][1]
            known = self._solves.get(scene_id)

            def submit(client: DepthClient) -> tuple[str, bool]:
                if known is not None and not client.status(known).state.ended:
                    return known, False
                return client.submit(scene_id, SolveRequest()), True

            try:
                job_id, new = self._ask(submit, lambda j: f"job {j[0]} {'submitted' if j[1] else 'still on its way'}")
            except ServerAway as away:
                return {"ok": False, "error": str(away)}
            self._solves[scene_id] = job_id
        return {"ok": True, "job_id": job_id, "scene_id": scene_id, "new": new}

    def result(self, job_id: str) -> dict[str, Any]:
        """A finished job's result files, fetched once into the spool's ``results/<job id>/`` (blocking); their
        summary. Refused for an id that is not a job id, or a job that has not finished. Concurrent calls for one
        job fetch it once: the others wait for that fetch."""
        if not JOB_ID.fullmatch(job_id):
            raise InputError("job: a job id is 32 hex digits")
        folder = self._results / job_id
        with self._lock:
            job_lock = self._fetching.setdefault(job_id, threading.Lock())
        with job_lock:
            if not (folder / "solve.json").is_file():

                def fetch(client: DepthClient) -> None:
                    status = client.status(job_id)
                    if status.state != JobState.FINISHED:
                        raise JobNotFinished(job_id, status)
                    client.result(job_id, folder)

                try:
                    self._ask(fetch, lambda _: f"result of {job_id} fetched")
                except (ServerAway, JobNotFinished) as error:
                    return {"ok": False, "error": describe(error)}
        summary = ResultSummary.from_folder(folder)
        return {"ok": True, "job_id": job_id, "files": [p.name for p in result_paths(folder)], **summary.to_json(),
                "lines": summary.lines()}  # fmt: skip

    def result_file(self, job_id: str, name: str) -> Path | None:
        """A fetched result's file by name, found by listing the result folder (None: no such file)."""
        return result_file(self._results / job_id, name) if JOB_ID.fullmatch(job_id) else None

    @property
    def _results(self) -> Path:
        return self.spool.root / "results"

    def _ask(self, call: Callable[[DepthClient], T], said: Callable[[T], str]) -> T:
        """``call(client)`` on the rig's depth server, its answer recorded as the server's state (``said``); the
        server away or refusing raises :class:`ServerAway` with the reason, recorded too."""
        try:
            with connect(self.server, say=lambda line: None, rig=self.rig) as client:
                answer = call(client)
        except (ServerRefused, InputError, OSError) as error:
            self._server(False, describe(error))
            raise ServerAway(describe(error)) from None
        self._server(True, said(answer))
        return answer

    def _server(self, reachable: bool, detail: str) -> None:
        changed = self.server_state.get("reachable") != reachable
        self.server_state = {"reachable": reachable, "detail": detail, "at": time.time()}
        if changed:
            self._emit({"kind": "state"})


def _offer(queue: asyncio.Queue[dict[str, Any] | None], event: dict[str, Any] | None) -> None:
    if queue.full():  # a page that stopped reading: it reloads the state on its next event
        queue.get_nowait()
    queue.put_nowait(event)
