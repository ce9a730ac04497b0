"""A real depth-server process on a loopback port, for service tests."""

from __future__ import annotations

import asyncio
import logging
import signal
import socket
import threading
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from capture_agent.local_server import LocalServer


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess(LocalServer):
    def healthy(self) -> bool:
        with grpc.insecure_channel(self.target) as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
        return reply.status == health_pb2.HealthCheckResponse.SERVING

    def kill(self, sig: int = signal.SIGKILL, timeout_s: float = 60.0) -> int:
        return super().kill(sig, timeout_s)


class InProcessServer:
    """The same service in this process, on a thread of its own: for tests that never kill it, without the
    start-up of a process that imports torch again. Built from ``depth-server serve`` arguments exactly as
    the CLI builds it; its log goes to ``DATA_DIR.log`` as a process's does."""

    def __init__(self, data_dir: Path, *args: str, port: int = 0) -> None:
        from depth_server.cli import build_parser, serve_config

        self.data_dir = Path(data_dir)
        parsed = build_parser().parse_args(
            ["serve", "--listen", f"127.0.0.1:{port}", "--data-dir", str(self.data_dir), *args]
        )
        self.config = serve_config(parsed)
        self.port = 0
        self.log_path = self.data_dir.parent / f"{self.data_dir.name}.log"
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    healthy = ServerProcess.healthy

    def _serve(self) -> None:
        from depth_server.service.server import start, stop_web

        async def main() -> None:
            try:
                server, jobs, self.port = await start(self.config)
            except BaseException as error:
                self._error = error
                self._started.set()
                return
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            self._started.set()
            await self._stop.wait()
            await asyncio.gather(server.stop(grace=1.0), asyncio.to_thread(jobs.stop, 10.0), stop_web(server))

        asyncio.run(main())

    def __enter__(self) -> InProcessServer:
        self.data_dir.parent.mkdir(parents=True, exist_ok=True)
        self._handler = logging.FileHandler(self.log_path)
        logging.getLogger("depth_server").addHandler(self._handler)
        self._thread = threading.Thread(target=self._serve, name=f"server {self.data_dir.name}", daemon=True)
        self._thread.start()
        self._started.wait(60)
        if self._error is not None:
            raise self._error
        return self

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(60)
        logging.getLogger("depth_server").removeHandler(self._handler)
        self._handler.close()
