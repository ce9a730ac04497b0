"""Build and run the gRPC depth server: service, health checking, reflection, TLS, graceful shutdown."""

from __future__ import annotations

import asyncio
import fcntl
import logging
import os
import shutil
import signal
import threading
from dataclasses import dataclass, field, fields
from pathlib import Path

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from defocus.v1 import depth_service_pb2 as pb
from defocus.v1 import depth_service_pb2_grpc as pb_grpc
from defocus_common.errors import InputError
from defocus_common.files import make_folder_private, private_files
from depth_server.service.auth import Authenticator, AuthInterceptor, load_tokens
from depth_server.service.executors import Executor, LocalExecutor
from depth_server.service.guard import DecodeGuard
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
    executor: str = "local"  # or "ray": jobs on Ray actors (depth_server.service.ray_executor)
    ray_address: str | None = None  # an existing cluster's HOST:PORT; None starts a Ray instance of the front's own
    ray_workers: int = 1  # actors, each owning one device (a GPU where the cluster has them)
    max_queue: int = 64
    max_rig_queue: int | None = None  # one rig's queued and running jobs, its share; None: rig_share()
    limits: Limits = field(default_factory=Limits)
    token_file: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    client_ca: Path | None = None
    marigold: str | None = None
    grace_s: float = 30.0
    stream_idle_s: float = 60.0  # an upload stream that sends nothing for this long is closed
    max_attempts: int = 3  # runs of one job before a job that keeps stopping the server is failed
    keepalive_s: float = 30.0  # ping each client this often; one that does not answer in keepalive_s/3 is dropped
    web: str | None = None  # HOST:PORT of the results page (depth_server.service.web); None: no page
    web_sessions: tuple[float, float] = (8.0, 24.0)  # the page's session idle time and lifetime, hours


HEALTH_POLL_S = 0.5


def check_config(config: ServerConfig) -> None:
    """Every numeric setting in its bounds, or a ValueError naming its flag."""
    positive = {
        "--max-queue": config.max_queue,
        "--grace-s": config.grace_s,
        "--stream-idle-s": config.stream_idle_s,
        "--max-attempts": config.max_attempts,
        "--keepalive-s": config.keepalive_s,
        "--ray-workers": config.ray_workers,
        **({} if config.max_rig_queue is None else {"--max-rig-queue": config.max_rig_queue}),
    }
    positive |= {f"--{f.name.replace('_', '-')}": getattr(config.limits, f.name) for f in fields(config.limits)}
    if config.max_rig_queue is not None and config.max_rig_queue > config.max_queue > 0:
        raise InputError(f"--max-rig-queue {config.max_rig_queue} is above --max-queue {config.max_queue}: one rig "
                         f"could fill the whole queue; give --max-rig-queue {config.max_queue} or less")  # fmt: skip
    if config.web is not None and config.token_file is None:
        raise InputError("--web needs --token-file: the browser logs in with a rig's token")
    may_be_zero = ("--min-free-bytes", "--min-upload-bytes-per-s")
    for flag, value in positive.items():
        if value < 0 or (value == 0 and flag not in may_be_zero):
            raise InputError(f"{flag} must be {'≥ 0' if flag in may_be_zero else '> 0'}, got {value}")


