"""The ``ray`` executor on a real local Ray instance (CPU actors): jobs of two rigs spread over two workers,
models loaded once per worker, progress and cancel through the actor, a worker killed mid-job, the front's
driver process killed mid-job, a full disk under the result, a cluster that does not answer. The job queue
runs in this process, as in the server; the server's own Ray start-up, its restarts and a lost cluster are
in tests/service/test_ray_service.py."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from defocus_common.solve_options import SolveOptions, SolveRequest  # noqa: E402
from depth_server.service.jobs import JobQueue  # noqa: E402
from depth_server.service.ray_executor import ClusterError, RayExecutor  # noqa: E402
from depth_server.solve_job import solve_scene_dir  # noqa: E402
from tests.conftest import headway, torch_threads, wait_progressing, wait_until  # noqa: E402
from tests.support.processes import ray_temp_dir, started_here  # noqa: E402
from tests.support.scenes import SceneFolders, refined, slanted_plane, texture, write_test_scene  # noqa: E402
from tests.support.service_attack import fill_disk, small_disk  # noqa: E402
from tests.support.tiny_marigold import add_tiny_text_encoder, build_tiny_marigold  # noqa: E402

pytestmark = pytest.mark.xdist_group("ray")  # one Ray cluster at a time on a machine: `make test` runs two workers


@pytest.fixture(scope="module")
def address():
    """One local Ray instance for this module's executors to join (each executor's driver is a process of its
    own, as in the server), in a temporary folder of its own; its processes ended before the next module."""
    with ray_temp_dir(), started_here() as processes:
        ray.init(address="local", num_cpus=3, include_dashboard=False, log_to_driver=False, configure_logging=False)
        yield ray.get_runtime_context().gcs_address
        processes.refresh()
        ray.shutdown()


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("marigold")
    build_tiny_marigold(root)
    add_tiny_text_encoder(root)
    return root


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> SceneFolders:
    root = tmp_path_factory.mktemp("scenes")
    folders = {}
    for k, (rig, scene) in enumerate([("rig-a", "s1"), ("rig-a", "s2"), ("rig-b", "s1"), ("rig-b", "s2")]):
        folders[(rig, scene)] = write_test_scene(
            root / rig / scene, np.roll(texture(32, 48), 7 * k, axis=1), slanted_plane(32, 48, 1.3 + 0.1 * k, 2.2)
        )
    return SceneFolders(folders)


def _queue(tmp_path: Path, scenes: SceneFolders, executor: RayExecutor, **kwargs) -> JobQueue:
    queue = JobQueue(tmp_path / "data", scenes, executor, marigold=executor.marigold, retry_wait_s=0.1, **kwargs)
    queue.start()
    return queue


def _offline(scene_dir: Path, out: Path, request: SolveRequest, marigold: Path | None = None) -> np.ndarray:
    """The offline solve's depth, on one torch thread as an actor with one CPU runs it."""
    request = SolveRequest(**{**request.__dict__, "marigold": str(marigold) if marigold else None})
    with torch_threads(1):
        solve_scene_dir(scene_dir, out, request)
    return np.load(out / "depth.npy")


def test_jobs_of_two_rigs_spread_over_two_workers_each_loading_its_model_once(address, tmp_path, scenes, weights):
    executor = RayExecutor(2, address, str(weights))
    queue = _queue(tmp_path, scenes, executor)
    request = SolveRequest(SolveOptions(iterations=4), prior="marigold-lcm")
    try:
        jobs = [queue.submit(rig, scene, request)[0].job_id for rig, scene in scenes.folders]
        finished = lambda: all(queue._jobs[j].state == "finished" for j in jobs)  # noqa: E731
        wait_progressing(finished, headway(queue, *jobs), 120, "four jobs to finish")
        records = [queue._jobs[j] for j in jobs]
        assert {r.worker.split()[0] for r in records} == {"ray-0", "ray-1"}, [r.worker for r in records]
        assert all(re.fullmatch(r"ray-\d pid \d+ on node [0-9a-f]{8} \S+ \(cpu\)", r.worker) for r in records)
        assert executor.model_loads() == 2  # one per worker, not one per job
        (rig, scene), record = next(iter(scenes.folders)), records[0]
        want = _offline(scenes.folders[(rig, scene)], tmp_path / "offline", request, weights)
        got = np.load(queue.result_dir(record.job_id) / "depth.npy")
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
        assert sorted(p.name for p in queue.result_dir(record.job_id).iterdir()) == sorted(
            p.name for p in (tmp_path / "offline").iterdir()
        )
    finally:
        queue.stop()


