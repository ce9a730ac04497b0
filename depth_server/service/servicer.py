"""The DepthService servicer: protobuf in, domain calls, protobuf out; domain errors become status codes."""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
from collections.abc import AsyncIterator
from pathlib import Path

import grpc

from defocus.v1 import depth_service_pb2 as pb
from defocus.v1 import depth_service_pb2_grpc as pb_grpc
from defocus_common.wire import CHUNK_BYTES
from depth_server.service import errors
from depth_server.service.auth import Authenticator
from depth_server.service.jobs import DONE, JobEvent, JobQueue, JobRecord
from depth_server.service.scenes import SceneStore

STATUS = {
    errors.InvalidArgument: grpc.StatusCode.INVALID_ARGUMENT,
    errors.NotFound: grpc.StatusCode.NOT_FOUND,
    errors.AlreadyExists: grpc.StatusCode.ALREADY_EXISTS,
    errors.FailedPrecondition: grpc.StatusCode.FAILED_PRECONDITION,
    errors.ResourceExhausted: grpc.StatusCode.RESOURCE_EXHAUSTED,
    errors.PermissionDenied: grpc.StatusCode.PERMISSION_DENIED,
    errors.Aborted: grpc.StatusCode.ABORTED,
}
STATE = {
    "queued": pb.JOB_STATE_QUEUED,
    "running": pb.JOB_STATE_RUNNING,
    "finished": pb.JOB_STATE_FINISHED,
    "failed": pb.JOB_STATE_FAILED,
    "cancelled": pb.JOB_STATE_CANCELLED,
}
log = logging.getLogger("depth_server.service")


def result_files(folder: Path) -> list[Path]:
    """A finished job's files in the order they travel: the fixed ones, then the report's PNGs."""
    from depth_server.scene_solve import OUTPUT_FILES

    fixed = [folder / name for name in OUTPUT_FILES if (folder / name).is_file()]
    return fixed + sorted(p for p in folder.glob("report_*.png") if p.is_file())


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
    )


def event_message(event: JobEvent) -> pb.JobEvent:
    message = pb.JobEvent(status=status_message(event.record, event.queue_position))
    p = event.progress
    if p is not None:
        message.progress.CopyFrom(
            pb.Progress(iteration=p.iteration, iterations=p.iterations, loss=p.loss, elapsed_s=p.elapsed_s)
        )
        if p.alpha is not None:
            message.progress.alpha, message.progress.beta = p.alpha, p.beta
    return message


