"""The results page under a flood, beside the gRPC server it shares a process with, on loopback.

A real ``depth-server serve --web`` process with two rigs. Rig A logs in to the results page and a separate
process floods it with 64 concurrent GETs (its jobs, its scenes, a result's depth.npy) for as long as the
measurements last. Measured idle, then under the flood, in the same run: the gRPC health check's latency
(median, 95th percentile, max of 200) and rig B's upload of a 960×720 scene (six float32 frames, 50 MB, median
of 7). Prints both and their ratios.

    python -m bench.page_flood [--concurrency 64]      # from the repository root
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import statistics
import tempfile
import time
from pathlib import Path

import aiohttp

from bench.service_bench import health_latencies
from bench.upload_bench import big_scene
from capture_agent.cli import main as agent
from capture_agent.client import DepthClient
from defocus_common.solve_options import SolveRequest
from tests.support.server_process import ServerProcess, free_port
from tests.support.service_attack import write_tokens

TOKENS = {"rig-a": "rig-a-token-0123456789", "rig-b": "rig-b-token-0123456789"}


def _flood(base: str, job_id: str, concurrency: int, stop, counted) -> None:
    async def main() -> None:
        jar = aiohttp.CookieJar(unsafe=True)
        async with aiohttp.ClientSession(base_url=base, cookie_jar=jar) as session:
            async with session.post("/api/login", json={"token": TOKENS["rig-a"]}) as response:
                assert response.status == 200, await response.text()
            urls = ["/api/jobs", "/api/scenes", f"/results/{job_id}/depth.npy"]

            async def worker(n: int) -> None:
                while not stop.is_set():
                    async with session.get(urls[n % len(urls)]) as response:
                        await response.read()
                        counted.value += 1

            await asyncio.gather(*[worker(n) for n in range(concurrency)])

    asyncio.run(main())


def _upload_s(target: str, scene: Path, runs: int = 7) -> float:
    times = []
    for _ in range(runs):
        with DepthClient(target, token=TOKENS["rig-b"]) as client:
            start = time.perf_counter()
            client.upload(scene)
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def _health(target: str) -> tuple[float, float, float]:
    ms = sorted(1000 * t for t in health_latencies(target, 200))
    return statistics.median(ms), ms[int(0.95 * len(ms))], ms[-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--concurrency", type=int, default=64)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        tokens = root / "tokens.txt"
        write_tokens(tokens, TOKENS)
        small = root / "small"
        agent(["simulate", "-o", str(small), "--resolution", "160x120"])
        big = big_scene(root / "big", 720, 960)
        web_port = free_port()
        server = ServerProcess(root / "data", "--token-file", str(tokens), "--web", f"127.0.0.1:{web_port}")
        with server:
            with DepthClient(server.target, token=TOKENS["rig-a"]) as client:
                job_id = client.submit(client.upload(small), SolveRequest())
                while not client.status(job_id).state.ended:
                    time.sleep(0.5)
            idle_health, idle_upload = _health(server.target), _upload_s(server.target, big)
            stop, counted = multiprocessing.Event(), multiprocessing.Value("l", 0)
            flood = multiprocessing.Process(
                target=_flood, args=(f"http://127.0.0.1:{web_port}", job_id, args.concurrency, stop, counted)
            )
            flood.start()
            time.sleep(2.0)  # the flood under way
            started, before = time.perf_counter(), counted.value
            flooded_health, flooded_upload = _health(server.target), _upload_s(server.target, big)
            rate = (counted.value - before) / (time.perf_counter() - started)
            stop.set()
            flood.join(30)
    print(f"results page flood: {args.concurrency} concurrent GETs, {rate:.0f} requests/s answered")
    print("gRPC health (ms)    median    p95    max")
    print(f"  idle             {idle_health[0]:7.2f} {idle_health[1]:6.2f} {idle_health[2]:6.2f}")
    print(f"  flooded          {flooded_health[0]:7.2f} {flooded_health[1]:6.2f} {flooded_health[2]:6.2f}"
          f"   median ×{flooded_health[0] / idle_health[0]:.2f}")  # fmt: skip
    print(f"rig B's 960×720 upload: idle {idle_upload:.2f} s, flooded {flooded_upload:.2f} s "
          f"(×{flooded_upload / idle_upload:.2f})")  # fmt: skip


if __name__ == "__main__":
    main()
