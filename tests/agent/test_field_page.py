"""``capture-agent ui``'s application attacked and used through its HTTP API (aiohttp's test server, the simulated
rig): nothing without the rig's token, no state change without the CSRF token or from another site, no file
outside the spool's scenes, a capture from the API to its thumbnails, a server away said as such."""

from __future__ import annotations

import asyncio
import io
import time

import aiohttp
import pytest
from aiohttp.test_utils import TestClient, TestServer
from PIL import Image

from capture_agent.rig import read_rig
from capture_agent.web.app import make_app
from capture_agent.web.console import FieldConsole
from defocus_common.web_session import CSRF_HEADER, DEFAULT_POLICY, SESSION_COOKIE, SessionPolicy
from tests.support.server_process import free_port

TOKEN = "field-page-token-0123456789"


def write_rig(tmp_path, server_port: int, *, focus_m: float = 0.8, pitch_um: float = 16, f_numbers: str = "22, 8",
              resolution: str = "160, 120"):  # fmt: skip
    rig = tmp_path / "rig.toml"
    rig.write_text(f"""
[lens]
focal_length_mm = 50
focus_distance_m = {focus_m}
[sensor]
pixel_pitch_um = {pitch_um}
[bracket]
f_numbers = [{f_numbers}]
iso = 100
base_exposure_s = 0.25
working_resolution = [{resolution}]
[realsense]
enabled = true
frames = 5
[spool]
dir = "spool"
[server]
target = "127.0.0.1:{server_port}"
""")
    return rig


def run(tmp_path, body, *, policy: SessionPolicy = DEFAULT_POLICY):
    """``body(client)`` against the page's application on a simulated rig whose server is away."""
    console = FieldConsole(read_rig(write_rig(tmp_path, free_port())), simulate=True)

    async def main():
        server = TestServer(make_app(console, TOKEN, policy=policy), host="127.0.0.1")
        async with TestClient(server) as client:
            return await body(client)

    return asyncio.run(main())


async def login(client) -> dict[str, str]:
    response = await client.post("/api/login", json={"token": TOKEN})
    assert response.status == 200 and SESSION_COOKIE in response.cookies
    return {CSRF_HEADER: (await response.json())["csrf"]}


async def wait_for_end(client, what: str) -> dict:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        state = await (await client.get("/api/state")).json()
        if not state["activity"]["running"] and state["activity"]["last"].get("what") == what:
            return state
        await asyncio.sleep(0.2)
    raise AssertionError(f"the {what} did not end")


def test_nothing_but_the_page_without_the_token_and_no_change_without_csrf(tmp_path):
    async def body(client):
        page = await client.get("/")
        assert page.status == 200 and "script-src 'self'" in page.headers["Content-Security-Policy"]
        assert "frame-ancestors 'none'" in page.headers["Content-Security-Policy"]
        for method, path in (("GET", "/api/state"), ("GET", "/api/jobs"), ("GET", "/api/events"),
                             ("POST", "/api/capture"), ("POST", "/api/upload"), ("GET", "/thumb/a/aif")):  # fmt: skip
            response = await client.request(method, path, json={"scene": "x"})
            assert response.status == 401, (method, path)
        wrong = await client.post("/api/login", json={"token": TOKEN[:-1] + "x"})
        assert wrong.status == 401 and SESSION_COOKIE not in wrong.cookies
        form = await client.post("/api/login", data={"token": TOKEN})  # a cross-site form cannot send JSON
        assert form.status == 415
        headers = await login(client)
        assert (await client.get("/api/state")).status == 200
        no_csrf = await client.post("/api/capture", json={"scene": "desk"})
        bad_csrf = await client.post("/api/capture", json={"scene": "desk"}, headers={CSRF_HEADER: "forged"})
        other_site = await client.post(
            "/api/capture", json={"scene": "desk"}, headers={**headers, "Origin": "http://evil.example"}
        )
        assert (no_csrf.status, bad_csrf.status, other_site.status) == (403, 403, 403)
        assert "another site" in (await other_site.json())["error"]
        rebound = await client.get("/", headers={"Host": "evil.example:8470"})  # DNS rebinding
        assert rebound.status == 421
        state = await (await client.get("/api/state")).json()
        assert state["spool"]["pending"] == [] and not state["activity"]["running"]  # nothing was captured
        await client.post("/api/logout", headers=headers)
        assert (await client.get("/api/state")).status == 401

    run(tmp_path, body)


