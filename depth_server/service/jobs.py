"""A durable job queue: records on disk, one worker thread per executor slot (a device, a Ray actor), restart-safe.

    DATA/jobs/<job id>.json     the record, rewritten atomically at every change of state
    DATA/jobs/ended.jsonl       records of ended jobs, compacted into one file at start
    DATA/results/<job id>/      the result files, published by one rename when the job finishes

The result's rename is the commit point of a finished job: a restart that finds the folder marks the
job finished, whatever its record said. A cancel is written to the record before it is acknowledged.
On start every job that was queued or running is queued again (running ones start over, at most
``max_attempts`` times in all), so a server killed mid-job finishes it after the restart.
"""

from __future__ import annotations

import asyncio
import errno
import json
import logging
import os
import shutil
import threading
import time
import uuid
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from defocus_common.files import fsync_dir, write_atomic
from defocus_common.ids import JOB_ID, SceneId, shown
from defocus_common.solve_options import ITERATIONS_STAGE, Progress, SolveRequest
from defocus_common.wire import request_from_json, request_to_json
from depth_server.service.errors import (
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    ResourceExhausted,
    redact,
)
from depth_server.service.executors import Executor, WorkerLost, WorkerUnavailable
from depth_server.service.job_record import JobEvent, JobRecord, JobState
from depth_server.service.scenes import SceneStore, tree_bytes

log = logging.getLogger("depth_server.jobs")
DEFAULT_PAGE_SIZE, MAX_PAGE_SIZE = 100, 1000
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
ENDED_FILE = "ended.jsonl"


def disk_full(error: BaseException) -> bool:
    return isinstance(error, OSError) and error.errno in DISK_FULL