def test_progress_reaches_the_front_and_a_cancel_stops_the_actor(address, tmp_path, scenes):
    executor = RayExecutor(1, address, None)
    queue = _queue(tmp_path, scenes, executor)
    try:
        job = queue.submit("rig-a", "s1", refined(100_000))[0].job_id
        wait_progressing(lambda: queue._jobs[job].iteration >= 5, headway(queue, job), 120, "iterations reported")
        queue.cancel("rig-a", job)
        wait_until(lambda: queue._jobs[job].state == "cancelled", 10, "the cancel to stop the actor's solve")
        assert queue._jobs[job].iteration < 100_000 and not queue.result_dir(job).exists()
    finally:
        queue.stop()


@pytest.mark.parametrize("victim", ["worker", "driver"])
def test_a_process_killed_mid_job_hands_the_job_on_with_the_offline_result(victim, address, tmp_path, scenes):
    """SIGKILL of the actor's process (the job finishes on the other worker) or of the front's driver process
    (a new driver and actor take the job)."""
    executor = RayExecutor(2 if victim == "worker" else 1, address, None)
    queue = _queue(tmp_path, scenes, executor)
    request = refined(150)
    try:
        job = queue.submit("rig-b", "s2", request)[0].job_id
        wait_progressing(lambda: queue._jobs[job].iteration >= 3, headway(queue, job), 120, "the job to be running")
        first, driver = queue._jobs[job].worker, executor._driver
        os.kill(
            int(re.search(r"pid (\d+)", first).group(1)) if victim == "worker" else driver.process.pid, signal.SIGKILL
        )
        finished = lambda: queue._jobs[job].state == "finished"  # noqa: E731
        wait_progressing(finished, headway(queue, job), 120, "the job to finish after the kill")
        record = queue._jobs[job]
        assert record.attempts == 2 and record.worker != first and not record.error
        assert (executor._driver is driver) == (victim == "worker")
        want = _offline(scenes.folders[("rig-b", "s2")], tmp_path / "offline", request)
        np.testing.assert_allclose(np.load(queue.result_dir(job) / "depth.npy"), want, rtol=1e-4, atol=1e-5)
        wait_until(lambda: "(starting)" not in executor.where(first.split()[0]), 120, "the killed slot's new actor")
        assert executor.where(first.split()[0]) != first
    finally:
        queue.stop()


def test_a_full_disk_under_the_driver_s_result_write_puts_the_job_back_until_there_is_room(address, tmp_path, scenes):
    """The driver process writes the result files into the queue's folder: its ENOSPC crosses the pipe as an
    OSError with its errno, so the queue treats it as the local executor's (queued again, not failed)."""
    with small_disk(tmp_path / "disk", 8) as disk:
        queue = _queue(disk, scenes, RayExecutor(1, address, None))
        request = refined(60)
        try:
            job = queue.submit("rig-b", "s1", request)[0].job_id
            wait_progressing(lambda: queue._jobs[job].iteration >= 3, headway(queue, job), 120, "the job to be running")
            filler = fill_disk(disk)
            wait_until(lambda: queue.fault is not None, 60, "the result and then the record to meet the full disk")
            filler.unlink()
            finished = lambda: queue._jobs[job].state == "finished"  # noqa: E731
            wait_progressing(finished, headway(queue, job), 120, "the job to finish once there is room")
            assert queue._jobs[job].attempts == 2 and not queue._jobs[job].error and queue.fault is None
            want = _offline(scenes.folders[("rig-b", "s1")], tmp_path / "offline", request)
            np.testing.assert_allclose(np.load(queue.result_dir(job) / "depth.npy"), want, rtol=1e-4, atol=1e-5)
        finally:
            queue.stop()