def test_no_file_outside_the_spools_scenes_is_reachable(tmp_path):
    (tmp_path / "secret.txt").write_text("not for the page")

    async def body(client):
        await login(client)
        for path in ("/thumb/..%2F..%2Fsecret.txt/aif", "/thumb/../secret.txt", "/static/..%2Fapp.py",
                     "/static/%2e%2e/console.py", "/static/page.html", "/thumb/%2e%2e/aif", "/thumb/pending/aif",
                     "/thumb/.partial/aif", "/..%2f..%2fsecret.txt", "/static/../../secret.txt"):  # fmt: skip
            response = await client.get(path)
            assert response.status == 404, path
            assert "not for the page" not in await response.text()

    run(tmp_path, body)


def test_a_capture_from_the_api_to_its_thumbnails_and_an_upload_to_a_server_that_is_away(tmp_path):
    async def body(client):
        headers = await login(client)
        started = await client.post("/api/capture", json={"scene": "desk <b>"}, headers=headers)
        assert started.status == 202
        again = await client.post("/api/capture", json={"scene": "desk"}, headers=headers)
        assert again.status == 409 and "running" in (await again.json())["error"]
        state = await wait_for_end(client, "capture")
        last = state["activity"]["last"]
        assert last["ok"] and last["frames"] == ["aif", "blurred-f8", "depth"], last
        assert state["spool"]["pending"] == [last["scene_id"]] and last["scene_id"].startswith("desk-b-")
        for kind in last["frames"]:
            response = await client.get(f"/thumb/{last['scene_id']}/{kind}")
            assert response.status == 200 and response.content_type == "image/png"
            image = Image.open(io.BytesIO(await response.read()))
            assert image.size == (160, 120) and len(set(image.get_flattened_data())) > 50  # a picture, not a blank
        for kind in ("blurred-f4", "depth2", "aif/../x"):
            assert (await client.get(f"/thumb/{last['scene_id']}/{kind}")).status == 404
        assert (await client.post("/api/upload", headers=headers)).status == 202
        state = await wait_for_end(client, "upload")
        assert (
            not state["activity"]["last"]["ok"]
            and "cannot reach the depth server" in state["activity"]["last"]["error"]
        )
        assert state["server"]["reachable"] is False and state["spool"]["pending"] == [last["scene_id"]]
        jobs = await (await client.get("/api/jobs")).json()
        assert jobs["reachable"] is False and jobs["jobs"] == []

    run(tmp_path, body)


@pytest.mark.parametrize("body", [{"scene": ""}, {"scene": 7}, {"scene": "x" * 65}, {}])
def test_a_bad_scene_name_is_refused_in_words(tmp_path, body):
    async def call(client):
        headers = await login(client)
        response = await client.post("/api/capture", json=body, headers=headers)
        assert response.status == 400 and "scene:" in (await response.json())["error"]

    run(tmp_path, call)


def test_camera_details_from_the_virtual_body_and_the_simulated_one(tmp_path):
    """libgphoto2's virtual camera (VCAMERADIR, conftest) reports a battery level, a serial number and a firmware."""
    rig = read_rig(write_rig(tmp_path, free_port()))
    details = FieldConsole(rig).camera()
    assert details["ok"], details
    assert details["details"]["camera"].endswith("on usb:001,001")
    assert {"battery", "serial", "firmware"} <= set(details["details"]), details
    assert FieldConsole(rig, simulate=True).camera()["details"]["camera"].startswith("simulated DSLR")

    async def body(client):
        await login(client)
        reply = await (await client.get("/api/camera")).json()
        assert reply["ok"] and reply["details"]["camera"].startswith("simulated DSLR")

    run(tmp_path, body)


