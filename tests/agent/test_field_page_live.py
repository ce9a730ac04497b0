"""The live ``capture-agent ui`` process under a hostile or flaky network: event streams that reconnect thousands of
times leave nothing behind (its RSS stays flat), and a flood of wrong logins compares at most ten tokens a second
at any concurrency, after which the right token still logs in."""

from __future__ import annotations

import asyncio
import contextlib
import os
import ssl
import subprocess
import sys
import time

import aiohttp
import psutil
import pytest

from defocus_common.web_session import FAILED_LOGIN_WINDOW_S, MAX_FAILED_LOGINS
from tests.agent.test_field_page import TOKEN, write_rig
from tests.agent.test_field_page_in_chromium import _wait_for_port
from tests.support.server_process import free_port

RECONNECTS = 3000
RSS_GROWTH_MB = 20


@contextlib.contextmanager
def started_ui(tmp_path, *args: str, host: str = "127.0.0.1"):
    """``capture-agent ui --simulate ARGS…`` on a free port of ``host``: its base URL (loopback) and process."""
    port = free_port()
    env = dict(os.environ, DEFOCUS_TOKEN=TOKEN, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "capture_agent.cli", "ui", "--rig", str(write_rig(tmp_path, free_port())),
         "--simulate", "--listen", f"{host}:{port}", *args],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _wait_for_port(port, proc)
        yield f"127.0.0.1:{port}", proc
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.fixture
def live_ui(tmp_path):
    with started_ui(tmp_path) as (address, proc):
        yield f"http://{address}", proc


async def _logged_in(base: str, token: str = TOKEN) -> aiohttp.ClientSession:
    session = aiohttp.ClientSession(base_url=base, cookie_jar=aiohttp.CookieJar(unsafe=True))  # an IP address
    async with session.post("/api/login", json={"token": token}) as response:
        assert response.status == 200, await response.text()
    return session


def test_event_streams_closed_by_their_readers_leave_nothing_behind(live_ui, capsys):
    base, proc = live_ui
    rss = psutil.Process(proc.pid)

    async def cycles(session: aiohttp.ClientSession, count: int) -> None:
        for _ in range(count):
            async with session.get("/api/events") as response:
                assert (await response.content.readline()) == b": connected\n"
            # leaving the block closes the connection, as a reloaded page or a phone off the Wi-Fi does

    async def main() -> tuple[float, float]:
        session = await _logged_in(base)
        try:
            await cycles(session, 300)  # the allocator's and the loop's own warm-up
            await asyncio.sleep(0.5)
            before = rss.memory_info().rss / 2**20
            await cycles(session, RECONNECTS)
            await asyncio.sleep(0.5)
            return before, rss.memory_info().rss / 2**20
        finally:
            await session.close()

    before, after = asyncio.run(main())
    with capsys.disabled():
        print(f"\ncapture-agent ui: RSS {before:.1f} → {after:.1f} MB over {RECONNECTS} event-stream reconnects")
    assert after - before <= RSS_GROWTH_MB


def test_wrong_logins_are_limited_per_listener_at_any_concurrency_and_the_right_token_still_works(live_ui, capsys):
    base, _ = live_ui

    async def flood(concurrency: int, seconds: float) -> tuple[int, int, float]:
        counts = {401: 0, 429: 0}
        deadline = time.monotonic() + seconds
        async with aiohttp.ClientSession(base_url=base) as session:

            async def guesser(n: int) -> None:
                while time.monotonic() < deadline:
                    async with session.post("/api/login", json={"token": f"guess-{n}-{time.monotonic()}"}) as r:
                        assert r.status in counts, r.status
                        counts[r.status] += 1
                        if r.status == 429:
                            assert int(r.headers["Retry-After"]) >= 1

            started = time.monotonic()
            await asyncio.gather(*[guesser(n) for n in range(concurrency)])
            return counts[401], counts[429], time.monotonic() - started

    async def main() -> None:
        for concurrency in (1, 16, 128):
            compared, refused, seconds = await flood(concurrency, 3.0)
            rate = compared / seconds
            with capsys.disabled():
                print(f"\nlogin flood at {concurrency:3d} concurrent: {rate:.1f} wrong tokens compared a second "
                      f"({compared} in {seconds:.1f} s; {refused} refused uncompared)")  # fmt: skip
            assert compared <= MAX_FAILED_LOGINS * (seconds / FAILED_LOGIN_WINDOW_S + 1)
            assert rate <= MAX_FAILED_LOGINS
        async with aiohttp.ClientSession(base_url=base) as session:
            deadline = time.monotonic() + 60
            while True:  # the lockout ends; the right token, pasted with its line end, logs in
                async with session.post("/api/login", json={"token": f"  {TOKEN}\n"}) as r:
                    if r.status == 200:
                        break
                    assert r.status == 429 and time.monotonic() < deadline
                    await asyncio.sleep(int(r.headers["Retry-After"]))

    asyncio.run(main())


def test_the_page_over_tls_has_a_secure_cookie_and_plain_http_beyond_loopback_is_warned_of(tmp_path):
    from tests.support.certs import make_certificates

    certs = make_certificates(tmp_path)
    trust = ssl.create_default_context(cafile=str(certs["ca"]))

    async def log_in(address: str) -> None:
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as session:
            async with session.post(f"https://{address}/api/login", json={"token": TOKEN}, ssl=trust) as reply:
                assert reply.status == 200 and reply.cookies["defocus_session"]["secure"]

    with started_ui(tmp_path, "--tls-cert", str(certs["server"]), "--tls-key", str(certs["server_key"])) as (
        address, proc,
    ):  # fmt: skip
        asyncio.run(log_in(address))
        said = proc.stdout.readline()
        assert f"field page on https://{address}/" in said, said
    assert "plain HTTP" not in proc.stderr.read()
    with started_ui(tmp_path, host="0.0.0.0") as (_, proc):
        pass
    warning = proc.stderr.read()
    assert "warning: the page on 0.0.0.0:" in warning and "speaks plain HTTP beyond this machine" in warning
    assert "give --tls-cert and --tls-key" in warning
