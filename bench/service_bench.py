"""The service with a long history and under a stream of jobs, on loopback against real server processes.

1. History: 20,006 ended job records of one rig on disk. Prints the server's first start (which compacts
   them into jobs/ended.jsonl) and its second start (which reads that one file), a ListJobs page of
   1000 and the walk over every page, and the health check's latency alone (the baseline) and while
   another client pages through ListJobs as fast as it can (the ratio shows whether the event loop
   waits behind it).
2. Soak: N tiny jobs one after another; the server's RSS after each block of jobs, and the growth per
   job over the second half (after the allocator and the caches have settled).

    python -m bench.service_bench [--records 20006] [--jobs 96]      # from the repository root
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from capture_agent.client import DepthClient
from defocus.v1 import depth_service_pb2 as pb
from defocus.v1 import depth_service_pb2_grpc as pb_grpc
from defocus_common.solve_options import SolveOptions, SolveRequest
from tests.support.scenes import slanted_plane, texture, write_test_scene
from tests.support.server_process import ServerProcess


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def health_latencies(target: str, n: int) -> list[float]:
    out = []
    with grpc.insecure_channel(target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        for _ in range(n):
            start = time.perf_counter()
            stub.Check(health_pb2.HealthCheckRequest(), timeout=30)
            out.append(time.perf_counter() - start)
            time.sleep(0.01)
    return out


def history(root: Path, records: int) -> None:
    data = root / "history"
    (data / "jobs").mkdir(parents=True)
    for n in range(records):
        job_id = f"{n:032x}"
        doc = {"job_id": job_id, "rig": "default", "scene_id": "s", "options": {}, "state": "finished",
               "created_at": 1.7e9 + n, "finished_at": 1.7e9 + n + 1, "attempts": 1}  # fmt: skip
        (data / "jobs" / f"{job_id}.json").write_text(json.dumps(doc))
    for label in ("first start (compacts)", "second start (one file)"):
        start = time.perf_counter()
        server = ServerProcess(data).start()
        print(f"{label}: {time.perf_counter() - start:.2f} s for {records} records")
        if label.startswith("second"):
            break
        server.kill()
    try:
        _page_and_probe(server)
    finally:
        server.kill()


def _page_and_probe(server: ServerProcess) -> None:
    with grpc.insecure_channel(server.target) as channel:
        stub = pb_grpc.DepthServiceStub(channel)
        start = time.perf_counter()
        stub.ListJobs(pb.ListJobsRequest(page_size=1000), timeout=60)
        page_s = time.perf_counter() - start
        start, token, seen = time.perf_counter(), "", 0
        while True:
            reply = stub.ListJobs(pb.ListJobsRequest(page_size=1000, page_token=token), timeout=60)
            seen, token = seen + len(reply.jobs), reply.next_page_token
            if not token:
                break
        walk_s = time.perf_counter() - start
        print(f"ListJobs: one page of 1000 in {page_s * 1000:.1f} ms; all {seen} in {walk_s:.2f} s")
        alone = health_latencies(server.target, 50)
        stop = threading.Event()

        def hammer() -> None:
            with grpc.insecure_channel(server.target) as other:
                s = pb_grpc.DepthServiceStub(other)
                while not stop.is_set():
                    s.ListJobs(pb.ListJobsRequest(page_size=1000), timeout=60)

        thread = threading.Thread(target=hammer)
        thread.start()
        loaded = health_latencies(server.target, 50)
        stop.set()
        thread.join()
        a, b = statistics.median(alone), statistics.median(loaded)
        print(
            f"health check: median {a * 1000:.2f} ms alone, {b * 1000:.2f} ms beside ListJobs (ratio {b / a:.1f}); "
            f"worst {max(loaded) * 1000:.1f} ms"
        )


def soak(root: Path, jobs: int) -> None:
    scene = write_test_scene(root / "scene", texture(48, 64), slanted_plane(48, 64, 1.6, 2.4), f_numbers=(8.0,))
    request = SolveRequest(SolveOptions(iterations=10))
    with ServerProcess(root / "soak") as server, DepthClient(server.target) as client:
        scene_id = client.upload(scene)
        samples = [(0, rss_mb(server.proc.pid))]
        block = max(jobs // 8, 1)
        start = time.perf_counter()
        for n in range(1, jobs + 1):
            job = client.submit(scene_id, request)
            for _ in client.watch(job):
                pass
            if n % block == 0:
                samples.append((n, rss_mb(server.proc.pid)))
        seconds = time.perf_counter() - start
    print(f"soak: {jobs} jobs in {seconds:.1f} s; RSS (MB) after " + ", ".join(f"{n}: {m:.0f}" for n, m in samples))
    half = [s for s in samples if s[0] >= jobs // 2]
    if len(half) >= 2:
        growth = (half[-1][1] - half[0][1]) / (half[-1][0] - half[0][0])
        print(f"soak: RSS growth over the second half {growth * 1000:.0f} kB per job")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=20006)
    parser.add_argument("--jobs", type=int, default=96)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        history(Path(tmp), args.records)
        soak(Path(tmp), args.jobs)


if __name__ == "__main__":
    main()
