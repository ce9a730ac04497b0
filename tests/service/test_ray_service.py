"""``depth-server serve --executor ray`` as a real process. With a Ray instance of its own: WatchJob follows
a job on an actor, ListJobs names the worker; the front killed mid-job and restarted runs the job once more
to one result; SIGTERM stops its Ray instance, and a SIGKILLed front's Ray processes do not outlive it. With a
cluster started by `ray start --head` (token authentication on): a front with the wrong token is refused
in one error that says what to set; with two workers, the cluster lost while the front runs puts
the running job back in the queue, the front keeps serving, and the jobs run once the cluster is back."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray")

from capture_agent.client import DepthClient
from defocus.v1 import depth_service_pb2 as pb
from defocus_common.scene import write_scene
from depth_server.service.ray_executor import ClusterError, RayExecutor
from depth_server.solve_job import solve_scene_dir
from tests.conftest import torch_threads, wait_until
from tests.support.processes import ProcessTree, ray_temp_dir
from tests.support.scenes import make_scene, refined, slanted_plane, texture
from tests.support.server_process import ServerProcess, free_port

pytestmark = pytest.mark.xdist_group("ray")  # one Ray cluster at a time on a machine: `make test` runs two workers


@pytest.fixture
def ray_processes():
    """The Ray processes this test starts, followed by PID from the processes it starts them from (never by a look
    over the whole machine: another test's Ray instance may still be winding down), in a Ray temporary folder of
    their own; SIGKILLed at the end (a SIGKILLed front's raylet agents exit on their own ~1 min later)."""
    with ray_temp_dir():
        tree = ProcessTree()
        yield tree
        tree.kill()


@pytest.fixture
def short_data_dir():
    """A data folder whose path leaves room for Ray's socket paths under DATA/ray (107 characters in all)."""
    import shutil
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="dsd-", dir="/tmp"))
    yield root / "data"
    shutil.rmtree(root, ignore_errors=True)


def test_front_restart_runs_the_job_once_more_and_ray_stops_with_it(tmp_path, scene_dir, ray_processes, short_data_dir):
    port = free_port()
    args = ("--executor", "ray", "--ray-workers", "1")
    data = short_data_dir
    first = ServerProcess(data, *args, port=port).start()
    own = data / "ray"  # the front's own Ray instance keeps its sockets under the data folder, private
    assert own.stat().st_mode & 0o777 == 0o700 and list(own.glob("r/session_*/sockets/raylet")), list(own.rglob("*"))
    with DepthClient(first.target) as client:
        job = client.submit(client.upload(scene_dir), refined(300))
        for event in client.watch(job):
            if event.progress is not None and event.progress.stage == "iterations" and event.progress.iteration >= 3:
                break
    ray_processes.track(first.proc.pid)  # the front, its driver, the Ray instance and its workers
    assert any("raylet" in line for line in ray_processes.left()), ray_processes.left()
    first.kill(signal.SIGKILL)
    assert not ray_processes.wait_gone(60, agents=False), "the killed front's Ray instance outlived it"
    record = json.loads((data / "jobs" / f"{job}.json").read_text())
    assert record["state"] == "running" and record["worker"].startswith("ray-0 pid ")

    with ServerProcess(data, *args, port=port) as second, DepthClient(second.target) as client:
        states = [e.status.state for e in client.watch(job)]
        assert states[-1] == pb.JOB_STATE_FINISHED
        (listed,) = client._call(lambda: client.stub.ListJobs(pb.ListJobsRequest(), timeout=10)).jobs
        assert listed.job_id == job and listed.attempts == 2 and listed.worker.startswith("ray-0 pid ")
        client.result(job, tmp_path / "result")
        ray_processes.track(second.proc.pid)
        assert second.kill(signal.SIGTERM) == 0
    assert np.load(tmp_path / "result" / "depth.npy").shape == (48, 64)
    assert not ray_processes.wait_gone(60, agents=False), "a front stopped by SIGTERM left Ray processes"


