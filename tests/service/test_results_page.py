"""``depth-server serve --web``: the results page of the rig whose token the browser presents, attacked through its
HTTP API (no session, no CSRF, another rig's job, paths out of the result) and used in headless chromium."""

from __future__ import annotations

import asyncio
import time

import aiohttp
import pytest

from capture_agent.client import DepthClient
from defocus_common.solve_options import SolveRequest
from defocus_common.web_session import CSRF_HEADER
from tests.support.browser import CHROMIUM, PHONE, Chromium
from tests.support.server_process import InProcessServer, free_port
from tests.support.service_attack import write_secret

TOKEN_A, TOKEN_B = "a" * 20, "b" * 20


def _stepped_scene(folder):
    """A scene the simulated rig captured with a focus step (48×64, f/22 + f/8 + f/4, f/4 again after "near 2")."""
    import dataclasses

    from capture_agent.capture import capture_into
    from capture_agent.rig import FocusStep
    from capture_agent.sim.rig import simulated_rig_for_scene
    from tests.support.agent_helpers import BRACKET, textured_scene

    bracket = dataclasses.replace(BRACKET, f_numbers=(22.0, 8.0, 4.0), focus_step=FocusStep("near", 2))
    camera, depth, settings = simulated_rig_for_scene(textured_scene(48, 64), 0.05, 1.5, bracket, realsense=False)
    capture_into(folder, camera, depth, settings, "stepped", "stepped-1")
    return folder


@pytest.fixture(scope="module")
def served(tmp_path_factory, scene_dir):
    """A server with two rigs and its results page; rig-a has two finished jobs: the first one-sided, the second
    a scene with a focus-stepped frame."""
    root = tmp_path_factory.mktemp("results-page")
    write_secret(root / "tokens.txt", f"rig-a {TOKEN_A}\nrig-b {TOKEN_B}\n")
    (root / "secret.txt").write_text("not for the page")
    web_port = free_port()
    args = ("--token-file", str(root / "tokens.txt"), "--web", f"127.0.0.1:{web_port}")
    with InProcessServer(root / "data", *args) as server:
        with DepthClient(server.target, token=TOKEN_A) as client:
            job = client.submit(client.upload(scene_dir), SolveRequest())
            stepped = client.submit(client.upload(_stepped_scene(root / "stepped")), SolveRequest())
            deadline = time.monotonic() + 120
            while {client.status(j).state.label for j in (job, stepped)} != {"finished"}:
                assert time.monotonic() < deadline, client.status(job)
                time.sleep(0.2)
        yield f"http://127.0.0.1:{web_port}", job, stepped


async def _session(base: str, token: str | None) -> tuple[aiohttp.ClientSession, dict[str, str]]:
    session = aiohttp.ClientSession(base, cookie_jar=aiohttp.CookieJar(unsafe=True))
    if token is None:
        return session, {}
    async with session.post("/api/login", json={"token": token}) as reply:
        assert reply.status == 200
        return session, {CSRF_HEADER: (await reply.json())["csrf"]}


def test_a_rig_sees_its_own_jobs_and_results_and_nothing_else(served):
    base, job, stepped = served

    async def main():
        a, a_csrf = await _session(base, TOKEN_A)
        b, b_csrf = await _session(base, TOKEN_B)
        anonymous, _ = await _session(base, None)
        try:
            jobs = await (await a.get("/api/jobs")).json()
            assert jobs["rig"] == "rig-a" and {j["job_id"] for j in jobs["jobs"]} == {job, stepped}
            files = {j["job_id"]: set(j["files"]) for j in jobs["jobs"]}
            assert {"depth.png", "report.html", "solve.json"} <= files[job] and "report_side.png" not in files[job]
            assert {"side.npy", "report_side.png"} <= files[stepped]
            depth = await a.get(f"/results/{job}/depth.png")
            assert depth.status == 200 and depth.content_type == "image/png" and len(await depth.read()) > 1000
            report = await a.get(f"/results/{job}/report.html")
            policy = report.headers["Content-Security-Policy"]
            assert report.status == 200 and "script-src" not in policy
            assert "form-action 'none'" in policy and "base-uri 'none'" in policy  # no form or base to hijack
            summary = await (await a.get(f"/api/jobs/{job}/summary")).json()
            assert summary["iterations_run"] == 0 and summary["metrics"]["abs_rel"] > 0
            assert sorted((await (await a.get("/api/scenes")).json())["scenes"]) == ["stepped-1", "synthetic-1"]
            # rig-b: none of it, not even that it exists
            assert (await (await b.get("/api/jobs")).json())["jobs"] == []
            assert (await (await b.get("/api/scenes")).json())["scenes"] == []
            for path in (f"/results/{job}/depth.png", f"/api/jobs/{job}/summary"):
                assert (await b.get(path)).status == 404, path
            assert (await b.post(f"/api/jobs/{job}/cancel", headers=b_csrf)).status == 404
            # a malformed token (a lone surrogate) is refused as a wrong one, not a server error
            async with anonymous.post("/api/login", json={"token": "\ud800" + TOKEN_A}) as reply:
                assert reply.status == 401 and (await reply.json())["error"] == "that is not a rig's token here"
            # no session, no CSRF, another site
            for path in ("/api/jobs", "/api/scenes", f"/results/{job}/depth.png", f"/api/jobs/{job}/summary"):
                assert (await anonymous.get(path)).status == 401, path
            assert (await a.post(f"/api/jobs/{job}/cancel")).status == 403
            other_site = {**a_csrf, "Origin": "http://evil.example"}
            assert (await a.post(f"/api/jobs/{job}/cancel", headers=other_site)).status == 403
            ended = await a.post(f"/api/jobs/{job}/cancel", headers=a_csrf)
            assert ended.status == 409 and "already ended" in (await ended.json())["error"]
            # paths out of the result folder
            for path in (f"/results/{job}/..%2F..%2F..%2Fsecret.txt", f"/results/{job}/.manifest.pb",
                         f"/results/{job}/..", "/results/..%2F..%2Fsecret.txt/x", f"/results/{job}/%2e%2e%2fjobs",
                         "/static/..%2Fapp.py", "/static/page.html", f"/results/{'0' * 32}/depth.png"):  # fmt: skip
                response = await a.get(path)
                assert response.status == 404 and "not for the page" not in await response.text(), path
        finally:
            for session in (a, b, anonymous):
                await session.close()

    asyncio.run(main())


