"""Build and run the gRPC depth server: service, health checking, reflection, TLS, graceful shutdown."""

from __future__ import annotations

import asyncio
import fcntl
import logging
import os
import signal
from dataclasses import dataclass, field
from pathlib import Path

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from defocus.v1 import depth_service_pb2 as pb
from defocus.v1 import depth_service_pb2_grpc as pb_grpc
from depth_server.service.auth import Authenticator, AuthInterceptor, load_tokens
from depth_server.service.jobs import JobQueue
from depth_server.service.scenes import Limits, SceneStore
from depth_server.service.servicer import DepthServicer

log = logging.getLogger("depth_server.service")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["DepthService"].full_name


@dataclass(frozen=True)
class ServerConfig:
    listen: str = "127.0.0.1:50051"
    data_dir: Path = Path("depth-server-data")
    devices: tuple[str, ...] = ("cpu",)
    max_queue: int = 64
    limits: Limits = field(default_factory=Limits)
    token_file: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    client_ca: Path | None = None
    marigold: str | None = None
    grace_s: float = 30.0


_LOCKS: list = []  # open lock files, held for the life of the process


def lock_data_dir(data: Path) -> None:
    """Hold an exclusive lock on ``data``: two servers must never share one data directory."""
    handle = open(data / ".lock", "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        owner = handle.read().strip() or "?"
        handle.close()
        raise ValueError(f"--data-dir {data} is in use by another depth-server (pid {owner})") from None
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    _LOCKS.append(handle)


async def start(config: ServerConfig) -> tuple[grpc.aio.Server, JobQueue, int]:
    """Build, bind and start the server; returns it, its job queue and the bound port."""
    if (config.tls_cert is None) != (config.tls_key is None):
        raise ValueError("--tls-cert and --tls-key go together")
    if config.client_ca is not None and config.tls_cert is None:
        raise ValueError("--client-ca needs --tls-cert and --tls-key")
    data = Path(config.data_dir)
    data.mkdir(parents=True, exist_ok=True)
    lock_data_dir(data)
    scenes = SceneStore(data, config.limits)
    jobs = JobQueue(data, scenes, list(config.devices), max_queue=config.max_queue, marigold=config.marigold)
    auth = Authenticator(load_tokens(config.token_file) if config.token_file else None)
    message_bytes = config.limits.max_chunk_bytes + (1 << 16)
    server = grpc.aio.server(
        interceptors=[AuthInterceptor(auth)],
        options=[
            ("grpc.max_receive_message_length", message_bytes),
            ("grpc.max_send_message_length", message_bytes),
            ("grpc.so_reuseport", 0),  # a second server on a busy port must fail, not share it
        ],
    )
    pb_grpc.add_DepthServiceServicer_to_server(DepthServicer(scenes, jobs, auth), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection([SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME], server)
    try:
        if config.tls_cert is not None:
            credentials = grpc.ssl_server_credentials(
                [(Path(config.tls_key).read_bytes(), Path(config.tls_cert).read_bytes())],
                root_certificates=Path(config.client_ca).read_bytes() if config.client_ca else None,
                require_client_auth=config.client_ca is not None,
            )
            port = server.add_secure_port(config.listen, credentials)
        else:
            port = server.add_insecure_port(config.listen)
    except RuntimeError:
        port = 0
    if port == 0:
        raise ValueError(f"--listen {config.listen}: cannot bind (address in use or not local)")
    await server.start()
    jobs.start()
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return server, jobs, port


async def serve(config: ServerConfig, *, announce=print) -> None:
    """Run until SIGTERM or SIGINT, then stop accepting, let the running iteration end and persist state."""
    server, jobs, port = await start(config)
    host = config.listen.rsplit(":", 1)[0]
    announce(f"depth-server listening on {host}:{port} (data {config.data_dir}, devices {', '.join(config.devices)})")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    log.info("shutting down: no new calls; the running job stops at its next iteration and stays queued")
    await asyncio.gather(server.stop(grace=5.0), asyncio.to_thread(jobs.stop, config.grace_s))
