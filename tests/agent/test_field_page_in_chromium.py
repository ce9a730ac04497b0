"""``capture-agent ui --simulate`` as a user meets it, in Debian's chromium (headless, driven over the DevTools
protocol): log in with the rig's token, a hostile name shown as text, Capture to thumbnails with the agent's
memory measured at its busiest, Upload to a depth server that is away (said so), the server started, Upload again
and it goes through; screenshots at a phone's and a desktop's size (into $DEFOCUS_SCREENSHOTS when it is set)."""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from capture_agent.local_server import LocalServer
from tests.agent.test_field_page import TOKEN, write_rig
from tests.support.browser import CHROMIUM, DESKTOP, PHONE, Chromium
from tests.support.server_process import free_port

HOSTILE = '<img src=x onerror="window.pwned=1">'
RSS_BUDGET_MB = 500


def _wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"capture-agent ui exited with {proc.returncode}: {proc.stderr.read()}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError("capture-agent ui did not listen")


class PeakRss:
    """The largest resident set of a process (and its children) while running, sampled every 50 ms, in MB."""

    def __init__(self, pid: int) -> None:
        self.process, self.peak, self._stop = psutil.Process(pid), 0.0, threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.wait(0.05):
            try:
                rss = sum(p.memory_info().rss for p in [self.process, *self.process.children(recursive=True)])
            except psutil.Error:
                continue
            self.peak = max(self.peak, rss / 2**20)

    def __enter__(self) -> PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (make test installs it)")
def test_the_field_page_from_login_to_thumbnails_and_an_upload_through_a_server_that_comes_back(tmp_path, capsys):
    server_port = free_port()
    # The TUM frame straddling the focus, at a size the self-calibration works on (the CoC is ≤ 5.6 px)
    rig = write_rig(tmp_path, server_port, focus_m=2.4, pitch_um=32, f_numbers="22, 8, 4", resolution="320, 240")
    (tmp_path / "spool" / "pending" / HOSTILE).mkdir(parents=True)
    ui_port = free_port()
    env = dict(os.environ, DEFOCUS_TOKEN=TOKEN, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "capture_agent.cli", "ui", "--rig", str(rig), "--simulate",
         "--listen", f"127.0.0.1:{ui_port}"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    shots = Path(os.environ.get("DEFOCUS_SCREENSHOTS", tmp_path))
    try:
        _wait_for_port(ui_port, proc)
        peak = asyncio.run(_drive(f"http://127.0.0.1:{ui_port}/", tmp_path, server_port, proc.pid, shots))
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    with capsys.disabled():
        print(f"\ncapture-agent ui: peak RSS {peak:.0f} MB while capturing (budget {RSS_BUDGET_MB} MB)")
    assert peak < RSS_BUDGET_MB
    assert (shots / "field-page-phone.png").stat().st_size > 10_000
    assert (shots / "field-page-desktop.png").stat().st_size > 10_000


async def _drive(url: str, tmp_path: Path, server_port: int, pid: int, shots: Path) -> float:
    async with Chromium(tmp_path / "profile") as page:
        await page.goto(url)
        await page.wait_for("!document.getElementById('login').hidden")
        await page.evaluate(f"document.getElementById('token').value = {TOKEN!r}; "
                            "document.getElementById('login-form').requestSubmit(); true")  # fmt: skip
        await page.wait_for("!document.getElementById('console').hidden && "
                            "document.getElementById('devices').textContent.includes('simulated DSLR')")  # fmt: skip
        # A hostile folder name in the spool is shown as the text it is.
        await page.wait_for(f"document.getElementById('pending').textContent === {HOSTILE!r}")
        assert await page.evaluate("document.querySelectorAll('#pending img').length") == 0
        assert await page.evaluate("window.pwned === undefined")
        shutil.rmtree(tmp_path / "spool" / "pending" / HOSTILE)
        await page.evaluate("document.getElementById('camera-details').click(); true")
        await page.wait_for("document.getElementById('camera').textContent.includes('simulated DSLR')")

        # The focus step starts as rig.toml's (off) and is chosen on the page.
        assert await page.evaluate("document.getElementById('focus-step').value") == "off"
        await page.evaluate("const step = document.getElementById('focus-step'); step.value = 'near 2'; "
                            "step.dispatchEvent(new Event('change')); true")  # fmt: skip
        await asyncio.sleep(5.5)  # one periodic refresh of the state: the choice stays
        assert await page.evaluate("document.getElementById('focus-step').value") == "near 2"
        with PeakRss(pid) as rss:
            await page.evaluate("document.getElementById('scene').value = 'desk'; "
                                "document.getElementById('capture').click(); true")  # fmt: skip
            await page.wait_for(
                "[...document.querySelectorAll('img.thumb')].length === 5 && "
                "[...document.querySelectorAll('img.thumb')].every(i => i.complete && i.naturalWidth > 0)",
                timeout_s=120,
            )
        outcome = await page.evaluate("document.getElementById('outcome').textContent")
        assert outcome.startswith("captured desk-") and "the focus was driven near 2" in outcome, outcome
        captions = await page.evaluate("[...document.querySelectorAll('#thumbs figcaption')].map(c => c.textContent)")
        assert captions == ["aif", "blurred-f8", "blurred-f4", "f4 after the focus step", "RealSense depth"], captions

        await page.evaluate("document.getElementById('upload').click(); true")
        await page.wait_for("document.getElementById('server').className === 'away' && "
                            "document.getElementById('server').textContent.includes('cannot reach')")  # fmt: skip
        await page.wait_for("document.getElementById('outcome').textContent.startsWith('upload failed')")
        with LocalServer(tmp_path / "server", port=server_port):
            await page.evaluate("document.getElementById('upload').click(); true")
            await page.wait_for("document.getElementById('outcome').textContent.startsWith('uploaded 1 scene(s)')",
                                timeout_s=120)  # fmt: skip
            assert await page.evaluate("document.getElementById('server').className") == "ok"
            await page.evaluate("document.getElementById('refresh-jobs').click(); true")
            await page.wait_for("document.getElementById('jobs-status').textContent === '0 job(s)'")
            await page.evaluate("document.getElementById('solve').click(); true")
            await page.wait_for("document.querySelector('button.show-result') !== null", timeout_s=180)
            await page.evaluate("document.querySelector('button.show-result').click(); true")
            await page.wait_for("!document.getElementById('result').hidden && "
                                "document.getElementById('result-depth').complete && "
                                "document.getElementById('result-depth').naturalWidth > 0", timeout_s=60)  # fmt: skip
            lines = await page.evaluate("document.getElementById('result-lines').textContent")
            assert "AbsRel" in lines and "flat plane" in lines, lines  # scored, beside the baselines
            assert "focus step near: fitted" in lines, lines
            await page.wait_for("!document.getElementById('result-side-figure').hidden && "
                                "document.getElementById('result-side').naturalWidth > 0")  # fmt: skip
            assert await page.layout_problems(PHONE) == []  # the jobs are cards, every button's label on one line
            await page.screenshot(shots / "field-page-phone.png", PHONE)
            await page.screenshot(shots / "field-page-desktop.png", DESKTOP)
            report = await page.evaluate("document.getElementById('result-report').href")
            await page.goto(report)
            assert "Metric depth from defocus" in await page.evaluate("document.body.innerText")
            await page.goto(url)  # a reload shows the last capture again
            await page.wait_for("!document.getElementById('console').hidden && "
                                "document.querySelectorAll('img.thumb').length === 5")  # fmt: skip
    return rss.peak
