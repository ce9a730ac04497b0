"""A durable job queue: records on disk, one worker thread per device, restart-safe.

    DATA/jobs/<job id>.json     the record, rewritten atomically at every change of state
    DATA/results/<job id>/      the result files, published by one rename when the job finishes

On start every job that was queued or running is queued again (running ones start over), so a
server killed mid-job finishes it after the restart; finished results stay fetchable.
"""

from __future__ import annotations

import asyncio
import json
import logging
import shutil
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from google.protobuf import json_format

from defocus.v1 import depth_service_pb2 as pb
from defocus_common.files import write_atomic
from defocus_common.solve_options import SolveRequest
from defocus_common.wire import request_from_proto
from depth_server.service.errors import (
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    ResourceExhausted,
)
from depth_server.service.scenes import SceneStore

log = logging.getLogger("depth_server.jobs")
STATES = ("queued", "running", "finished", "failed", "cancelled")
DONE = ("finished", "failed", "cancelled")


@dataclass(frozen=True)
class JobRecord:
    job_id: str
    rig: str
    scene_id: str
    options: dict[str, Any]  # the wire SolveOptions as JSON
    state: str = "queued"
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    error: str = ""
    iteration: int = 0
    iterations: int = 0
    attempts: int = 0


@dataclass(frozen=True)
class JobEvent:
    record: JobRecord
    queue_position: int
    progress: Any = None  # depth_server.solve.Progress on per-iteration events


class JobCancelled(Exception):
    pass


class JobInterrupted(Exception):
    """The server is shutting down; the job goes back to the queue."""


Runner = Callable[[Path, Path, SolveRequest, str, Callable[[Any], None]], None]


def run_solve(
    scene_dir: Path, out_dir: Path, request: SolveRequest, device: str, progress: Callable[[Any], None]
) -> None:
    from depth_server.scene_solve import solve_scene_dir

    solve_scene_dir(scene_dir, out_dir, request, device=device, progress=progress)