def test_web_needs_a_token_file(tmp_path):
    from depth_server.cli import main

    assert main(["serve", "--data-dir", str(tmp_path / "d"), "--web", f"127.0.0.1:{free_port()}"]) == 2
    assert not (tmp_path / "d").exists()


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (make test installs it)")
def test_the_results_page_in_chromium(served, tmp_path):
    base, _, _ = served

    async def main():
        async with Chromium(tmp_path / "profile") as page:
            await page.goto(base + "/")
            await page.wait_for("!document.getElementById('login').hidden")
            await page.evaluate(f"document.getElementById('token').value = {TOKEN_A!r}; "
                                "document.getElementById('login-form').requestSubmit(); true")  # fmt: skip
            await page.wait_for("document.querySelector('button.show-result') !== null")
            assert await page.evaluate("document.getElementById('rig').textContent") == "rig rig-a"
            await page.wait_for("document.querySelectorAll('button.show-result').length === 2")
            shown = "document.getElementById('{0}').complete && document.getElementById('{0}').naturalWidth > 0"
            for scene, sided in (("stepped-1", True), ("synthetic-1", False)):
                await page.evaluate("[...document.querySelectorAll('#jobs tr')].find((tr) => tr.cells[1].textContent "
                                    f"=== '{scene}').querySelector('button.show-result').click(); true")  # fmt: skip
                await page.wait_for(f"document.getElementById('result-title').textContent.includes('{scene}')")
                await page.wait_for(shown.format("result-depth"))
                if sided:  # the side picture, where a focus-stepped frame told the sides apart
                    await page.wait_for(shown.format("result-side"))
                assert await page.evaluate("document.getElementById('result-side-figure').hidden") is not sided
            lines = await page.evaluate("document.getElementById('result-lines').textContent")
            assert "AbsRel" in lines and "cost volume of the all-in-focus frame and 1 blurred (f/8)" in lines, lines
            assert await page.layout_problems(PHONE) == []  # the jobs are cards, every button's label on one line
            await page.goto(await page.evaluate("document.getElementById('result-report').href"))
            assert "Metric depth from defocus" in await page.evaluate("document.body.innerText")

    asyncio.run(main())


def test_the_page_over_tls_with_a_secure_cookie_answers_while_the_grpc_loop_is_held(tmp_path):
    import ssl

    from tests.support.certs import make_certificates

    certs = make_certificates(tmp_path)
    write_secret(tmp_path / "tokens.txt", f"rig-a {TOKEN_A}\n")
    web_port = free_port()
    args = ("--token-file", str(tmp_path / "tokens.txt"), "--web", f"127.0.0.1:{web_port}",
            "--tls-cert", str(certs["server"]), "--tls-key", str(certs["server_key"]))  # fmt: skip
    trust = ssl.create_default_context(cafile=str(certs["ca"]))

    async def main(server) -> None:
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as session:
            with pytest.raises(aiohttp.ClientError):  # no plain HTTP beside it
                async with session.get(f"http://127.0.0.1:{web_port}/"):
                    pass
            base = f"https://127.0.0.1:{web_port}"
            async with session.post(f"{base}/api/login", json={"token": f"{TOKEN_A}\n"}, ssl=trust) as reply:
                assert reply.status == 200 and reply.cookies["defocus_session"]["secure"]
            server._loop.call_soon_threadsafe(time.sleep, 1.5)  # the gRPC loop held, as a flood once held it
            await asyncio.sleep(0.1)
            started = time.monotonic()
            async with session.get(f"{base}/api/jobs", ssl=trust) as reply:
                assert reply.status == 200 and (await reply.json())["rig"] == "rig-a"
            assert time.monotonic() - started < 0.5

    with InProcessServer(tmp_path / "data", *args) as server:
        asyncio.run(main(server))
