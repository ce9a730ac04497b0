"""The DepthService servicer: protobuf in, domain calls, protobuf out; domain errors become status codes."""

from __future__ import annotations

import asyncio
import functools
import hashlib
import inspect
import logging
import time
import uuid
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import grpc

from defocus.v1 import depth_service_pb2 as pb
from defocus.v1 import depth_service_pb2_grpc as pb_grpc
from defocus_common.errors import InputError
from defocus_common.ids import RigName, SceneId
from defocus_common.results import ResultSummary, result_paths
from defocus_common.wire import CHUNK_BYTES, Manifest, request_from_proto, summary_to_proto
from depth_server.service import errors
from depth_server.service.auth import Authenticator
from depth_server.service.errors import redact
from depth_server.service.job_record import JobEvent, JobRecord, JobState
from depth_server.service.jobs import JobQueue, disk_full
from depth_server.service.scenes import SceneStore

STATUS = {
    errors.InvalidArgument: grpc.StatusCode.INVALID_ARGUMENT,
    errors.NotFound: grpc.StatusCode.NOT_FOUND,
    errors.AlreadyExists: grpc.StatusCode.ALREADY_EXISTS,
    errors.FailedPrecondition: grpc.StatusCode.FAILED_PRECONDITION,
    errors.ResourceExhausted: grpc.StatusCode.RESOURCE_EXHAUSTED,
    errors.PermissionDenied: grpc.StatusCode.PERMISSION_DENIED,
    errors.Aborted: grpc.StatusCode.ABORTED,
    errors.DeadlineExceeded: grpc.StatusCode.DEADLINE_EXCEEDED,
}
STATE = {
    JobState.QUEUED: pb.JOB_STATE_QUEUED,
    JobState.RUNNING: pb.JOB_STATE_RUNNING,
    JobState.FINISHED: pb.JOB_STATE_FINISHED,
    JobState.FAILED: pb.JOB_STATE_FAILED,
    JobState.CANCELLED: pb.JOB_STATE_CANCELLED,
}
MAX_DETAILS = 1000  # characters of a status message: far inside the client's metadata limit
log = logging.getLogger("depth_server.service")


def status_of(error: BaseException) -> tuple[grpc.StatusCode, str]:
    """The status code and message a client gets for an exception escaping a call."""
    if isinstance(error, errors.ServiceError):
        return STATUS[type(error)], str(error)
    if isinstance(error, InputError):  # the request's values (ids among them) broke a documented bound
        return grpc.StatusCode.INVALID_ARGUMENT, str(error)
    if disk_full(error):
        log.error("the data disk is full: %s", error)
        return grpc.StatusCode.RESOURCE_EXHAUSTED, "the depth server's data disk is full; retry once room is made"
    reference = uuid.uuid4().hex[:12]
    log.error("internal error %s", reference, exc_info=error)
    return grpc.StatusCode.INTERNAL, f"internal error (reference {reference} in the server's log)"


def rpc(method):
    """Run one servicer method; any exception becomes its status code with a bounded message, no traceback
    and nothing of the server's file system."""

    async def abort(self: DepthServicer, context: grpc.aio.ServicerContext, error: BaseException) -> None:
        code, message = status_of(error)
        message = redact(message, self.scenes.root)
        if len(message) > MAX_DETAILS:
            message = message[: MAX_DETAILS - 1] + "…"
        if code != grpc.StatusCode.INTERNAL:
            log.info(f"{method.__name__} refused", extra={"fields": {"code": code.name, "reason": message}})
        await context.abort(code, message)

    if inspect.isasyncgenfunction(method):

        @functools.wraps(method)
        async def stream(self, request, context):
            try:
                async for item in method(self, request, context):
                    yield item
            except (grpc.aio.AbortError, asyncio.CancelledError):
                raise
            except Exception as error:
                await abort(self, context, error)

        return stream

    @functools.wraps(method)
    async def unary(self, request, context):
        try:
            return await method(self, request, context)
        except (grpc.aio.AbortError, asyncio.CancelledError):
            raise
        except Exception as error:
            await abort(self, context, error)

    return unary


UPLOAD_RATE_WINDOW_S = 30.0
"""The window over which an upload stream's rate is held to ``--min-upload-bytes-per-s``."""