class JobQueue:
    def __init__(
        self,
        root: Path,
        scenes: SceneStore,
        devices: list[str],
        *,
        max_queue: int = 64,
        marigold: str | None = None,
        runner: Runner = run_solve,
    ) -> None:
        self.root, self.scenes, self.devices = Path(root), scenes, devices
        self.max_queue, self.marigold, self.runner = max_queue, marigold, runner
        (self.root / "jobs").mkdir(parents=True, exist_ok=True)
        (self.root / "results").mkdir(parents=True, exist_ok=True)
        self._cond = threading.Condition()
        self._jobs: dict[str, JobRecord] = {}
        self._cancel: set[str] = set()
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._subscribers: dict[str, list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]]] = {}
        self.seconds_per_job = 60.0  # running estimate, for the retry hint when the queue is full
        self._load()

    # --- records ------------------------------------------------------------------------------

    def _path(self, job_id: str) -> Path:
        return self.root / "jobs" / f"{job_id}.json"

    def result_dir(self, job_id: str) -> Path:
        return self.root / "results" / job_id

    def _save(self, record: JobRecord) -> None:
        write_atomic(self._path(record.job_id), (json.dumps(asdict(record), indent=1) + "\n").encode())
        self._jobs[record.job_id] = record

    def _load(self) -> None:
        for path in sorted((self.root / "jobs").glob("*.json")):
            try:
                record = JobRecord(**json.loads(path.read_text()))
            except (ValueError, TypeError) as error:
                log.error("skipping unreadable job record %s: %s", path, error)
                continue
            if record.state in ("queued", "running"):
                record = replace(record, state="queued", iteration=0)
                self._save(record)
                log.info("job %s re-queued after restart", record.job_id)
            self._jobs[record.job_id] = record

    def _queued(self) -> list[JobRecord]:
        return sorted((r for r in self._jobs.values() if r.state == "queued"), key=lambda r: r.created_at)

    def queue_position(self, job_id: str) -> int:
        with self._cond:
            ids = [r.job_id for r in self._queued()]
        return ids.index(job_id) + 1 if job_id in ids else 0

    # --- requests -----------------------------------------------------------------------------

    def submit(self, rig: str, scene_id: str, options: pb.SolveOptions) -> JobRecord:
        try:
            request = request_from_proto(options, self.marigold)
        except ValueError as error:
            raise InvalidArgument(f"options: {error}") from None
        if request.prior == "marigold-lcm" and not self.marigold:
            raise FailedPrecondition("this server has no Marigold-LCM weights (start it with --marigold PATH)")
        self.scenes.require_scene(rig, scene_id)
        with self._cond:
            waiting = len(self._queued())
            if waiting >= self.max_queue:
                hint = max(1, round(self.seconds_per_job * (waiting - self.max_queue + 1) / max(len(self.devices), 1)))
                raise ResourceExhausted(
                    f"the queue holds {waiting} jobs (--max-queue {self.max_queue}); retry in ~{hint} s"
                )
            record = JobRecord(
                job_id=uuid.uuid4().hex,
                rig=rig,
                scene_id=scene_id,
                options=json_format.MessageToDict(options, preserving_proto_field_name=True),
                iterations=request.options.iterations,
            )
            self._save(record)
            self._cond.notify()
        log.info("job queued", extra={"fields": {"job": record.job_id, "rig": rig, "scene": scene_id}})
        self._publish(record)
        return record

    def get(self, rig: str, job_id: str) -> JobRecord:
        with self._cond:
            record = self._jobs.get(job_id)
        if record is None:
            raise NotFound(f"job {job_id} is unknown")
        if record.rig != rig:
            raise PermissionDenied(f"job {job_id} belongs to another rig")
        return record

    def list(self, rig: str) -> list[JobRecord]:
        with self._cond:
            return sorted((r for r in self._jobs.values() if r.rig == rig), key=lambda r: r.created_at)

    def cancel(self, rig: str, job_id: str) -> JobRecord:
        record = self.get(rig, job_id)
        with self._cond:
            record = self._jobs[job_id]
            if record.state in DONE:
                raise FailedPrecondition(f"job {job_id} has already ended ({record.state})")
            if record.state == "queued":
                record = replace(record, state="cancelled", finished_at=time.time())
                self._save(record)
            else:
                self._cancel.add(job_id)  # the worker stops at the next iteration
        self._publish(record)
        return record

    # --- events -------------------------------------------------------------------------------

    def subscribe(self, job_id: str) -> asyncio.Queue:
        queue: asyncio.Queue = asyncio.Queue()
        with self._cond:
            self._subscribers.setdefault(job_id, []).append((asyncio.get_running_loop(), queue))
        return queue

    def unsubscribe(self, job_id: str, queue: asyncio.Queue) -> None:
        with self._cond:
            self._subscribers[job_id] = [s for s in self._subscribers.get(job_id, []) if s[1] is not queue]

    def _publish(self, record: JobRecord, progress: Any = None) -> None:
        """Send an event to the job's watchers; a change of state also tells every queued job its new place."""
        with self._cond:
            if progress is not None:  # per iteration: the job is running, nobody else moves
                targets = [(record.job_id, JobEvent(record, 0, progress))]
            else:
                place = {r.job_id: i + 1 for i, r in enumerate(self._queued())}
                targets = [(record.job_id, JobEvent(record, place.get(record.job_id, 0)))]
                targets += [(j, JobEvent(self._jobs[j], n)) for j, n in place.items() if j != record.job_id]
            sends = [(loop, queue, event) for j, event in targets for loop, queue in self._subscribers.get(j, [])]
        for loop, queue, event in sends:
            loop.call_soon_threadsafe(queue.put_nowait, event)

    # --- workers ------------------------------------------------------------------------------

    def start(self) -> None:
        for device in self.devices:
            thread = threading.Thread(target=self._work, args=(device,), name=f"worker-{device}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout_s: float = 30.0) -> None:
        """Stop taking jobs; a running job stops at its next iteration and is queued again."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        for thread in self._threads:
            thread.join(timeout_s)

    def _next(self) -> JobRecord | None:
        with self._cond:
            while not self._stopping:
                queued = self._queued()
                if queued:
                    record = replace(
                        queued[0], state="running", started_at=time.time(), attempts=queued[0].attempts + 1
                    )
                    self._save(record)
                    return record
                self._cond.wait()
        return None

    def _work(self, device: str) -> None:
        while (record := self._next()) is not None:
            log.info("job started", extra={"fields": {"job": record.job_id, "rig": record.rig, "device": device}})
            self._publish(record)
            self._run(record, device)

    def _run(self, record: JobRecord, device: str) -> None:
        job_id = record.job_id
        final, tmp = self.result_dir(job_id), self.root / "results" / f".{job_id}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        request = request_from_proto(json_format.ParseDict(record.options, pb.SolveOptions()), self.marigold)
        start = time.time()

        def progress(p: Any) -> None:
            with self._cond:
                if self._stopping:
                    raise JobInterrupted
                if job_id in self._cancel:
                    raise JobCancelled
                current = replace(self._jobs[job_id], iteration=p.iteration)
                self._jobs[job_id] = current
            self._publish(current, p)

        try:
            self.runner(self.scenes.require_scene(record.rig, record.scene_id), tmp, request, device, progress)
            tmp.rename(final)
            outcome = {"state": "finished"}
            self.seconds_per_job = 0.7 * self.seconds_per_job + 0.3 * (time.time() - start)
        except JobInterrupted:
            outcome = {"state": "queued", "iteration": 0}
        except JobCancelled:
            outcome = {"state": "cancelled"}
        except Exception as error:  # the job fails, the server keeps serving
            log.exception("job %s failed", job_id)
            outcome = {"state": "failed", "error": f"{type(error).__name__}: {error}"}
        shutil.rmtree(tmp, ignore_errors=True)
        fields = {"job": job_id, "rig": record.rig, "device": device, "seconds": round(time.time() - start, 2)}
        if "error" in outcome:
            fields["error"] = outcome["error"]
        log.info(f"job {outcome['state']}", extra={"fields": fields})
        with self._cond:
            self._cancel.discard(job_id)
            done = outcome["state"] in DONE
            record = replace(self._jobs[job_id], **outcome, finished_at=time.time() if done else None)
            self._save(record)
        self._publish(record)
