"""DepthClient: the rig's side of DepthService — resumable uploads, jobs, progress and results.

Retries are explicit and bounded: UNAVAILABLE and DEADLINE_EXCEEDED are retried with exponential
backoff (a restarted or late server), everything else is raised as :class:`DepthServiceError`
carrying the status code and the server's message. An upload resumes from the bytes the server
reports holding, so nothing acknowledged is sent twice.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import grpc
import numpy as np

from capture_agent.job_status import JobEvent, JobNotFinished, JobState, JobStatus
from defocus.v1 import depth_service_pb2 as pb
from defocus.v1 import depth_service_pb2_grpc as pb_grpc
from defocus_common.errors import InputError
from defocus_common.files import refuse_overwrite
from defocus_common.results import EARLIER_RESULTS, ResultSummary, is_result_name
from defocus_common.scene import read_scene
from defocus_common.solve_options import SolveRequest
from defocus_common.wire import (
    CHUNK_BYTES,
    EncodedArray,
    Manifest,
    WireError,
    encode_array,
    request_to_proto,
    summary_from_proto,
)

RETRIED = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
RECONNECT_BACKOFF_MS = 5000
"""The longest a client waits between two connects to a server that refused (gRPC's default: 120 s)."""
T = TypeVar("T")


class DepthServiceError(RuntimeError):
    """A call the server refused; ``code`` is the gRPC status code."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code


class TlsMismatch(DepthServiceError):
    """The two ends disagree about TLS, which no retry mends. ``problem``: ``"untrusted"`` (the server's
    certificate does not verify against the roots given), ``"server-plaintext"`` (TLS was asked for, the server
    speaks plaintext), ``"server-tls"`` (plaintext was sent, the server speaks TLS) or ``"client-certificate"``
    (the server asks for a client certificate, none was given)."""

    def __init__(self, problem: str, message: str) -> None:
        super().__init__(grpc.StatusCode.UNAVAILABLE, message)
        self.problem = problem


def speaks_tls(target: str, timeout_s: float = 2.0) -> bool:
    """Whether the server at ``target`` (``HOST:PORT``) completes a TLS handshake (its certificate unchecked)."""
    import socket
    import ssl

    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        return False
    context = ssl.create_default_context()
    context.check_hostname, context.verify_mode = False, ssl.CERT_NONE
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s) as raw:
            with context.wrap_socket(raw, server_hostname=host.strip("[]")):
                return True
    except (OSError, ssl.SSLError):
        return False


@dataclass(frozen=True)
class RetryPolicy:
    attempts: int = 8
    first_delay_s: float = 0.25
    max_delay_s: float = 8.0


@dataclass(frozen=True)
class EncodedScene:
    """A scene directory ready to send: its manifest and each array's encoded bytes."""

    scene_id: str
    manifest: Manifest
    arrays: dict[str, EncodedArray]


def encode_scene(scene_dir: str | Path) -> EncodedScene:
    """Read and validate a scene directory, then encode every array for the wire."""
    scene = read_scene(scene_dir)
    arrays = dict(scene.frames)
    if scene.info.realsense is not None and scene.realsense_depth_m is not None:
        arrays[scene.info.realsense.file] = scene.realsense_depth_m
    encoded = {name: encode_array(name, np.asarray(a)) for name, a in arrays.items()}
    scene_json = (Path(scene_dir) / "scene.json").read_text(encoding="utf-8")
    manifest = Manifest(scene_json, tuple(e.manifest for e in encoded.values()))
    return EncodedScene(scene.info.id, manifest, encoded)


class _ResultParts:
    """Result files being received into ``out``: one open part file at a time, hashed as it is written."""

    def __init__(self, out: Path) -> None:
        self.out, self.done, self.current = out, [], None
        out.mkdir(parents=True, exist_ok=True)

    def begin(self, file: pb.ResultFile) -> None:
        self._finish()
        if not is_result_name(file.name):
            raise DepthServiceError(grpc.StatusCode.DATA_LOSS, f"result file name {file.name!r} refused")
        refuse_overwrite(self.out, [file.name])
        part = self.out / f".{file.name}.part"
        self.current = (file, part, part.open("wb"), hashlib.sha256(), [0])

    def write(self, name: str, data: bytes) -> None:
        if self.current is None or self.current[0].name != name:
            raise DepthServiceError(grpc.StatusCode.DATA_LOSS, f"result chunk for {name!r} outside its file")
        _, _, handle, digest, size = self.current
        handle.write(data)
        digest.update(data)
        size[0] += len(data)

    def _finish(self) -> None:
        if self.current is None:
            return
        file, part, handle, digest, size = self.current
        handle.close()
        self.current = None
        if size[0] != file.byte_length or digest.hexdigest() != file.sha256:
            part.unlink()
            raise DepthServiceError(grpc.StatusCode.DATA_LOSS, f"result file {file.name} arrived damaged")
        self.done.append((part, self.out / file.name))

    def publish(self) -> None:
        """Every file arrived whole: rename the parts to their names."""
        self._finish()
        refuse_overwrite(self.out, [final.name for _, final in self.done])
        for part, final in self.done:
            os.replace(part, final)
        self.done = []

    def discard(self) -> None:
        if self.current is not None:
            self.current[2].close()
            self.current[1].unlink(missing_ok=True)
            self.current = None
        for part, _ in self.done:
            part.unlink(missing_ok=True)
        self.done = []


class DepthClient:
    """A client for one depth server.

    Args:
        target: ``HOST:PORT``.
        token: the rig's bearer token, when the server runs with --token-file.
        root_certificates: PEM CA bundle to verify a TLS server (None = plaintext).
        client_certificate: (PEM key, PEM chain) for mutual TLS.
        timeout_s: deadline of each unary call, and the fixed part of a stream's deadline.
        min_rate_bytes_s: an upload's deadline also allows its bytes at this rate (a resumed upload goes on
            from what arrived, so a deadline cut costs nothing sent).
        watch_s: a WatchJob stream is re-opened after this long (a job's events go on in the new one).
        keepalive_s: ping the server after this long without data; a server that does not answer within
            the same time (frozen, or gone without closing the connection) fails the call as UNAVAILABLE.
        retry: how often and how long to retry UNAVAILABLE / DEADLINE_EXCEEDED.
        on_retry: called before each wait as ``on_retry(code, attempt, delay_s)`` (to tell a person).
    """

    def __init__(
        self,
        target: str,
        *,
        token: str | None = None,
        root_certificates: bytes | None = None,
        client_certificate: tuple[bytes, bytes] | None = None,
        timeout_s: float = 60.0,
        min_rate_bytes_s: float = 256e3,
        watch_s: float = 600.0,
        keepalive_s: float = 10.0,
        retry: RetryPolicy = RetryPolicy(),
        on_retry: Callable[[grpc.StatusCode, int, float], None] | None = None,
    ) -> None:
        for name, value in (("timeout_s", timeout_s), ("min_rate_bytes_s", min_rate_bytes_s), ("watch_s", watch_s),
                            ("keepalive_s", keepalive_s)):  # fmt: skip
            if not value > 0:
                raise InputError(f"{name} must be > 0, got {value}")
        options = [
            ("grpc.max_receive_message_length", 8 << 20),
            ("grpc.max_send_message_length", 8 << 20),
            ("grpc.keepalive_time_ms", int(keepalive_s * 1000)),
            ("grpc.keepalive_timeout_ms", int(keepalive_s * 1000)),
            ("grpc.http2.ping_timeout_ms", int(keepalive_s * 1000)),  # else an unanswered ping waits a minute
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.max_pings_without_data", 0),
            # gRPC's core shares one connection per address between the channels alive at once, and its backoff
            # after refused connects grows to two minutes: a new client (the field page makes one a call) would
            # wait out what earlier ones built up while the server was away, though it is back. Each client has
            # its own; and one that lives through a restart tries again within RECONNECT_BACKOFF_MS.
            ("grpc.use_local_subchannel_pool", 1),
            ("grpc.max_reconnect_backoff_ms", RECONNECT_BACKOFF_MS),
        ]
        if root_certificates is not None or client_certificate is not None:
            key, chain = client_certificate or (None, None)
            credentials = grpc.ssl_channel_credentials(root_certificates, key, chain)
            self.channel = grpc.secure_channel(target, credentials, options=options)
        else:
            self.channel = grpc.insecure_channel(target, options=options)
        self.stub = pb_grpc.DepthServiceStub(self.channel)
        self.target, self.tls = target, root_certificates is not None or client_certificate is not None
        self.client_certificate = client_certificate is not None
        self.metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self.timeout_s, self.retry, self.on_retry = timeout_s, retry, on_retry
        self.min_rate_bytes_s, self.watch_s = min_rate_bytes_s, watch_s
        self.bytes_sent = 0  # encoded array bytes sent over this client's life (for checks and reports)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> DepthClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _wait_or_raise(self, error: grpc.RpcError, attempt: int, delay: float) -> float:
        """After failed attempt number ``attempt``: raise unless its code is retried and attempts remain;
        otherwise sleep ``delay`` and return the next, doubled up to the policy's cap."""
        code = error.code()
        details = error.details() or ""
        if code == grpc.StatusCode.UNAVAILABLE:
            problem = self._tls_problem(details)
            if problem is not None:
                raise TlsMismatch(problem, details) from None
        if code not in RETRIED or attempt >= self.retry.attempts:
            raise DepthServiceError(code, details) from None
        if self.on_retry is not None:
            self.on_retry(code, attempt, delay)
        time.sleep(delay)
        return min(delay * 2, self.retry.max_delay_s)

    def _tls_problem(self, details: str) -> str | None:
        """What an UNAVAILABLE call's ``details`` say of a TLS mismatch (:class:`TlsMismatch`), or None. gRPC says
        "Socket closed" both when a plaintext client meets a TLS server and when a TLS server wants a client
        certificate: a handshake of our own tells these from a server that went away."""
        if "Tls handshake failed" in details:
            return "server-plaintext" if "WRONG_VERSION_NUMBER" in details else "untrusted"
        if "Socket closed" in details and not (self.tls and self.client_certificate) and speaks_tls(self.target):
            return "client-certificate" if self.tls else "server-tls"
        return None

    def _call(self, fn: Callable[[], T]) -> T:
        delay = self.retry.first_delay_s
        attempt = 0
        while True:
            attempt += 1
            try:
                return fn()
            except grpc.RpcError as error:
                delay = self._wait_or_raise(error, attempt, delay)

    # --- uploads ------------------------------------------------------------------------------

    def held_bytes(self, scene_id: str, manifest: Manifest | None = None) -> dict[str, int] | None:
        """Encoded bytes the server holds per array; None when it knows nothing of the scene, or (given
        ``manifest``) holds bytes of another manifest, which an upload of this one starts over."""
        try:
            reply = self._call(
                lambda: self.stub.QueryUpload(
                    pb.QueryUploadRequest(scene_id=scene_id), timeout=self.timeout_s, metadata=self.metadata
                )
            )
        except DepthServiceError as error:
            if error.code == grpc.StatusCode.NOT_FOUND:
                return None
            raise
        if manifest is not None:
            if reply.manifest_sha256 != manifest.digest():
                return None
        return {a.name: a.received for a in reply.arrays}

    def upload(self, scene: str | Path | EncodedScene, progress: Callable[[int, int], None] | None = None) -> str:
        """Upload a scene (a directory, or one already encoded), resuming a broken upload; return its
        scene id once the server holds a verified copy. ``progress(bytes_held, total)`` follows the bytes."""
        encoded = scene if isinstance(scene, EncodedScene) else encode_scene(scene)
        total = sum(len(a.data) for a in encoded.arrays.values())

        def attempt() -> pb.UploadReply:
            held = self.held_bytes(encoded.scene_id, encoded.manifest) or {}

            def messages() -> Iterator[pb.UploadChunk]:
                yield pb.UploadChunk(manifest=encoded.manifest.to_proto())
                done = sum(held.values())
                for name, array in encoded.arrays.items():
                    for offset in range(held.get(name, 0), len(array.data), CHUNK_BYTES):
                        data = array.data[offset : offset + CHUNK_BYTES]
                        self.bytes_sent += len(data)
                        done += len(data)
                        yield pb.UploadChunk(chunk=pb.ArrayChunk(name=name, offset=offset, data=data))
                        if progress is not None:
                            progress(done, total)

            remaining = total - sum(held.values())
            deadline = self.timeout_s + remaining / self.min_rate_bytes_s
            return self.stub.UploadScene(messages(), timeout=deadline, metadata=self.metadata)

        return self._call(attempt).scene_id

    # --- jobs ---------------------------------------------------------------------------------

    def submit(self, scene_id: str, request: SolveRequest = SolveRequest()) -> str:
        message = pb.SubmitJobRequest(scene_id=scene_id, options=request_to_proto(request))
        status = self._call(lambda: self.stub.SubmitJob(message, timeout=self.timeout_s, metadata=self.metadata))
        return status.job_id

    def status(self, job_id: str) -> JobStatus:
        return JobStatus.from_proto(self._call(
            lambda: self.stub.GetJob(pb.GetJobRequest(job_id=job_id), timeout=self.timeout_s, metadata=self.metadata)
        ))  # fmt: skip

    def jobs(self, page_size: int = 0) -> Iterator[JobStatus]:
        """Every job of this rig, oldest first, fetched a page at a time."""
        token = ""
        while True:
            request = pb.ListJobsRequest(page_size=page_size, page_token=token)
            reply = self._call(lambda r=request: self.stub.ListJobs(r, timeout=self.timeout_s, metadata=self.metadata))
            yield from map(JobStatus.from_proto, reply.jobs)
            token = reply.next_page_token
            if not token:
                return

    def watch(self, job_id: str) -> Iterator[JobEvent]:
        """Events until the job ends; re-opens the stream every ``watch_s`` and reconnects (bounded) if the
        server goes away meanwhile."""
        delay = self.retry.first_delay_s
        failures = 0
        while True:
            received = False
            try:
                for event in self.stub.WatchJob(
                    pb.WatchJobRequest(job_id=job_id), timeout=self.watch_s, metadata=self.metadata
                ):
                    failures, received = 0, True
                    event = JobEvent.from_proto(event)
                    yield event
                    if event.status.state.ended:
                        return
                return
            except grpc.RpcError as error:
                if error.code() == grpc.StatusCode.DEADLINE_EXCEEDED and received:
                    continue  # the stream's own deadline: open the next one
                failures += 1
                delay = self._wait_or_raise(error, failures, delay)

    def cancel(self, job_id: str) -> JobStatus:
        request = pb.CancelJobRequest(job_id=job_id)
        return JobStatus.from_proto(
            self._call(lambda: self.stub.CancelJob(request, timeout=self.timeout_s, metadata=self.metadata))
        )

    def result(self, job_id: str, out_dir: str | Path) -> ResultSummary:
        """Write the job's result files (the same as ``depth-server solve``) into ``out_dir``, streamed to disk
        as they arrive: each goes to a hidden part file, is checked (length and sha256) and renamed once the
        whole result arrived. Never overwrites; a broken stream leaves no part behind and is retried."""
        out = Path(out_dir)
        refuse_overwrite(out, EARLIER_RESULTS)

        def fetch() -> ResultSummary:
            parts = _ResultParts(out)
            try:
                metadata = None
                request = pb.GetResultRequest(job_id=job_id)
                for chunk in self.stub.GetResult(request, timeout=self.watch_s, metadata=self.metadata):
                    kind = chunk.WhichOneof("kind")
                    if kind == "metadata":
                        metadata = chunk.metadata
                    elif kind == "file":
                        parts.begin(chunk.file)
                    elif kind == "chunk":
                        parts.write(chunk.chunk.name, chunk.chunk.data)
                if metadata is None:
                    raise DepthServiceError(grpc.StatusCode.DATA_LOSS, "the result came without its metadata")
                summary = summary_from_proto(metadata)
                parts.publish()
                return summary
            except WireError as error:
                raise DepthServiceError(grpc.StatusCode.DATA_LOSS, str(error)) from None
            finally:
                parts.discard()

        return self._call(fetch)

    def solve(
        self,
        scene_dir: str | Path,
        out_dir: str | Path,
        request: SolveRequest = SolveRequest(),
        progress: Callable[[JobEvent], None] | None = None,
    ) -> ResultSummary:
        """Upload, submit, watch and fetch: the result files land in ``out_dir``."""
        refuse_overwrite(Path(out_dir), EARLIER_RESULTS)
        job_id = self.submit(self.upload(scene_dir), request)
        final = None
        for event in self.watch(job_id):
            final = event
            if progress is not None:
                progress(event)
        if final is None or final.status.state != JobState.FINISHED:
            raise JobNotFinished(job_id, final.status if final is not None else None)
        return self.result(job_id, out_dir)
