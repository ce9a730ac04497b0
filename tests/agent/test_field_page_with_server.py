"""The field page's solve and fetch buttons against a real depth server (in this process): "solve the last upload"
means the most recent one, ten quick clicks make one job, and ten concurrent fetches of one result all succeed."""

from __future__ import annotations

import asyncio
import time

from aiohttp.test_utils import TestClient, TestServer

from capture_agent.rig import read_rig
from capture_agent.web.app import make_app
from capture_agent.web.console import FieldConsole
from tests.agent.test_field_page import TOKEN, login, wait_for_end, write_rig
from tests.support.server_process import InProcessServer


async def _capture(client, headers, name: str) -> str:
    assert (await client.post("/api/capture", json={"scene": name}, headers=headers)).status == 202
    last = (await wait_for_end(client, "capture"))["activity"]["last"]
    assert last["ok"], last
    return last["scene_id"]


async def _finished(client, job_id: str) -> dict:
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        jobs = (await (await client.get("/api/jobs")).json())["jobs"]
        job = next(j for j in jobs if j["job_id"] == job_id)
        if job["state"] in ("finished", "failed", "cancelled"):
            return job
        await asyncio.sleep(0.5)
    raise AssertionError(f"job {job_id} did not end")


def test_solve_means_the_latest_upload_repeated_clicks_one_job_and_concurrent_fetches_all_succeed(tmp_path):
    with InProcessServer(tmp_path / "data") as server:
        console = FieldConsole(read_rig(write_rig(tmp_path, server.port)), simulate=True)

        async def main():
            async with TestClient(TestServer(make_app(console, TOKEN), host="127.0.0.1")) as client:
                headers = await login(client)
                first = await _capture(client, headers, "zzz-first")
                second = await _capture(client, headers, "aaa-second")
                assert (await client.post("/api/upload", headers=headers)).status == 202
                uploaded = (await wait_for_end(client, "upload"))["activity"]["last"]["uploaded"]
                assert [u["scene"] for u in uploaded] == [first, second]  # in the order they were captured

                clicks = await asyncio.gather(*[client.post("/api/solve", headers=headers) for _ in range(10)])
                answers = [await c.json() for c in clicks]
                assert all(a["ok"] for a in answers), answers
                assert {a["job_id"] for a in answers} == {answers[0]["job_id"]}
                assert sum(a["new"] for a in answers) == 1
                assert answers[0]["scene_id"] == uploaded[1]["scene_id"]  # aaa-second: the latest upload
                jobs = (await (await client.get("/api/jobs")).json())["jobs"]
                assert [j["scene_id"] for j in jobs] == [uploaded[1]["scene_id"]]

                job_id = answers[0]["job_id"]
                assert (await _finished(client, job_id))["state"] == "finished"
                fetches = await asyncio.gather(
                    *[client.post(f"/api/results/{job_id}", headers=headers) for _ in range(10)]
                )
                results = [await f.json() for f in fetches]
                assert all(f.status == 200 for f in fetches) and all(r["ok"] for r in results), results
                assert all(r["files"] == results[0]["files"] and "depth.npy" in r["files"] for r in results)

                again = await (await client.post("/api/solve", headers=headers)).json()
                assert again["new"] and again["job_id"] != job_id  # the last one ended: a click is a new solve

        asyncio.run(main())
