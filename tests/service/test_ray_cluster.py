"""A Ray node lost mid-job, on a real multi-node cluster on loopback (``ray.cluster_utils.Cluster``): the job
goes back to the queue and finishes on a worker of another node, with the offline solve's result."""

from __future__ import annotations

import re

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from ray.cluster_utils import Cluster  # noqa: E402

from depth_server.service.jobs import JobQueue  # noqa: E402
from depth_server.service.ray_executor import RayExecutor  # noqa: E402
from depth_server.solve_job import solve_scene_dir  # noqa: E402
from tests.conftest import headway, torch_threads, wait_progressing  # noqa: E402
from tests.support.processes import ray_temp_dir, started_here  # noqa: E402
from tests.support.scenes import SceneFolders, refined, slanted_plane, texture, write_test_scene  # noqa: E402

pytestmark = pytest.mark.xdist_group("ray")  # one Ray cluster at a time on a machine: `make test` runs two workers


@pytest.fixture
def processes():
    """The cluster in a temporary folder of its own, its processes followed from this one and ended after."""
    with ray_temp_dir(), started_here() as tree:
        yield tree


def test_a_lost_node_hands_its_job_to_a_worker_on_another_node(tmp_path, processes):
    scene_dir = write_test_scene(tmp_path / "scene", texture(32, 48), slanted_plane(32, 48, 1.4, 2.3))
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    queue = None
    try:
        nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]
        cluster.wait_for_nodes()
        executor = RayExecutor(1, cluster.address, None)
        queue = JobQueue(tmp_path / "data", SceneFolders(scene_dir), executor, retry_wait_s=0.1)
        queue.start()
        request = refined(400)
        job = queue.submit("rig-a", "s1", request)[0].job_id
        wait_progressing(lambda: queue._jobs[job].iteration >= 3, headway(queue, job), 120, "the job to run")
        lost = queue._jobs[job].worker
        node = re.search(r"node ([0-9a-f]{8})", lost).group(1)
        cluster.remove_node(next(n for n in nodes if n.node_id.startswith(node)))
        finished = lambda: queue._jobs[job].state == "finished"  # noqa: E731
        wait_progressing(finished, headway(queue, job), 120, "the job to finish on the second node")
        record = queue._jobs[job]
        assert record.attempts == 2 and record.worker != lost and not record.error
        with torch_threads(1):  # as the actor, which asked for one CPU
            solve_scene_dir(scene_dir, tmp_path / "offline", request)
        np.testing.assert_allclose(
            np.load(queue.result_dir(job) / "depth.npy"), np.load(tmp_path / "offline" / "depth.npy"),
            rtol=1e-4, atol=1e-5,
        )  # fmt: skip
    finally:
        if queue is not None:
            queue.stop()
        processes.refresh()
        cluster.shutdown()
