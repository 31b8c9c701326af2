"""Headless Chromium driven over the Chrome DevTools protocol (aiohttp's WebSocket client):
open a page, evaluate JavaScript in it, save a PNG screenshot. For `cuas view SESSION
--screenshot PATH` and the page's browser test; nothing here runs unless asked.

The browser is Debian's `chromium` (CHROMIUM), started with a throw-away profile, no
sandbox (it runs as the user that asked), no GPU, no network services of its own
(BROWSER_FLAGS), and its DevTools endpoint on a loopback port it picks itself.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import aiohttp

CHROMIUM = Path("/usr/bin/chromium")
BROWSER_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--mute-audio",
                 "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0")


class BrowserError(RuntimeError):
    """The browser could not be started, or a DevTools call failed (the reason named)."""


class HeadlessPage:
    """One headless Chromium with one page on `url` (use as an async context manager).

    Args:
        url: the page. width, height: the window, CSS pixels. binary: the browser.
    """

    def __init__(self, url: str, width: int = 1400, height: int = 1000,
                 binary: Path = CHROMIUM) -> None:
        self.url, self.width, self.height, self.binary = url, width, height, binary
        self._profile = Path(tempfile.mkdtemp(prefix="cuas-chromium-"))
        self._proc: subprocess.Popen[bytes] | None = None
        self._http: aiohttp.ClientSession | None = None
        self._ws: aiohttp.ClientWebSocketResponse | None = None
        self._id = 0

    async def __aenter__(self) -> HeadlessPage:
        if not self.binary.is_file():
            raise BrowserError(f"{self.binary}: no Chromium (apt-get install chromium)")
        self._proc = subprocess.Popen(
            [str(self.binary), *BROWSER_FLAGS, f"--user-data-dir={self._profile}",
             f"--window-size={self.width},{self.height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = self._profile / "DevToolsActivePort"
        t_end = time.monotonic() + 30.0
        while not port_file.is_file() or not port_file.read_text().strip():
            if self._proc.poll() is not None or time.monotonic() > t_end:
                await self.close()
                raise BrowserError(f"{self.binary} did not open its DevTools port")
            await asyncio.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        self._http = aiohttp.ClientSession()
        async with self._http.get(f"http://127.0.0.1:{port}/json/list") as r:
            pages = [t for t in await r.json() if t.get("type") == "page"]
        if not pages:
            await self.close()
            raise BrowserError("the browser has no page to drive")
        self._ws = await self._http.ws_connect(pages[0]["webSocketDebuggerUrl"],
                                               max_msg_size=64 << 20)
        await self.call("Page.enable")
        await self.call("Page.navigate", url=self.url)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def call(self, method: str, **params: Any) -> dict[str, Any]:
        """One DevTools command; its result."""
        if self._ws is None:
            raise BrowserError("the page is not open")
        self._id += 1
        mid = self._id
        await self._ws.send_str(json.dumps({"id": mid, "method": method, "params": params}))
        while True:
            msg = await self._ws.receive(timeout=30.0)
            if msg.type != aiohttp.WSMsgType.TEXT:
                raise BrowserError(f"{method}: the DevTools connection closed ({msg.type})")
            d = json.loads(msg.data)
            if d.get("id") == mid:
                if "error" in d:
                    raise BrowserError(f"{method}: {d['error']}")
                return dict(d.get("result", {}))

    async def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-able)."""
        r = await self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in r:
            raise BrowserError(f"{expression!r}: {r['exceptionDetails'].get('text')}")
        return r.get("result", {}).get("value")

    async def wait_for(self, expression: str, timeout_s: float, poll_s: float = 0.25) -> Any:
        """Poll `expression` until it is truthy; its value (BrowserError on timeout)."""
        t_end = time.monotonic() + timeout_s
        while True:
            with contextlib.suppress(BrowserError):  # the page may be loading
                v = await self.evaluate(expression)
                if v:
                    return v
            if time.monotonic() > t_end:
                raise BrowserError(f"waited {timeout_s} s for {expression!r}")
            await asyncio.sleep(poll_s)

    async def screenshot(self, path: Path) -> Path:
        """Save the page as PNG at `path`."""
        r = await self.call("Page.captureScreenshot", format="png")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(r["data"]))
        return path

    async def close(self) -> None:
        if self._ws is not None:
            await self._ws.close()
            self._ws = None
        if self._http is not None:
            await self._http.close()
            self._http = None
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5)
        shutil.rmtree(self._profile, ignore_errors=True)
