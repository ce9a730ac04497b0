"""The ``ray`` executor against the ``local`` one, on this machine's CPUs, with the tiny random Marigold checkpoint.

1. Throughput: 8 small marigold-lcm jobs (48×64, ``--iterations`` each) through the job queue with 1 and 2
   workers, local executor (device threads of one process) and Ray executor (actors on a Ray instance of its
   own); jobs per second and the 2-worker/1-worker ratio of each.
2. Per-job overhead of the Ray path: the median of a job's own time (started → finished, from its record),
   Ray minus local, one worker each.
3. Start-up: ``depth-server serve`` until it listens, ``--executor local`` and ``--executor ray``.
4. Model loads per job: before (every job loaded the checkpoint) and now (one per worker), and the time a
   second job saves (one load of the checkpoint, timed here).

    python -m bench.ray_bench [--iterations 20]      # from the repository root
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.prior.marigold import load_marigold
from depth_server.prior.models import PROCESS_MODELS
from depth_server.service.executors import LocalExecutor
from depth_server.service.jobs import JobQueue
from tests.support.scenes import slanted_plane, texture, write_test_scene
from tests.support.server_process import ServerProcess
from tests.support.tiny_marigold import add_tiny_text_encoder, build_tiny_marigold

JOBS = 8


class Folders:
    def __init__(self, folders: dict[str, Path]) -> None:
        self.folders = folders

    def require_scene(self, rig: str, scene_id: str) -> Path:
        return self.folders[scene_id]


def run_jobs(root: Path, scenes: Folders, executor, weights: Path, iterations: int) -> tuple[float, list[float], int]:
    """Seconds for all jobs (submitted at once), each job's own seconds, and the model loads of the workers."""
    queue = JobQueue(root, scenes, executor, marigold=str(weights), max_queue=JOBS + 2)
    request = SolveRequest(SolveOptions(iterations=iterations), prior="marigold-lcm")
    queue.start()
    try:
        # Every worker ready (its actor started, its model loaded by a first job) before the clock starts.
        while any(executor.where(slot).endswith("(starting)") for slot in executor.slots):
            time.sleep(0.05)
        warm = [queue.submit("bench", f"s{k}", request)[0].job_id for k in range(len(executor.slots))]
        while any(queue._jobs[j].state != "finished" for j in warm):
            time.sleep(0.02)
        start = time.perf_counter()
        jobs = [queue.submit("bench", f"s{k}", request)[0].job_id for k in range(JOBS)]
        while any(queue._jobs[j].state not in ("finished", "failed") for j in jobs):
            time.sleep(0.02)
        wall = time.perf_counter() - start
        failed = [queue._jobs[j].error for j in jobs if queue._jobs[j].state != "finished"]
        if failed:
            raise SystemExit(f"jobs failed: {failed}")
        own = [queue._jobs[j].finished_at - queue._jobs[j].started_at for j in jobs]
        loads = executor.model_loads() if hasattr(executor, "model_loads") else PROCESS_MODELS.loads
        return wall, own, loads
    finally:
        queue.stop()


def start_up_s(data: Path, *args: str) -> float:
    start = time.perf_counter()
    server = ServerProcess(data, *args).start()
    seconds = time.perf_counter() - start
    server.kill()
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=20, help="solver iterations per job")
    args = parser.parse_args()
    from depth_server.service.ray_executor import RayExecutor

    with tempfile.TemporaryDirectory(prefix="ray-bench-") as tmp:
        root = Path(tmp)
        weights = root / "weights"
        build_tiny_marigold(weights)
        add_tiny_text_encoder(weights)
        scenes = Folders(
            {f"s{k}": write_test_scene(root / f"scene{k}", np.roll(texture(48, 64), 5 * k, axis=1),
                                       slanted_plane(48, 64, 1.3 + 0.05 * k, 2.3)) for k in range(JOBS)}
        )  # fmt: skip
        rows: dict[tuple[str, int], tuple[float, list[float], int]] = {}
        for workers in (1, 2):
            rows[("local", workers)] = run_jobs(
                root / f"local{workers}", scenes, LocalExecutor(["cpu"] * workers), weights, args.iterations
            )
        for workers in (1, 2):  # each on a Ray instance of its own, as `serve --executor ray` starts one
            executor = RayExecutor(workers, None, str(weights))
            rows[("ray", workers)] = run_jobs(root / f"ray{workers}", scenes, executor, weights, args.iterations)

        start = time.perf_counter()
        load_marigold(weights)
        load_s = time.perf_counter() - start
        local_start = start_up_s(root / "serve-local")
        ray_start = start_up_s(root / "serve-ray", "--executor", "ray", "--ray-workers", "2")

    print(f"{JOBS} jobs of {args.iterations} iterations at 48×64, prior marigold-lcm (tiny random checkpoint), CPU")
    print(f"{'executor':>8} {'workers':>7} {'wall s':>7} {'jobs/s':>7} {'median job s':>12} {'model loads':>11}")
    for (name, workers), (wall, own, loads) in rows.items():
        jobs = JOBS + workers  # with the warm-up jobs
        print(f"{name:>8} {workers:>7} {wall:>7.2f} {JOBS / wall:>7.2f} {statistics.median(own):>12.3f} "
              f"{loads:>5} / {jobs} jobs")  # fmt: skip
    for name in ("local", "ray"):
        print(f"{name}: 2 workers / 1 worker throughput = {rows[(name, 1)][0] / rows[(name, 2)][0]:.2f}×")
    overhead = statistics.median(rows[("ray", 1)][1]) - statistics.median(rows[("local", 1)][1])
    print(f"per-job overhead of the Ray path (median job time, 1 worker): {overhead:+.3f} s")
    print(f"serve start-up until listening: local {local_start:.1f} s, ray (own instance, 2 workers) {ray_start:.1f} s")
    print("model loads: before, one per job; now one per worker and key (the local executor's device threads share "
          "this process's cache, so its count is cumulative over both runs)")  # fmt: skip
    print(f"one load of the tiny checkpoint, what each later job saves: {load_s:.2f} s")


if __name__ == "__main__":
    main()
