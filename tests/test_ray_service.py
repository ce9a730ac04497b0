"""``depth-server serve --executor ray`` as a real process with a Ray instance of its own: WatchJob follows
a job on an actor, ListJobs names the worker; the front killed mid-job and restarted runs the job once more
to one result; SIGTERM stops its Ray instance, and a SIGKILLed front's Ray processes do not outlive it."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

pytest.importorskip("ray")

from capture_agent.client import DepthClient
from defocus.v1 import depth_service_pb2 as pb
from tests.scenes import refined
from tests.server_process import ServerProcess, free_port

AGENTS = ("ray::DashboardAgent", "ray::RuntimeEnvAgent")  # a raylet's helpers: they notice its end late


def _ray_processes(agents: bool = True) -> list[str]:
    """Ray's own processes on this machine: GCS, raylet, workers (and the raylet's agents)."""
    listing = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout.splitlines()
    return [
        line
        for line in listing
        if ("raylet" in line or "gcs_server" in line or "ray::" in line)
        and (agents or not any(a in line for a in AGENTS))
    ]


def _wait_gone(timeout_s: float, agents: bool = True) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while (left := _ray_processes(agents)) and time.monotonic() < deadline:
        time.sleep(0.25)
    return left


@pytest.fixture
def no_ray_left():
    assert not _ray_processes(), "Ray processes of something else are running"
    yield
    for line in _ray_processes():  # a SIGKILLed front's agents exit on their own ~1 min later: not during the tests
        with contextlib.suppress(ProcessLookupError):
            os.kill(int(line.split()[0]), signal.SIGKILL)


def test_front_restart_runs_the_job_once_more_and_ray_stops_with_it(tmp_path, scene_dir, no_ray_left):
    port = free_port()
    args = ("--executor", "ray", "--ray-workers", "1")
    first = ServerProcess(tmp_path / "data", *args, port=port).start()
    with DepthClient(first.target) as client:
        job = client.submit(client.upload(scene_dir), refined(300))
        for event in client.watch(job):
            if event.progress.iteration >= 3:
                break
    first.kill(signal.SIGKILL)
    assert not _wait_gone(30, agents=False), "the killed front's Ray instance outlived it"
    record = json.loads((tmp_path / "data" / "jobs" / f"{job}.json").read_text())
    assert record["state"] == "running" and record["worker"].startswith("ray-0 pid ")

    with ServerProcess(tmp_path / "data", *args, port=port) as second, DepthClient(second.target) as client:
        states = [e.status.state for e in client.watch(job)]
        assert states[-1] == pb.JOB_STATE_FINISHED
        (listed,) = client._call(lambda: client.stub.ListJobs(pb.ListJobsRequest(), timeout=10)).jobs
        assert listed.job_id == job and listed.attempts == 2 and listed.worker.startswith("ray-0 pid ")
        client.result(job, tmp_path / "result")
    assert np.load(tmp_path / "result" / "depth.npy").shape == (48, 64)
    assert not _wait_gone(30, agents=False), "a front stopped by SIGTERM left Ray processes"