class RateFloor:
    """Closes a stream that carries fewer than ``min_bytes_per_s`` over any ``window_s`` (a rig dripping a byte
    every few seconds to hold its slots), checked as each message arrives."""

    def __init__(self, min_bytes_per_s: float, window_s: float = UPLOAD_RATE_WINDOW_S) -> None:
        self.min_bytes_per_s, self.window_s = min_bytes_per_s, window_s
        self.since, self.bytes = time.monotonic(), 0

    def add(self, n: int) -> None:
        self.bytes += n
        elapsed = time.monotonic() - self.since
        if elapsed < self.window_s:
            return
        rate = self.bytes / elapsed
        if rate < self.min_bytes_per_s:
            raise errors.DeadlineExceeded(
                f"the upload carried {rate:.0f} bytes/s over {elapsed:.0f} s, below --min-upload-bytes-per-s "
                f"{self.min_bytes_per_s:g}: it was closed; what arrived is kept, resume it"
            )
        self.since, self.bytes = time.monotonic(), 0


async def idle_bounded(iterator: AsyncIterator[Any], idle_s: float) -> AsyncIterator[Any]:
    """The messages of a client stream; DeadlineExceeded if none arrives for ``idle_s`` seconds."""
    iterator = aiter(iterator)
    while True:
        try:
            message = await asyncio.wait_for(anext(iterator), idle_s)
        except StopAsyncIteration:
            return
        except asyncio.TimeoutError:  # distinct from TimeoutError before Python 3.11
            raise errors.DeadlineExceeded(
                f"no message for {idle_s:g} s (--stream-idle-s): the upload was closed; what arrived is kept, resume it"
            ) from None
        yield message


def status_message(record: JobRecord, queue_position: int) -> pb.JobStatus:
    return pb.JobStatus(
        job_id=record.job_id,
        scene_id=record.scene_id,
        state=STATE[record.state],
        queue_position=queue_position,
        error=record.error,
        iteration=record.iteration,
        iterations=record.iterations,
        created_at=record.created_at,
        finished_at=record.finished_at or 0.0,
        attempts=record.attempts,
        cancel_requested=record.cancel_requested,
        worker=record.worker,
        stage=record.stage,
        step=record.step,
        steps=record.steps,
    )


def event_message(event: JobEvent) -> pb.JobEvent:
    message = pb.JobEvent(status=status_message(event.record, event.queue_position))
    p = event.progress
    if p is not None:
        message.progress.CopyFrom(
            pb.Progress(iteration=p.iteration, iterations=p.iterations, elapsed_s=p.elapsed_s, stage=p.stage)
        )
        if p.loss is not None:
            message.progress.loss = p.loss
        if p.alpha is not None:
            message.progress.alpha, message.progress.beta = p.alpha, p.beta
    return message


def _result_file(path: Path) -> list[pb.ResultChunk]:
    data = path.read_bytes()
    header = pb.ResultFile(name=path.name, byte_length=len(data), sha256=hashlib.sha256(data).hexdigest())
    return [pb.ResultChunk(file=header)] + [
        pb.ResultChunk(chunk=pb.ArrayChunk(name=path.name, offset=offset, data=data[offset : offset + CHUNK_BYTES]))
        for offset in range(0, len(data), CHUNK_BYTES)
    ]