def test_a_cluster_that_does_not_answer_is_one_clear_line(tmp_path):
    with pytest.raises(ClusterError, match=r"--ray-address 127\.0\.0\.1:9: no Ray cluster answers there .*ray start"):
        RayExecutor(1, "127.0.0.1:9", None)
    data = tmp_path / "data"
    done = subprocess.run(
        [sys.executable, "-m", "depth_server.cli", "serve", "--executor", "ray", "--ray-address", "127.0.0.1:9",
         "--data-dir", str(data)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode != 0 and not data.exists()
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Ray cluster answers there" in lines[0] and "ray start --head" in lines[0], lines


def test_a_token_refusal_is_told_apart_in_both_shapes_ray_raises_it():
    from ray.exceptions import AuthenticationError

    from depth_server.service.ray_driver import _join_failure
    from depth_server.service.ray_messages import JoinFailed

    why = "RPC error: InvalidAuthToken: Authentication token is missing or incorrect"
    assert _join_failure(AuthenticationError(f"{why}. To connect to a cluster …")) == JoinFailed(True, why)
    try:  # ray.init's other shape: the traceback only in a RuntimeError's text
        try:
            trace = f"Traceback …\nray.exceptions.AuthenticationError: {why}. Ensure …"
            raise RuntimeError(f"Failed to connect to GCS. Last connection error: {trace}")
        except RuntimeError as inner:
            raise ConnectionError("Failed to connect to Ray cluster at 10.0.0.1:6379") from inner
    except ConnectionError as error:
        assert _join_failure(error) == JoinFailed(True, why)
    assert _join_failure(ConnectionError("refused")) == JoinFailed(False, "ConnectionError: refused")


def test_a_worker_that_cannot_start_is_reported_in_health_within_the_bound(address, monkeypatch):
    import asyncio
    import threading

    from depth_server.service import ray_executor
    from depth_server.service.executors import WorkerLost
    from depth_server.service.server import update_health

    monkeypatch.setattr(ray_executor, "WORKER_START_S", 2.0)
    executor = RayExecutor(4, address, None)  # the instance has 3 CPUs and each actor takes one: one cannot start
    stop = threading.Event()

    def prepare(slot: str) -> None:
        try:
            executor.prepare(slot, stop.is_set)
        except WorkerLost:  # the actor that never started, ended by close()
            pass

    threads = [threading.Thread(target=prepare, args=(slot,)) for slot in executor.slots]
    for thread in threads:
        thread.start()
    try:
        wait_until(lambda: executor.fault() is not None, 10, "a slow worker start reported")
        assert "has not started within 2 s: the Ray cluster cannot place or start its actor" in executor.fault()

        def ready() -> list[str]:
            return [slot for slot in executor.slots if executor.where(slot).startswith(f"{slot} pid ")]

        wait_until(lambda: len(ready()) == 3, 120, "three workers up")
        (stuck,) = set(executor.slots) - set(ready())
        assert executor.fault().startswith(f"worker {stuck} has not started"), executor.fault()  # the others cleared

        class Health:
            def __init__(self):
                self.said = []

            async def set(self, name, status):
                self.said.append((name, status))

        class Queue:
            fault = None

            def __init__(self, executor):
                self.executor = executor

            def workers_alive(self):
                return True

        health = Health()
        assert asyncio.run(update_health(Queue(executor), health, True)) is False
        assert {status for _, status in health.said} == {2}  # NOT_SERVING
    finally:
        stop.set()
        executor.close()
        for thread in threads:
            thread.join(30)


def test_the_fronts_own_ray_files_go_to_a_private_folder_under_the_data_dir_or_a_short_private_one(
    tmp_path, monkeypatch
):
    import shutil
    import tempfile

    from depth_server.service.ray_executor import private_temp_dir

    short = Path(tempfile.mkdtemp(prefix="dsd-", dir="/tmp"))
    try:
        (short / "data" / "ray").mkdir(parents=True, mode=0o777)  # an earlier run's, too open: tightened
        assert private_temp_dir(short / "data") == short / "data" / "ray" / "r"  # Ray makes "r" 0777 itself
        assert (short / "data" / "ray").stat().st_mode & 0o777 == 0o700
    finally:
        shutil.rmtree(short)
    monkeypatch.delenv("RAY_TMPDIR", raising=False)
    deep = tmp_path / ("x" * 40) / "data"  # its sockets' paths would pass 107 characters
    fallback = private_temp_dir(deep)
    try:
        assert fallback.parent.parent == Path("/tmp") and fallback.parent.name.startswith("dsray-")
        assert fallback.parent.stat().st_mode & 0o777 == 0o700 and not (deep / "ray").exists()
        again = private_temp_dir(deep)
        shutil.rmtree(again.parent)
        assert again != fallback  # each start its own, never one another user made
    finally:
        shutil.rmtree(fallback.parent)