def test_the_focus_step_is_set_on_the_page_and_its_frame_shown(tmp_path):
    async def body(client):
        headers = await login(client)
        state = await (await client.get("/api/state")).json()
        assert state["bracket"]["focus_step"] == "off"  # rig.toml's, which the page starts from
        for bad in ("up 2", "near 9", 2, ["near", 2]):
            refused = await client.post("/api/capture", json={"scene": "hall", "focus_step": bad}, headers=headers)
            assert refused.status == 400 and "focus_step must be 'near N', 'far N'" in (await refused.json())["error"]
        state = await (await client.get("/api/state")).json()
        assert not state["activity"]["running"]  # a refused setting reserves nothing
        started = await client.post("/api/capture", json={"scene": "hall", "focus_step": "near 2"}, headers=headers)
        assert started.status == 202
        last = (await wait_for_end(client, "capture"))["activity"]["last"]
        assert last["ok"] and last["frames"] == ["aif", "blurred-f8", "focus-step-f8", "depth"], last
        assert any("the focus was driven near 2 for the last frame and left there" in w for w in last["warnings"])
        a, b = [
            await (await client.get(f"/thumb/{last['scene_id']}/{k}")).read() for k in ("blurred-f8", "focus-step-f8")
        ]
        assert a != b  # the stepped frame's own pixels, not the blurred frame's again
        assert (await client.get(f"/thumb/{last['scene_id']}/focus-step-f22")).status == 404

    run(tmp_path, body)


def test_a_malformed_token_is_a_plain_refusal_after_the_delay_and_one_log_line(tmp_path, caplog):
    async def body(client):
        for given in ("\ud800" + TOKEN, "\udfff", 7, None, ""):
            started = time.monotonic()
            response = await client.post("/api/login", json={"token": given})
            assert response.status == 401 and time.monotonic() - started >= 0.45, given
            assert (await response.json())["error"] == "that is not a rig's token here"
            assert response.headers["X-Content-Type-Options"] == "nosniff"
            assert "default-src 'none'" in response.headers["Content-Security-Policy"]
        assert (await client.post("/api/login", json={"token": TOKEN})).status == 200  # the right one still works

    with caplog.at_level("WARNING", logger="defocus_common.web_session"):
        run(tmp_path, body)
    lines = [r for r in caplog.records if r.name == "defocus_common.web_session"]
    assert len(lines) == 1 and "malformed token" in lines[0].getMessage()
    assert not [r for r in caplog.records if r.exc_info]  # no traceback anywhere


def test_a_session_ends_when_idle_or_old_and_its_cookie_says_how_long_it_lives(tmp_path):
    async def body(client):
        response = await client.post("/api/login", json={"token": f" {TOKEN}\r\n"})  # pasted with its line end
        assert response.status == 200 and response.cookies[SESSION_COOKIE]["max-age"] == "2"
        assert not response.cookies[SESSION_COOKIE]["secure"]  # plain HTTP here
        assert (await client.get("/api/session")).status == 200
        await asyncio.sleep(0.7)  # idle beyond 0.5 s
        expired = await client.get("/api/session")
        assert expired.status == 401 and "expired" in (await expired.json())["error"]
        await login(client)
        started = time.monotonic()
        while time.monotonic() - started < 1.9:  # used all along, but older than its 2 s lifetime at the end
            assert (await client.get("/api/session")).status == 200
            await asyncio.sleep(0.3)
        await asyncio.sleep(0.3)
        assert (await client.get("/api/session")).status == 401

    run(tmp_path, body, policy=SessionPolicy(idle_s=0.5, lifetime_s=2.0))


def test_a_flooding_session_waits_its_turn_and_another_session_does_not(tmp_path):
    async def body(client):
        await login(client)
        # a second browser on the same listener, with its own cookie
        other = aiohttp.ClientSession(str(client.make_url("/")), cookie_jar=aiohttp.CookieJar(unsafe=True))
        assert (await other.post("/api/login", json={"token": TOKEN})).status == 200
        started = time.monotonic()
        flood = asyncio.gather(*[client.get("/api/session") for _ in range(60)])
        await asyncio.sleep(0.3)
        alone = time.monotonic()
        assert (await other.get("/api/session")).status == 200 and time.monotonic() - alone < 0.5
        assert all(r.status == 200 for r in await flood)
        assert time.monotonic() - started >= (60 - 20) / 20 * 0.95  # 20 a second beyond a burst of 20
        await other.close()

    run(tmp_path, body, policy=SessionPolicy(per_s=20.0, concurrent=2))
