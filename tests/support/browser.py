"""Debian's chromium, headless, driven over the Chrome DevTools protocol with aiohttp's WebSocket client: load a
page, run JavaScript in it, click, wait for what it shows, take screenshots at a phone's and a desktop's size."""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import aiohttp

from tests.support.server_process import free_port

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PHONE = {"width": 390, "height": 844, "deviceScaleFactor": 2, "mobile": True}
DESKTOP = {"width": 1280, "height": 900, "deviceScaleFactor": 1, "mobile": False}


class BrowserError(AssertionError):
    """The page did not do what the test waited for (the message says what, and what the page showed)."""


class Chromium:
    """One headless chromium with one page; ``async with Chromium(profile) as page: await page.goto(url)``."""

    def __init__(self, profile: Path) -> None:
        self.profile = profile
        self._ids = itertools.count(1)

    async def __aenter__(self) -> Chromium:
        port = free_port()
        self.process = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--remote-debugging-port={port}",
             f"--user-data-dir={self.profile}", "--no-first-run", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self.http = aiohttp.ClientSession()
        deadline = time.monotonic() + 60
        while True:
            try:
                async with self.http.get(f"http://127.0.0.1:{port}/json/list") as reply:
                    pages = [t for t in await reply.json() if t["type"] == "page"]
                if pages:
                    break
            except aiohttp.ClientError:
                pass
            if time.monotonic() > deadline:
                raise BrowserError("chromium did not open its DevTools port")
            await asyncio.sleep(0.2)
        self.ws = await self.http.ws_connect(pages[0]["webSocketDebuggerUrl"], max_msg_size=64 << 20)
        await self.send("Page.enable")
        await self.send("Runtime.enable")
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.ws.close()
        await self.http.close()
        self.process.terminate()
        self.process.wait(timeout=30)

    async def send(self, method: str, **params: Any) -> dict[str, Any]:
        """One DevTools command; its result (events in between are passed over)."""
        number = next(self._ids)
        await self.ws.send_str(json.dumps({"id": number, "method": method, "params": params}))
        async for message in self.ws:
            doc = json.loads(message.data)
            if doc.get("id") == number:
                if "error" in doc:
                    raise BrowserError(f"{method}: {doc['error']}")
                return doc["result"]
        raise BrowserError(f"{method}: the DevTools connection closed")

    async def goto(self, url: str) -> None:
        await self.send("Page.navigate", url=url)
        await self.wait_for("document.readyState === 'complete'")

    async def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited)."""
        result = await self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise BrowserError(f"{expression}: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    async def wait_for(self, expression: str, timeout_s: float = 60.0) -> Any:
        """Until ``expression`` is truthy in the page; its value."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = await self.evaluate(expression)
            if value:
                return value
            await asyncio.sleep(0.2)
        shown = await self.evaluate("document.body ? document.body.innerText : ''")
        raise BrowserError(f"waited {timeout_s:g} s for {expression}; the page shows: {shown[:2000]}")

    async def layout_problems(self, window: dict[str, Any]) -> list[str]:
        """What breaks the page's layout at ``window``'s size: a page wider than the screen (it scrolls sideways),
        a button whose label wraps onto a second line. Empty when none."""
        await self.send("Emulation.setDeviceMetricsOverride", **window)
        await asyncio.sleep(0.5)
        problems = await self.evaluate("""(() => {
          const out = [], width = document.documentElement.clientWidth;
          if (document.documentElement.scrollWidth > width) {
            const wide = [...document.body.querySelectorAll("*")].filter((e) => e.scrollWidth > e.clientWidth + 1
              && ![...e.children].some((c) => c.scrollWidth > c.clientWidth + 1));
            const named = wide.slice(0, 5).map((e) => e.tagName.toLowerCase() + (e.id ? "#" + e.id : "")).join(", ");
            out.push(`the page is ${document.documentElement.scrollWidth} px wide on a ${width} px screen (${named})`);
          }
          for (const b of document.querySelectorAll("button")) {
            if (!b.offsetParent || !b.textContent) continue;
            const range = document.createRange(); range.selectNodeContents(b);
            const lines = new Set([...range.getClientRects()].map((r) => Math.round(r.top)));
            if (lines.size > 1) out.push(`button "${b.textContent}" wraps over ${lines.size} lines`);
            if (b.getBoundingClientRect().right > width + 1) out.push(`button "${b.textContent}" runs off the screen`);
          }
          return out;
        })()""")
        await self.send("Emulation.clearDeviceMetricsOverride")
        return problems

    async def screenshot(self, path: Path, window: dict[str, Any]) -> None:
        """A PNG of the whole page at ``window``'s size (:data:`PHONE`, :data:`DESKTOP`)."""
        await self.send("Emulation.setDeviceMetricsOverride", **window)
        await asyncio.sleep(0.5)  # the layout settles
        shot = await self.send("Page.captureScreenshot", format="png", captureBeyondViewport=True)
        path.write_bytes(base64.b64decode(shot["data"]))
        await self.send("Emulation.clearDeviceMetricsOverride")