class JobQueue:
    """Jobs of every rig. ``fault`` is set (and health turns NOT_SERVING) while the queue cannot write
    its records — a full disk, say; the workers wait and try again, and it clears once a write succeeds."""

    def __init__(
        self,
        root: Path,
        scenes: SceneStore,
        executor: Executor,
        *,
        max_queue: int = 64,
        max_rig_queue: int | None = 16,
        marigold: str | None = None,
        max_attempts: int = 3,
        retry_wait_s: float = 2.0,
    ) -> None:
        self.root, self.scenes, self.executor = Path(root).absolute(), scenes, executor
        self.max_queue, self.max_rig_queue, self.marigold = max_queue, max_rig_queue, marigold
        self.max_attempts, self.retry_wait_s = max_attempts, retry_wait_s
        (self.root / "jobs").mkdir(parents=True, exist_ok=True)
        (self.root / "results").mkdir(parents=True, exist_ok=True)
        self._cond = threading.Condition()
        self._jobs: dict[str, JobRecord] = {}
        self._by_rig: dict[str, list[str]] = {}  # job ids in order of creation
        self._queue: list[str] = []  # queued job ids in order of creation
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._subscribers: dict[str, list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]]] = {}
        self.seconds_per_job: float | None = None  # running estimate, for the retry hint when the queue is full
        self.fault: str | None = None
        self._load()
        scenes.result_bytes = self.result_bytes_of

    def result_bytes_of(self, rig: str) -> int:
        """Disk bytes of the rig's published results, as recorded when each was published."""
        with self._cond:
            return sum(self._jobs[j].result_bytes for j in self._by_rig.get(rig, ()))

    # --- records ------------------------------------------------------------------------------

    def _path(self, job_id: str) -> Path:
        return self.root / "jobs" / f"{job_id}.json"

    def result_dir(self, job_id: str) -> Path:
        return self.root / "results" / job_id

    def _save(self, record: JobRecord) -> None:
        """Write the record, then take it as current; on a failed write nothing changes (and ``fault`` says why)."""
        try:
            write_atomic(self._path(record.job_id), (json.dumps(asdict(record), indent=1) + "\n").encode())
        except OSError as error:
            self.fault = f"cannot write job records: {error.strerror or error}"
            raise
        self.fault = None
        self._set(record)

    def _set(self, record: JobRecord) -> None:
        old = self._jobs.get(record.job_id)
        self._jobs[record.job_id] = record
        if old is None:
            self._by_rig.setdefault(record.rig, []).append(record.job_id)
        was, now = old is not None and old.state == JobState.QUEUED, record.state == JobState.QUEUED
        if now and not was:
            self._queue.append(record.job_id)
            self._queue.sort(key=lambda j: self._jobs[j].created_at)
        elif was and not now:
            self._queue.remove(record.job_id)

    def _save_until_stored(self, record: JobRecord) -> None:
        """For the workers: retry a failed write until it succeeds (or the server stops); called holding the lock."""
        while True:
            try:
                self._save(record)
                return
            except OSError:
                log.exception("job %s: its record could not be written; trying again", record.job_id)
                if self._stopping:
                    raise
                self._cond.wait(self.retry_wait_s)

    def _read_records(self) -> dict[str, JobRecord]:
        records: dict[str, JobRecord] = {}
        ended = self.root / "jobs" / ENDED_FILE
        if ended.exists():
            for number, line in enumerate(ended.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
                try:
                    record = JobRecord.from_json(json.loads(line))
                except (ValueError, TypeError):
                    log.error("%s:%d: skipping an unreadable line (a write cut short)", ENDED_FILE, number)
                    continue
                records[record.job_id] = record
        for path in sorted((self.root / "jobs").glob("*.json")):
            try:
                record = JobRecord.from_json(json.loads(path.read_text()))
            except (ValueError, TypeError) as error:
                log.error("skipping unreadable job record %s: %s", path.name, error)
                continue
            records[record.job_id] = record
        return records

    def _recover(self, record: JobRecord) -> JobRecord:
        """What a record left queued or running by an earlier server has become (no stage running)."""
        return replace(self._recovered_state(record), stage="", step=0, steps=0)

    def _recovered_state(self, record: JobRecord) -> JobRecord:
        if self.result_dir(record.job_id).is_dir():  # published: the job finished before the server stopped
            return replace(record, state=JobState.FINISHED, iteration=record.iterations, finished_at=time.time())
        if record.cancel_requested:
            return replace(record, state=JobState.CANCELLED, finished_at=time.time())
        if record.state == JobState.RUNNING and record.attempts >= self.max_attempts:
            return replace(
                record,
                state=JobState.FAILED,
                finished_at=time.time(),
                error=f"the server stopped during each of its {record.attempts} attempts (killed, or crashed by "
                "this job); it is not tried again",
            )
        return replace(record, state=JobState.QUEUED, iteration=0)

    def _load(self) -> None:
        self._sweep()
        records = self._read_records()
        for record in sorted(records.values(), key=lambda r: r.created_at):
            if record.state.waiting_or_running:
                recovered = self._recover(record)
                if recovered != record:
                    self._save(recovered)
                    log.info("job %s %s after restart", record.job_id, recovered.state)
                record = recovered
            self._set(record)
        self._compact()

    def _sweep(self) -> None:
        """Remove what a killed server left half-written: temporary records and unpublished results."""
        for path in (self.root / "jobs").glob(".*.tmp"):
            path.unlink(missing_ok=True)
        for path in (self.root / "results").glob(".*.tmp"):
            shutil.rmtree(path, ignore_errors=True)

    def _compact(self) -> None:
        """Move the records of ended jobs into ended.jsonl (appended, fsync'd, then the files go), so that a
        server with a long history starts by reading one file. A crash in between leaves both: the same record."""
        ended = [r for r in self._jobs.values() if r.state.ended and self._path(r.job_id).exists()]
        if not ended:
            return
        lines = "".join(json.dumps(asdict(record)) + "\n" for record in ended).encode()
        try:
            with open(self.root / "jobs" / ENDED_FILE, "a+b") as handle:
                if handle.tell() > 0:
                    handle.seek(-1, os.SEEK_END)
                    if handle.read(1) != b"\n":  # a line cut short by a crash stays a line of its own
                        lines = b"\n" + lines
                handle.write(lines)
                handle.flush()
                os.fsync(handle.fileno())
        except OSError as error:  # only an optimisation: the records stay where they are
            log.error("could not compact ended job records: %s", error.strerror)
            return
        for record in ended:
            self._path(record.job_id).unlink()
        fsync_dir(self.root / "jobs")

    def _places(self) -> dict[str, int]:
        """Queue position of every queued job (1 = next); called holding the lock."""
        return {j: i + 1 for i, j in enumerate(self._queue)}

    def queue_position(self, job_id: str) -> int:
        with self._cond:
            return self._queue.index(job_id) + 1 if job_id in self._queue else 0

    # --- requests -----------------------------------------------------------------------------

    def submit(self, rig: str, scene_id: SceneId, request: SolveRequest) -> tuple[JobRecord, int]:
        """Queue a job; returns its record and queue position."""
        if request.prior == "marigold-lcm" and not self.marigold:
            raise FailedPrecondition("this server has no Marigold-LCM weights (start it with --marigold PATH)")
        self.scenes.require_scene(rig, scene_id)
        self.scenes.check_result_room(rig, scene_id)
        with self._cond:
            own = sum(1 for j in self._by_rig.get(rig, ()) if self._jobs[j].state.waiting_or_running)
            if self.max_rig_queue is not None and own >= self.max_rig_queue:
                raise ResourceExhausted(
                    f"rig {rig} has {own} jobs queued or running (--max-rig-queue {self.max_rig_queue}), its share of "
                    "the queue; retry when one has ended"
                )
            waiting = len(self._queue)
            if waiting >= self.max_queue:
                if self.seconds_per_job is None:
                    hint = "retry when a job has ended"
                else:
                    ahead = (waiting - self.max_queue + 1) / max(len(self.executor.slots), 1)
                    hint = f"retry in ~{max(1, round(self.seconds_per_job * ahead))} s"
                raise ResourceExhausted(f"the queue holds {waiting} jobs (--max-queue {self.max_queue}); {hint}")
            record = JobRecord(
                job_id=uuid.uuid4().hex,
                rig=rig,
                scene_id=str(scene_id),
                options=request_to_json(request),
                iterations=request.iterations,
            )
            self._save(record)
            position = self._queue.index(record.job_id) + 1
            self._cond.notify()
        log.info("job queued", extra={"fields": {"job": record.job_id, "rig": rig, "scene": str(scene_id)}})
        self._publish(record)
        return record, position

    def get(self, rig: str, job_id: str) -> JobRecord:
        if not JOB_ID.fullmatch(job_id):
            raise InvalidArgument(f"job_id must be 32 lowercase hex digits, got {shown(job_id)}")
        with self._cond:
            record = self._jobs.get(job_id)
        if record is None:
            raise NotFound(f"job {job_id} is unknown")
        if record.rig != rig:
            raise PermissionDenied(f"job {job_id} belongs to another rig")
        return record

    def list(self, rig: str, page_size: int = 0, page_token: str = "") -> tuple[list[tuple[JobRecord, int]], str]:
        """One page of the rig's jobs, oldest first, each with its queue position; and the next page's token."""
        size = page_size or DEFAULT_PAGE_SIZE
        if size > MAX_PAGE_SIZE:
            raise InvalidArgument(f"page_size must be ≤ {MAX_PAGE_SIZE}, got {page_size}")
        with self._cond:
            ids = self._by_rig.get(rig, [])
            if page_token and not (page_token.isdigit() and len(page_token) <= 12 and int(page_token) <= len(ids)):
                raise InvalidArgument(f"page_token {shown(page_token)} is not one this server gave")
            start = int(page_token or 0)
            place = self._places()
            page = [(self._jobs[j], place.get(j, 0)) for j in ids[start : start + size]]
            following = start + size if start + size < len(ids) else None
        return page, "" if following is None else str(following)

    def cancel(self, rig: str, job_id: str) -> JobRecord:
        """Cancel a job, durably: the returned record is on disk (state cancelled, or cancel_requested)."""
        self.get(rig, job_id)
        with self._cond:
            record = self._jobs[job_id]
            if record.state.ended:
                raise FailedPrecondition(f"job {job_id} has already ended ({record.state})")
            if record.state == JobState.QUEUED:
                record = replace(record, state=JobState.CANCELLED, cancel_requested=True, finished_at=time.time())
            else:
                record = replace(record, cancel_requested=True)  # the worker stops at the next iteration
            self._save(record)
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
            left = [s for s in self._subscribers.get(job_id, []) if s[1] is not queue]
            if left:
                self._subscribers[job_id] = left
            else:
                self._subscribers.pop(job_id, None)

    def _publish(self, record: JobRecord, progress: Progress | None = None) -> None:
        """Send an event to the job's watchers; a change of state also tells every queued job its new place."""
        with self._cond:
            if progress is not None:  # per iteration: the job is running, nobody else moves
                targets = [(record.job_id, JobEvent(record, 0, progress))]
            else:
                place = self._places()
                targets = [(record.job_id, JobEvent(record, place.get(record.job_id, 0)))]
                targets += [
                    (j, JobEvent(self._jobs[j], n))
                    for j, n in place.items()
                    if j != record.job_id and j in self._subscribers
                ]
            sends = [(loop, queue, event) for j, event in targets for loop, queue in self._subscribers.get(j, [])]
        for loop, queue, event in sends:
            try:
                loop.call_soon_threadsafe(queue.put_nowait, event)
            except RuntimeError:  # that watcher's event loop has closed
                pass

    # --- workers ------------------------------------------------------------------------------

    def start(self) -> None:
        for slot in self.executor.slots:
            thread = threading.Thread(target=self._work, args=(slot,), name=f"worker-{slot}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout_s: float = 30.0) -> None:
        """Stop taking jobs; a running job stops at its next iteration and is queued again."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        for thread in self._threads:
            thread.join(timeout_s)
        self.executor.close()

    def workers_alive(self) -> bool:
        return all(thread.is_alive() for thread in self._threads) or self._stopping

    def _next(self, worker: str) -> JobRecord | None:
        with self._cond:
            while not self._stopping:
                if self._queue:
                    queued = self._jobs[self._queue[0]]
                    record = replace(
                        queued,
                        state=JobState.RUNNING,
                        started_at=time.time(),
                        attempts=queued.attempts + 1,
                        worker=worker,
                    )
                    self._save(record)
                    return record
                self._cond.wait()
        return None

    def _work(self, slot: str) -> None:
        """Take jobs until the server stops, each once the slot's worker is ready. A failure of the queue's own
        bookkeeping (a record that cannot be written) or of a worker's start must not end the thread: it is
        logged, and the thread tries again (``fault`` says why while records cannot be written)."""
        while True:
            try:
                self.executor.prepare(slot, lambda: self._stopping)
                record = self._next(self.executor.where(slot))
                if record is None:
                    return
                fields_ = {"job": record.job_id, "rig": record.rig, "worker": record.worker}
                log.info("job started", extra={"fields": fields_})
                self._publish(record)
                self._run(record, slot)
            except Exception:
                log.exception("worker %s: bookkeeping failed; trying again in %s s", slot, self.retry_wait_s)
                with self._cond:
                    if self._stopping:
                        return
                    self._cond.wait(self.retry_wait_s)

    def _run(self, record: JobRecord, slot: str) -> None:
        job_id = record.job_id
        final, tmp = self.result_dir(job_id), self.root / "results" / f".{job_id}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        start = time.time()

        def progress(p: Progress) -> None:
            with self._cond:
                changes = {"stage": p.stage, "step": p.iteration, "steps": p.iterations}
                if p.stage == ITERATIONS_STAGE:
                    changes["iteration"] = p.iteration
                current = replace(self._jobs[job_id], **changes)
                self._jobs[job_id] = current
            self._publish(current, p)

        def should_stop() -> bool:  # a cancel, or the server shutting down: the solve stops at its next iteration
            with self._cond:
                return self._jobs[job_id].cancel_requested or self._stopping

        outcome: dict[str, Any]
        unspent = {
            "state": JobState.QUEUED,
            "iteration": 0,
            "attempts": record.attempts - 1,
        }  # back, this try not counted
        try:
            request = request_from_json(record.options, self.marigold)
            scene_dir = self.scenes.require_scene(record.rig, SceneId(record.scene_id))
            self.scenes.check_result_room(record.rig, SceneId(record.scene_id))  # before the result is written
            if self.executor.run(slot, scene_dir, tmp, request, progress, should_stop):
                outcome = {"state": JobState.FINISHED}
            elif self._jobs[job_id].cancel_requested:
                outcome = {"state": JobState.CANCELLED}
            else:  # the server is stopping: not the job's fault
                outcome = unspent
        except WorkerUnavailable as error:  # it never ran
            log.warning("job %s: %s; it goes back to the queue", job_id, error)
            outcome = unspent
        except WorkerLost as error:
            outcome = self._retry_or_fail(record, str(error), f"{error}, in each of its {record.attempts} attempts")
        except ResourceExhausted as error:  # no room for its result: it may be made, or the job fails saying so
            outcome = self._retry_or_fail(record, str(error), str(error))
        except Exception as error:
            failure = redact(f"{type(error).__name__}: {error}", self.root)
            if disk_full(error):
                outcome = self._retry_or_fail(record, "the data disk is full", failure)
            else:  # the job fails, the server keeps serving
                log.exception("job %s failed", job_id)
                outcome = {"state": JobState.FAILED, "error": failure}
        with self._cond:
            current = self._jobs[job_id]
            if outcome["state"] in (JobState.FINISHED, JobState.QUEUED) and current.cancel_requested:
                outcome = {"state": JobState.CANCELLED}
            if (
                outcome["state"] == JobState.FINISHED
            ):  # publish and record under one lock: a cancel sees one or the other
                try:
                    if not final.exists():
                        tmp.rename(final)
                        fsync_dir(final.parent)
                    outcome["iteration"] = current.iterations
                    outcome["result_bytes"] = tree_bytes(final)
                except OSError as error:
                    outcome = {
                        "state": JobState.FAILED,
                        "error": f"the result could not be published: {error.strerror}",
                    }
                seconds = time.time() - start
                previous = self.seconds_per_job
                self.seconds_per_job = seconds if previous is None else 0.7 * previous + 0.3 * seconds
            done = outcome["state"].ended
            record = replace(current, **outcome, stage="", step=0, steps=0, finished_at=time.time() if done else None)
            self._save_until_stored(record)
        shutil.rmtree(tmp, ignore_errors=True)
        fields_ = {"job": job_id, "rig": record.rig, "worker": record.worker, "seconds": round(time.time() - start, 2)}
        if record.error:
            fields_["error"] = record.error
        if record.state == JobState.FINISHED:
            fields_["notes"] = _notes(final)
        log.info(f"job {record.state}", extra={"fields": fields_})
        self._publish(record)
        if outcome["state"] == JobState.QUEUED and not self._stopping:
            with self._cond:
                self._cond.wait(self.retry_wait_s)  # a full disk: give it a moment before the next try

    def _retry_or_fail(self, record: JobRecord, why: str, failure: str) -> dict[str, Any]:
        """A running job's attempt ended by something that is not the job's fault (a lost worker, no room for its
        result, a full disk): back to the queue while it has attempts left (``why`` logged), else failed saying
        ``failure``."""
        if record.attempts < self.max_attempts:
            log.error("job %s: %s; it goes back to the queue", record.job_id, why)
            return {"state": JobState.QUEUED, "iteration": 0}
        return {"state": JobState.FAILED, "error": failure}


def _notes(result_dir: Path) -> list[str]:
    """The notes a finished job's solve.json records (how its depth was reached), for the log."""
    try:
        return list(json.loads((result_dir / "solve.json").read_text()).get("notes", []))
    except (OSError, ValueError, AttributeError):
        return []
