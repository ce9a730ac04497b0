"""The job queue's account of a worker that goes away: lost mid-job (an attempt spent, bounded by
``max_attempts``) against unable to start the job (no attempt spent), with a runner that fails on cue."""

from __future__ import annotations

from pathlib import Path

from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.service.executors import LocalExecutor, WorkerLost, WorkerUnavailable
from depth_server.service.jobs import JobQueue
from tests.conftest import wait_until
from tests.support.scenes import SceneFolders


def _run(tmp_path: Path, failures: list[Exception], max_attempts: int = 3):
    """One job through a queue whose runner raises ``failures`` in turn, then finishes; its final record."""
    calls = []

    def runner(scene_dir, out_dir, request, device, progress, should_stop) -> bool:
        calls.append(device)
        if len(calls) <= len(failures):
            raise failures[len(calls) - 1]
        out_dir.mkdir(parents=True)
        (out_dir / "depth.npy").write_bytes(b"x")
        return True

    queue = JobQueue(
        tmp_path, SceneFolders(Path(".")), LocalExecutor(["cpu"], runner), max_attempts=max_attempts, retry_wait_s=0.01
    )
    queue.start()
    try:
        job = queue.submit("rig", "s1", SolveRequest(SolveOptions(iterations=1)))[0].job_id
        wait_until(lambda: queue.get("rig", job).state in ("finished", "failed"), 30, "the job to end")
        return queue.get("rig", job), len(calls)
    finally:
        queue.stop()


def test_a_worker_that_cannot_start_the_job_spends_no_attempt(tmp_path):
    record, calls = _run(tmp_path, [WorkerUnavailable("its cluster is not answering")] * 5)
    assert (record.state, record.attempts, calls) == ("finished", 1, 6)


def test_a_worker_lost_mid_job_spends_an_attempt_and_max_attempts_bounds_them(tmp_path):
    record, calls = _run(tmp_path / "a", [WorkerLost("worker ray-0 was lost mid-job")])
    assert (record.state, record.attempts, calls) == ("finished", 2, 2)
    record, calls = _run(tmp_path / "b", [WorkerLost("worker ray-0 was lost mid-job")] * 3)
    assert (record.state, record.attempts, calls) == ("failed", 3, 3)
    assert record.error == "worker ray-0 was lost mid-job, in each of its 3 attempts"