class DepthServicer(pb_grpc.DepthServiceServicer):
    def __init__(self, scenes: SceneStore, jobs: JobQueue, auth: Authenticator) -> None:
        self.scenes, self.jobs, self.auth = scenes, jobs, auth

    async def _rig(self, context: grpc.aio.ServicerContext) -> str:
        rig = self.auth.rig(context.invocation_metadata())
        if rig is None:  # the interceptor refuses these first; kept for servers built without it
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "a valid bearer token is required")
        return rig

    async def _fail(self, context: grpc.aio.ServicerContext, error: errors.ServiceError) -> None:
        await context.abort(STATUS[type(error)], str(error))

    async def UploadScene(self, request_iterator: AsyncIterator[pb.UploadChunk], context) -> pb.UploadReply:
        rig = await self._rig(context)
        upload = None
        try:
            first = await anext(aiter(request_iterator), None)
            if first is None or first.WhichOneof("kind") != "manifest":
                raise errors.InvalidArgument("the first message of UploadScene must be the manifest")
            upload = await asyncio.to_thread(self.scenes.begin, rig, first.manifest)
            if upload is None:
                scene_id = json.loads(first.manifest.scene_json)["id"]
                async for _ in request_iterator:
                    pass  # a scene already held: drain and acknowledge
                return pb.UploadReply(scene_id=scene_id, already_held=True)
            async for message in request_iterator:
                if message.WhichOneof("kind") != "chunk":
                    raise errors.InvalidArgument("only the first message of UploadScene may be a manifest")
                upload.write(message.chunk)  # one append and an incremental decode: quick enough for the loop
            await asyncio.to_thread(upload.finish)
            log.info(
                "scene held", extra={"fields": {"rig": rig, "scene": upload.scene_id, "bytes": upload.bytes_written}}
            )
            return pb.UploadReply(scene_id=upload.scene_id, bytes_received=upload.bytes_written)
        except errors.ServiceError as error:
            log.info(
                "upload refused", extra={"fields": {"rig": rig, "code": STATUS[type(error)].name, "reason": str(error)}}
            )
            await self._fail(context, error)
        finally:
            if upload is not None:
                self.scenes.end(upload)

    async def QueryUpload(self, request: pb.QueryUploadRequest, context) -> pb.QueryUploadReply:
        rig = await self._rig(context)
        try:
            complete, arrays = await asyncio.to_thread(self.scenes.query, rig, request.scene_id)
        except errors.ServiceError as error:
            await self._fail(context, error)
        return pb.QueryUploadReply(scene_id=request.scene_id, complete=complete, arrays=arrays)

    async def SubmitJob(self, request: pb.SubmitJobRequest, context) -> pb.JobStatus:
        rig = await self._rig(context)
        try:
            record = await asyncio.to_thread(self.jobs.submit, rig, request.scene_id, request.options)
        except errors.ServiceError as error:
            await self._fail(context, error)
        return status_message(record, self.jobs.queue_position(record.job_id))

    async def WatchJob(self, request: pb.WatchJobRequest, context) -> AsyncIterator[pb.JobEvent]:
        rig = await self._rig(context)
        try:
            record = self.jobs.get(rig, request.job_id)
        except errors.ServiceError as error:
            await self._fail(context, error)
        queue = self.jobs.subscribe(record.job_id)
        try:
            record = self.jobs.get(rig, request.job_id)  # again, now that no event can be missed
            yield pb.JobEvent(status=status_message(record, self.jobs.queue_position(record.job_id)))
            while record.state not in DONE:
                event = await queue.get()
                record = event.record
                yield event_message(event)
        finally:
            self.jobs.unsubscribe(record.job_id, queue)

    async def GetResult(self, request: pb.GetResultRequest, context) -> AsyncIterator[pb.ResultChunk]:
        rig = await self._rig(context)
        try:
            record = self.jobs.get(rig, request.job_id)
            if record.state != "finished":
                detail = f": {record.error}" if record.error else ""
                raise errors.FailedPrecondition(f"job {record.job_id} is {record.state}, not finished{detail}")
        except errors.ServiceError as error:
            await self._fail(context, error)
        folder = self.jobs.result_dir(record.job_id)
        solve = json.loads((folder / "solve.json").read_text())
        metadata = pb.ResultMetadata(
            final_loss=solve["final_loss"],
            iterations_run=solve["iterations_run"],
            timings_json=json.dumps(solve["timings"]),
        )
        if solve["alpha"] is not None:
            metadata.alpha, metadata.beta = solve["alpha"], solve["beta"]
        if (folder / "metrics.json").exists():
            metadata.metrics_json = (folder / "metrics.json").read_text()
        yield pb.ResultChunk(metadata=metadata)
        for path in result_files(folder):
            name = path.name
            data = path.read_bytes()
            yield pb.ResultChunk(
                file=pb.ResultFile(name=name, byte_length=len(data), sha256=hashlib.sha256(data).hexdigest())
            )
            for offset in range(0, len(data), CHUNK_BYTES):
                yield pb.ResultChunk(
                    chunk=pb.ArrayChunk(name=name, offset=offset, data=data[offset : offset + CHUNK_BYTES])
                )

    async def CancelJob(self, request: pb.CancelJobRequest, context) -> pb.JobStatus:
        rig = await self._rig(context)
        try:
            record = await asyncio.to_thread(self.jobs.cancel, rig, request.job_id)
        except errors.ServiceError as error:
            await self._fail(context, error)
        return status_message(record, 0)

    async def ListJobs(self, request: pb.ListJobsRequest, context) -> pb.ListJobsReply:
        rig = await self._rig(context)
        return pb.ListJobsReply(
            jobs=[status_message(r, self.jobs.queue_position(r.job_id)) for r in self.jobs.list(rig)]
        )
