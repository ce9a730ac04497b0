"""A server that comes back is reached by the next client at once: the page makes a new client for every call, and
gRPC's core shares one connection per address between the channels alive at once, so without a pool of its own a new
client would wait out the backoff that the failed calls before it built up (up to two minutes)."""

import time
from concurrent import futures

import grpc
import pytest

from capture_agent.client import DepthClient, DepthServiceError, RetryPolicy
from tests.support.server_process import free_port

FAILING_S = 9.0  # calls refused this long: the shared connection's backoff grows past 5 s (1, 1.6, 2.6, 4.1, 6.6 s)


def test_a_new_client_reaches_a_server_that_came_back_without_waiting_out_earlier_clients_backoff():
    port = free_port()
    target = f"127.0.0.1:{port}"
    once = RetryPolicy(attempts=1)

    def refused(client: DepthClient) -> None:
        with pytest.raises(DepthServiceError) as away:
            list(client.jobs())
        assert away.value.code == grpc.StatusCode.UNAVAILABLE

    started, calls = time.monotonic(), 0
    with DepthClient(target, retry=once, timeout_s=2.0) as other:  # another of the page's calls, open throughout
        while time.monotonic() - started < FAILING_S:  # the page's refreshes while the server is away
            refused(other)
            with DepthClient(target, retry=once, timeout_s=2.0) as client:
                refused(client)
            calls += 1
            time.sleep(0.5)
        assert calls >= 5
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))  # no service: every call is UNIMPLEMENTED
        assert server.add_insecure_port(target) == port
        server.start()
        try:
            with DepthClient(target, retry=once, timeout_s=2.0) as client, pytest.raises(DepthServiceError) as answer:
                list(client.jobs())
            assert answer.value.code == grpc.StatusCode.UNIMPLEMENTED  # reached: the server answered, at once
        finally:
            server.stop(None)