class Head:
    """A Ray head started as a user does (`ray start --head --block`), in a session of its own so that one
    SIGKILL of its group takes the whole cluster down at once (GCS, raylet, workers): a crash, not a stop."""

    def __init__(self, port: int, log: Path) -> None:
        self.port, self.log = port, log

    def start(self) -> Head:
        ray = Path(sys.executable).parent / "ray"
        args = [str(ray), "start", "--head", "--block", "--port", str(self.port), "--num-cpus", "2",
                "--include-dashboard=false", "--disable-usage-stats"]  # fmt: skip
        with self.log.open("a") as log:
            self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        wait_until(self._answers, 60, "the Ray head to listen")
        return self

    def _answers(self) -> bool:
        from depth_server.service.ray_driver import tcp_refusal

        assert self.proc.poll() is None, self.log.read_text()[-2000:]
        return tcp_refusal("127.0.0.1", self.port, 1.0) is None

    def crash(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(30)


def test_a_wrong_token_is_one_error_and_a_cluster_lost_while_the_front_runs_comes_back_to_its_jobs(
    tmp_path, scene_dir, ray_processes, monkeypatch
):
    monkeypatch.setenv("RAY_AUTH_MODE", "token")  # the head and the front share one token, as the README says
    token = secrets.token_hex(16)
    monkeypatch.setenv("RAY_AUTH_TOKEN", token)
    head = Head(free_port(), tmp_path / "head.log").start()
    ray_processes.track(head.proc.pid)
    address = f"127.0.0.1:{head.port}"
    with monkeypatch.context() as wrong:  # first a front with the wrong token (Ray's 20 tries cut to 3)
        wrong.setenv("RAY_AUTH_TOKEN", secrets.token_hex(16))
        wrong.setenv("RAY_gcs_server_port_wait_time_s", "3")
        with pytest.raises(ClusterError, match=r"refused this front \(.*InvalidAuthToken.*RAY_AUTH_TOKEN="):
            RayExecutor(1, address, None)
    front = ServerProcess(
        tmp_path / "data", "--executor", "ray", "--ray-address", address, "--ray-workers", "2", port=free_port()
    ).start()
    ray_processes.track(front.proc.pid)
    try:
        with DepthClient(front.target) as client:
            scene = client.upload(scene_dir)
            done = client.submit(scene, refined(10))
            assert [e.status.state for e in client.watch(done)][-1] == pb.JOB_STATE_FINISHED
            running = client.submit(scene, refined(150))
            for event in client.watch(running):
                if (
                    event.progress is not None
                    and event.progress.stage == "iterations"
                    and event.progress.iteration >= 3
                ):
                    break
            head.crash()
            wait_until(lambda: client.status(running).state == pb.JOB_STATE_QUEUED, 30, "the job back in the queue")

            # The front keeps serving: uploads, submits, records and finished results.
            other_scene = make_scene(texture(48, 64), slanted_plane(48, 64, 1.5, 2.5))
            other = write_scene(tmp_path / "other", replace(other_scene, info=replace(other_scene.info, id="other-1")))
            late = client.submit(client.upload(other), refined(10))
            client.result(done, tmp_path / "done")
            assert (tmp_path / "done" / "depth.npy").exists()
            time.sleep(3)
            assert [client.status(j).state for j in (running, late)] == [pb.JOB_STATE_QUEUED] * 2

            head = Head(head.port, head.log).start()  # the same address, a new cluster
            ray_processes.track(head.proc.pid)
            for job in (running, late):
                assert [e.status.state for e in client.watch(job)][-1] == pb.JOB_STATE_FINISHED
            assert [client.status(j).attempts for j in (done, running, late)] == [1, 2, 1]
            client.result(running, tmp_path / "running")
        with torch_threads(1):  # as the actor, which asked for one CPU
            solve_scene_dir(scene_dir, tmp_path / "offline", refined(150))
        np.testing.assert_allclose(
            np.load(tmp_path / "running" / "depth.npy"), np.load(tmp_path / "offline" / "depth.npy"),
            rtol=1e-4, atol=1e-5,
        )  # fmt: skip
        log = front.log_path.read_text()
        assert "ray cluster lost" in log and "ray cluster back" in log, log[-3000:]
    finally:
        front.kill(signal.SIGTERM)
        head.crash()
