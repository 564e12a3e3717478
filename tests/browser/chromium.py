"""Headless Chromium driven over the DevTools protocol (CDP), for tests of the browser pages.

Debian's ``chromium`` (``/usr/bin/chromium``) is started in a process group of its own with a
temporary profile and ``--remote-debugging-port=0``; it writes the port it chose into the
profile's ``DevToolsActivePort``, and the test talks to its first page over that port's
WebSocket with aiohttp's client. WebGL renders in software (SwiftShader), so no GPU is needed.
On exit the page's WebSocket is closed and the whole process group is killed.

    async with Chromium(tmp_path / "profile") as page:
        await page.navigate("http://127.0.0.1:8083/")
        users = await page.evaluate("document.body.dataset.users")
        png = await page.screenshot()
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import os
import shutil
import signal
from pathlib import Path
from typing import Any

import aiohttp

from tests.integration.meshutil import async_wait_until

__all__ = ["CHROMIUM", "CdpError", "Chromium", "find_chromium"]

#: Where Debian's package puts it (``apt-get install chromium``).
CHROMIUM = "/usr/bin/chromium"
#: A guard against a hang while Chromium starts (one-off; seconds on a loaded machine).
START_TIMEOUT_S = 60.0
#: A guard against a hang of one DevTools command (a screenshot takes well under a second).
COMMAND_TIMEOUT_S = 60.0


def find_chromium() -> str | None:
    """The Chromium executable: $FUSIONKIT_CHROMIUM, /usr/bin/chromium or `chromium` on PATH."""
    for candidate in (os.environ.get("FUSIONKIT_CHROMIUM"), CHROMIUM, shutil.which("chromium")):
        if candidate and os.access(candidate, os.X_OK):
            return candidate
    return None


class CdpError(RuntimeError):
    """A DevTools command failed (its error message), or the page threw."""


class Chromium:
    """One headless Chromium and its first page (an async context manager; see the module doc).

    profile: an empty directory for the browser's profile (a test's ``tmp_path``); its
    ``chromium.log`` keeps the browser's stderr. width, height: the viewport, CSS px (device
    scale 1, so a screenshot's pixels are CSS px).
    """

    def __init__(self, profile: Path, width: int = 1280, height: int = 800) -> None:
        self.profile, self.width, self.height = profile, width, height
        self.log_path = profile / "chromium.log"
        #: JavaScript errors and console errors of the page, in order: (kind, text).
        self.errors: list[tuple[str, str]] = []
        self._proc: asyncio.subprocess.Process | None = None
        self._http: aiohttp.ClientSession | None = None
        self._ws: aiohttp.ClientWebSocketResponse | None = None
        self._reader: asyncio.Task[None] | None = None
        self._pending: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._next_id = 0

    async def __aenter__(self) -> Chromium:
        exe = find_chromium()
        if exe is None:
            raise FileNotFoundError("chromium is not installed (apt-get install chromium)")
        self.profile.mkdir(parents=True, exist_ok=True)
        # a profile used before still names its old port: wait for this browser's
        (self.profile / "DevToolsActivePort").unlink(missing_ok=True)
        with self.log_path.open("wb") as log:
            self._proc = await asyncio.create_subprocess_exec(
                exe,
                "--headless",
                "--no-sandbox",  # as root (CI containers) the sandbox cannot start
                f"--user-data-dir={self.profile}",
                "--remote-debugging-port=0",
                "--remote-debugging-address=127.0.0.1",
                "--use-angle=swiftshader",  # WebGL in software: no GPU on CI machines
                "--enable-unsafe-swiftshader",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-background-networking",
                "--disable-extensions",
                "--hide-scrollbars",
                f"--window-size={self.width},{self.height}",
                "about:blank",
                stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.DEVNULL,
                stderr=log,
                start_new_session=True,  # a process group of its own, killed as one
            )
        try:
            await self._connect()
            await self.send("Page.enable")
            await self.send("Runtime.enable")
            await self.send(
                "Emulation.setDeviceMetricsOverride",
                width=self.width,
                height=self.height,
                deviceScaleFactor=1,
                mobile=False,
            )
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.close()

    async def _connect(self) -> None:
        port_file = self.profile / "DevToolsActivePort"

        def ready() -> bool:
            if self._proc is not None and self._proc.returncode is not None:
                raise RuntimeError(
                    f"chromium exited with {self._proc.returncode} before it listened: "
                    f"{self.log_tail()}"
                )
            return port_file.is_file() and len(port_file.read_text().splitlines()) >= 2

        await async_wait_until(ready, START_TIMEOUT_S, 0.05, what="chromium's DevToolsActivePort")
        port = int(port_file.read_text().splitlines()[0])
        self._http = aiohttp.ClientSession()
        async with self._http.get(f"http://127.0.0.1:{port}/json/list") as r:
            targets = await r.json()
        page = next(t for t in targets if t.get("type") == "page")
        self._ws = await self._http.ws_connect(page["webSocketDebuggerUrl"], max_msg_size=0)
        self._reader = asyncio.ensure_future(self._read())

    async def _read(self) -> None:
        assert self._ws is not None
        async for msg in self._ws:
            if msg.type != aiohttp.WSMsgType.TEXT:
                continue
            data = msg.json()
            fut = self._pending.pop(data.get("id", -1), None)
            if fut is not None and not fut.done():
                fut.set_result(data)
            elif data.get("method") == "Runtime.exceptionThrown":
                d = data["params"]["exceptionDetails"]
                text = d.get("exception", {}).get("description") or d.get("text", "")
                self.errors.append(("exception", text))
            elif data.get("method") == "Runtime.consoleAPICalled":
                p = data["params"]
                if p.get("type") == "error":
                    args = " ".join(
                        str(a.get("value", a.get("description", ""))) for a in p["args"]
                    )
                    self.errors.append(("console.error", args))
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(CdpError("the DevTools connection closed"))

    async def send(self, method: str, **params: Any) -> dict[str, Any]:
        """Run one DevTools command; its result. Raises CdpError with the command's error."""
        assert self._ws is not None, "not started"
        self._next_id += 1
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending[self._next_id] = fut
        await self._ws.send_json({"id": self._next_id, "method": method, "params": params})
        reply = await asyncio.wait_for(fut, COMMAND_TIMEOUT_S)
        if "error" in reply:
            raise CdpError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    async def navigate(self, url: str) -> None:
        result = await self.send("Page.navigate", url=url)
        if result.get("errorText"):
            raise CdpError(f"navigate to {url}: {result['errorText']}")

    async def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (awaited if it is a promise)."""
        result = await self.send(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in result:
            d = result["exceptionDetails"]
            raise CdpError(f"{expression[:60]}: {d.get('exception', {}).get('description', d)}")
        return result["result"].get("value")

    async def screenshot(self) -> bytes:
        """The viewport as PNG bytes (width x height px)."""
        result = await self.send("Page.captureScreenshot", format="png")
        return base64.b64decode(result["data"])

    def log_tail(self, n: int = 2000) -> str:
        with contextlib.suppress(OSError):
            return self.log_path.read_text(errors="replace")[-n:]
        return ""

    async def close(self) -> None:
        """Close the connection and kill Chromium's whole process group (idempotent)."""
        if self._ws is not None:
            await self._ws.close()
        if self._reader is not None:
            with contextlib.suppress(Exception):
                await self._reader
        if self._http is not None:
            await self._http.close()
        self._ws = self._reader = self._http = None
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            await asyncio.wait_for(proc.wait(), 10.0)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            await proc.wait()
        # Helpers (renderer, GPU process) may outlive the browser: the group goes at once,
        # and the test waits until none is left (a zombie of another parent would not count).
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        await async_wait_until(
            lambda: not _group_alive(proc.pid), 10.0, 0.05, what="chromium's processes to end"
        )


def _group_alive(pgid: int) -> bool:
    """Whether a process of group ``pgid`` (other than a zombie) is left."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        if int(fields[2]) == pgid and fields[0] != "Z":  # state, ppid, pgrp
            return True
    return False