class DepthServicer(pb_grpc.DepthServiceServicer):
    """Every method: the caller's rig, validated names, one domain call (off the event loop), a reply."""

    def __init__(self, scenes: SceneStore, jobs: JobQueue, auth: Authenticator, *, stream_idle_s: float = 60.0) -> None:
        self.scenes, self.jobs, self.auth, self.stream_idle_s = scenes, jobs, auth, stream_idle_s

    async def _rig(self, context: grpc.aio.ServicerContext) -> RigName:
        rig = self.auth.rig(context.invocation_metadata())
        if rig is None:  # the interceptor refuses these first; kept for servers built without it
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "a valid bearer token is required")
        return RigName(rig)

    @rpc
    async def UploadScene(self, request_iterator: AsyncIterator[pb.UploadChunk], context) -> pb.UploadReply:
        rig = await self._rig(context)
        messages = aiter(idle_bounded(request_iterator, self.stream_idle_s))
        first = await anext(messages, None)
        if first is None or first.WhichOneof("kind") != "manifest":
            raise errors.InvalidArgument("the first message of UploadScene must be the manifest")
        scene_id, upload = await asyncio.to_thread(self.scenes.begin, rig, Manifest.from_proto(first.manifest))
        if upload is None:
            async for _ in messages:
                pass  # a scene already held: drain and acknowledge
            return pb.UploadReply(scene_id=scene_id, already_held=True)
        floor = RateFloor(self.scenes.limits.min_upload_bytes_per_s)
        with upload:
            async for message in messages:
                if message.WhichOneof("kind") != "chunk":
                    raise errors.InvalidArgument("only the first message of UploadScene may be a manifest")
                chunk = message.chunk
                floor.add(len(chunk.data))
                upload.write(chunk.name, chunk.offset, chunk.data)  # one append, an incremental decode: quick
            await asyncio.to_thread(upload.finish)
        log.info("scene held", extra={"fields": {"rig": rig, "scene": upload.scene_id, "bytes": upload.bytes_written}})
        return pb.UploadReply(scene_id=upload.scene_id, bytes_received=upload.bytes_written)

    @rpc
    async def QueryUpload(self, request: pb.QueryUploadRequest, context) -> pb.QueryUploadReply:
        rig = await self._rig(context)
        scene_id = SceneId(request.scene_id)
        state = await asyncio.to_thread(self.scenes.query, rig, scene_id)
        return pb.QueryUploadReply(
            scene_id=state.scene_id,
            complete=state.complete,
            arrays=[
                pb.ArrayProgress(name=a.name, received=a.received, encoded_length=a.encoded_length)
                for a in state.arrays
            ],
            manifest_sha256=state.manifest_sha256,
        )

    @rpc
    async def SubmitJob(self, request: pb.SubmitJobRequest, context) -> pb.JobStatus:
        rig = await self._rig(context)
        scene_id = SceneId(request.scene_id)
        try:
            solve_request = request_from_proto(request.options)
        except InputError as error:
            raise errors.InvalidArgument(f"options: {error}") from None
        record, position = await asyncio.to_thread(self.jobs.submit, rig, scene_id, solve_request)
        return status_message(record, position)

    @rpc
    async def WatchJob(self, request: pb.WatchJobRequest, context) -> AsyncIterator[pb.JobEvent]:
        rig = await self._rig(context)
        record = self.jobs.get(rig, request.job_id)
        queue = self.jobs.subscribe(record.job_id)
        try:
            record = self.jobs.get(rig, request.job_id)  # again, now that no event can be missed
            yield pb.JobEvent(status=status_message(record, self.jobs.queue_position(record.job_id)))
            while not record.state.ended:
                event = await queue.get()
                record = event.record
                yield event_message(event)
        finally:
            self.jobs.unsubscribe(record.job_id, queue)

    @rpc
    async def GetResult(self, request: pb.GetResultRequest, context) -> AsyncIterator[pb.ResultChunk]:
        rig = await self._rig(context)
        record = self.jobs.get(rig, request.job_id)
        if record.state != JobState.FINISHED:
            detail = f": {record.error}" if record.error else ""
            raise errors.FailedPrecondition(f"job {record.job_id} is {record.state}, not finished{detail}")
        folder = self.jobs.result_dir(record.job_id)
        summary = await asyncio.to_thread(ResultSummary.from_folder, folder)
        yield pb.ResultChunk(metadata=summary_to_proto(summary))
        for path in await asyncio.to_thread(result_paths, folder):
            for chunk in await asyncio.to_thread(_result_file, path):
                yield chunk

    @rpc
    async def CancelJob(self, request: pb.CancelJobRequest, context) -> pb.JobStatus:
        rig = await self._rig(context)
        record = await asyncio.to_thread(self.jobs.cancel, rig, request.job_id)
        return status_message(record, 0)

    @rpc
    async def GetJob(self, request: pb.GetJobRequest, context) -> pb.JobStatus:
        rig = await self._rig(context)
        record = self.jobs.get(rig, request.job_id)
        return status_message(record, self.jobs.queue_position(record.job_id))

    @rpc
    async def ListJobs(self, request: pb.ListJobsRequest, context) -> pb.ListJobsReply:
        rig = await self._rig(context)
        page, token = await asyncio.to_thread(self.jobs.list, rig, request.page_size, request.page_token)
        return pb.ListJobsReply(jobs=[status_message(r, n) for r, n in page], next_page_token=token)