def rig_share(config: ServerConfig, tokens: dict[str, str] | None) -> int | None:
    """One rig's share of the queue: ``--max-rig-queue`` where given, else a quarter of ``--max-queue`` (16 of 64)
    where the token file names two rigs or more, else none (one rig has the whole queue)."""
    if config.max_rig_queue is not None:
        return config.max_rig_queue
    rigs = set(tokens.values()) if tokens else set()
    return max(1, config.max_queue // 4) if len(rigs) > 1 else None


_LOCKS: list = []  # open lock files, held for the life of the process


LOCK_NAME = ".lock"


def lock_data_dir(data: Path) -> None:
    """Hold an exclusive lock on ``data``: two servers must never share one data directory."""
    handle = open(data / LOCK_NAME, "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        owner = handle.read().strip() or "?"
        handle.close()
        raise InputError(f"--data-dir {data} is in use by another depth-server (pid {owner})") from None
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    _LOCKS.append(handle)


async def start(config: ServerConfig) -> tuple[grpc.aio.Server, JobQueue, int]:
    """Build, bind and start the server; returns it, its job queue and the bound port."""
    if (config.tls_cert is None) != (config.tls_key is None):
        raise InputError("--tls-cert and --tls-key go together")
    if config.client_ca is not None and config.tls_cert is None:
        raise InputError("--client-ca needs --tls-cert and --tls-key")
    check_config(config)
    # Everything that can be refused is read before the data folder is touched: a serve that fails leaves none.
    tokens = load_tokens(config.token_file) if config.token_file else None
    credentials = None
    if config.tls_cert is not None:
        credentials = grpc.ssl_server_credentials(
            [(Path(config.tls_key).read_bytes(), Path(config.tls_cert).read_bytes())],
            root_certificates=Path(config.client_ca).read_bytes() if config.client_ca else None,
            require_client_auth=config.client_ca is not None,
        )
    private_files()  # the data folder holds the rigs' scenes, results and job records: this user's alone
    data = Path(config.data_dir)
    executor = make_executor(config)  # a Ray cluster that does not answer is refused before the folder is made
    created = [p for p in (data, *data.parents) if not p.exists()]
    data.mkdir(parents=True, exist_ok=True)
    if make_folder_private(data):
        log.warning("--data-dir %s was open to other users; it is now 0700", data)
    try:
        return await _start_in(config, data, tokens, credentials, executor)
    except BaseException:
        executor.close()
        if created:  # only folders this call made, and only while they hold nothing but the empty skeleton
            top = created[-1]
            if all(p.is_dir() or p.name == LOCK_NAME for p in top.rglob("*")):
                shutil.rmtree(top, ignore_errors=True)
        raise


def make_executor(config: ServerConfig) -> Executor:
    """The configured executor; for ``ray``, connected to its cluster (InputError if none answers)."""
    if config.executor == "ray":
        from depth_server.service.ray_executor import RayExecutor, private_temp_dir

        temp_dir = None if config.ray_address else private_temp_dir(config.data_dir)
        return RayExecutor(config.ray_workers, config.ray_address, config.marigold, temp_dir=temp_dir)
    return LocalExecutor(list(config.devices))


async def _start_in(
    config: ServerConfig, data: Path, tokens, credentials, executor: Executor
) -> tuple[grpc.aio.Server, JobQueue, int]:
    lock_data_dir(data)
    scenes = SceneStore(data, config.limits)
    jobs = JobQueue(
        data,
        scenes,
        executor,
        max_queue=config.max_queue,
        max_rig_queue=rig_share(config, tokens),
        marigold=config.marigold,
        max_attempts=config.max_attempts,
    )
    auth = Authenticator(tokens)
    message_bytes = config.limits.max_chunk_bytes + (1 << 16)
    server = grpc.aio.server(
        interceptors=[AuthInterceptor(auth), DecodeGuard()],
        options=[
            ("grpc.max_receive_message_length", message_bytes),
            ("grpc.max_send_message_length", message_bytes),
            ("grpc.so_reuseport", 0),  # a second server on a busy port must fail, not share it
            # Find dead or frozen clients; let clients ping us as often as once a second (their own keepalive).
            ("grpc.keepalive_time_ms", int(config.keepalive_s * 1000)),
            ("grpc.keepalive_timeout_ms", int(max(config.keepalive_s / 3, 1.0) * 1000)),
            ("grpc.http2.ping_timeout_ms", int(max(config.keepalive_s / 3, 1.0) * 1000)),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_recv_ping_interval_without_data_ms", 1000),
            ("grpc.http2.max_ping_strikes", 0),
        ],
    )
    servicer = DepthServicer(scenes, jobs, auth, stream_idle_s=config.stream_idle_s)
    pb_grpc.add_DepthServiceServicer_to_server(servicer, server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection([SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME], server)
    try:
        if credentials is not None:
            port = server.add_secure_port(config.listen, credentials)
        else:
            port = server.add_insecure_port(config.listen)
    except RuntimeError:
        port = 0
    if port == 0:
        raise InputError(f"--listen {config.listen}: cannot bind (address in use or not local)")
    await server.start()
    if config.web is not None:
        _WEB[id(server)] = await _start_web(config, jobs, scenes, auth)
    jobs.start()
    serving = await update_health(jobs, health_servicer, None)
    monitor = asyncio.get_running_loop().create_task(watch_health(jobs, health_servicer, serving))
    _TASKS.append(monitor)  # held: the loop keeps only a weak reference to a task
    return server, jobs, port


_TASKS: list[asyncio.Task] = []
_WEB: dict[int, PageThread] = {}  # the results page, by its gRPC server's id


class PageThread:
    """The results page served by its own thread and event loop, so that no flood of page requests can hold up
    the gRPC server's loop (its health checks, uploads and job streams)."""

    def __init__(self, app, host: str, port: int, tls) -> None:
        self.app, self.host, self.port, self.tls = app, host, port, tls
        self.loop = asyncio.new_event_loop()
        self.runner = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="results page", daemon=True)

    def _run(self) -> None:
        from aiohttp import web

        asyncio.set_event_loop(self.loop)

        async def begin() -> None:
            self.runner = web.AppRunner(self.app, handler_cancellation=True)
            await self.runner.setup()
            try:
                await web.TCPSite(self.runner, self.host, self.port, ssl_context=self.tls).start()
            except BaseException:
                await self.runner.cleanup()
                raise

        try:
            self.loop.run_until_complete(begin())
        except BaseException as error:  # said by start(), on the caller's thread
            self._error = error
            self._ready.set()
            self.loop.close()
            return
        self._ready.set()
        self.loop.run_forever()
        self.loop.run_until_complete(self.runner.cleanup())
        self.loop.close()

    def start(self) -> PageThread:
        """Bind and serve; the bind's error (an OSError) is raised here."""
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise self._error
        return self

    def url(self) -> str:
        """How a browser reaches the page, as bound."""
        from defocus_common.web_session import page_url

        return page_url(*self.runner.addresses[0][:2], self.tls is not None)

    def stop(self) -> None:
        """Stop serving and wait for the page's thread to end (blocking)."""
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(30)


async def _start_web(config: ServerConfig, jobs: JobQueue, scenes: SceneStore, auth: Authenticator) -> PageThread:
    """The results page on ``config.web`` (``HOST:PORT``), over TLS with the server's certificate where it has one,
    in a thread of its own; InputError when it cannot bind."""
    from defocus_common.web_session import listen_address, page_tls, plaintext_warning, session_policy
    from depth_server.service.web.app import make_app

    host, port, loopback = listen_address(config.web)
    tls = page_tls(config.tls_cert, config.tls_key)
    if (warning := plaintext_warning(config.web, loopback, tls is not None)) is not None:
        log.warning("--web: %s", warning)
    app = make_app(jobs, scenes, auth, loopback=loopback, policy=session_policy(*config.web_sessions),
                   secure=tls is not None)  # fmt: skip
    try:
        return await asyncio.to_thread(PageThread(app, host, port, tls).start)
    except OSError as error:
        raise InputError(f"--web {config.web}: cannot bind ({error.strerror or error})") from None


async def stop_web(server: grpc.aio.Server) -> None:
    """Stop the results page of ``server`` (nothing without one)."""
    page = _WEB.pop(id(server), None)
    if page is not None:
        await asyncio.to_thread(page.stop)


def web_url(server: grpc.aio.Server) -> str | None:
    """The results page's URL as bound, or None without one."""
    page = _WEB.get(id(server))
    return None if page is None else page.url()


async def update_health(jobs: JobQueue, health_servicer: health.aio.HealthServicer, serving: bool | None) -> bool:
    """SERVING while the job queue can write its records and every worker lives, else NOT_SERVING (logged)."""
    fault = jobs.fault or jobs.executor.fault() or (None if jobs.workers_alive() else "a worker thread has stopped")
    if (fault is None) != serving:
        status = health_pb2.HealthCheckResponse.SERVING if fault is None else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await health_servicer.set(name, status)
        if fault is None:
            log.info("health: serving")
        else:
            log.error("health: not serving (%s)", fault)
    return fault is None


async def watch_health(jobs: JobQueue, health_servicer: health.aio.HealthServicer, serving: bool) -> None:
    while True:
        await asyncio.sleep(HEALTH_POLL_S)
        serving = await update_health(jobs, health_servicer, serving)


async def serve(config: ServerConfig, *, announce=print) -> None:
    """Run until SIGTERM or SIGINT, then stop accepting, let the running iteration end and persist state."""
    server, jobs, port = await start(config)
    host = config.listen.rsplit(":", 1)[0]
    workers = ", ".join(jobs.executor.where(slot) for slot in jobs.executor.slots)
    announce(f"depth-server listening on {host}:{port} (data {config.data_dir}, {config.executor} workers: {workers})")
    if (page := web_url(server)) is not None:
        announce(f"results page on {page} (log in with a rig's token from {config.token_file})")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    log.info("shutting down: no new calls; the running job stops at its next iteration and stays queued")
    await asyncio.gather(server.stop(grace=5.0), asyncio.to_thread(jobs.stop, config.grace_s), stop_web(server))
