"""A real depth-server process on a loopback port, for service tests."""

from __future__ import annotations

import signal
import socket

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
