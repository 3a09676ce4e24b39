"""Headless chromium driven over the DevTools protocol, for the live-view test (issue 15).

``Chromium`` starts Debian's ``chromium`` headless with a software GPU (SwiftShader, so WebGL
works without a display) and every host name but 127.0.0.1 unresolvable (a page that needs
the internet fails), and talks to its page over the DevTools WebSocket (``websockets``).
It records every request the page makes and the bytes each response delivered.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from typing import Any

# Chromium prints its DevTools address within a second or two; on a loaded 2-core machine
# give it far longer before calling it broken.
START_TIMEOUT_S = 60.0


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        if (path := shutil.which(name)) is not None:
            return path
    return None


@dataclass
class Request:
    url: str
    bytes: int = 0
    failed: str | None = None


@dataclass
class PageLog:
    """What the page asked for, keyed by DevTools request id (written by the reader loop)."""

    requests: dict[str, Request] = field(default_factory=dict)

    def urls(self) -> list[str]:
        return [r.url for r in self.requests.values()]

    def received(self, url_part: str) -> int:
        """Bytes received so far by the requests whose URL contains ``url_part``."""
        return sum(r.bytes for r in self.requests.values() if url_part in r.url)


class Chromium:
    """One headless chromium with one page; use as a context manager (the browser is killed
    on exit). Every call blocks for at most its ``timeout_s``."""

    def __init__(self, binary: str, width: int = 1280, height: int = 800) -> None:
        self._profile = tempfile.TemporaryDirectory(prefix="view-chromium-")
        self.proc = subprocess.Popen(
            [binary, "--headless=new", "--no-sandbox", "--no-first-run",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             f"--window-size={width},{height}", f"--user-data-dir={self._profile.name}",
             "--remote-debugging-port=0",
             # Offline: only loopback resolves, so anything the page fetched from the internet
             # fails (and shows in the log as failed).
             "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
             "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.log = PageLog()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="cdp", daemon=True)
        self._ws: Any = None
        self._reader_task: Any = None
        self._next_id = 0
        self._waiting: dict[int, asyncio.Future[Any]] = {}
        self.stderr_lines: list[str] = []
        port = self._devtools_port()
        self._thread.start()
        self._run(self._connect(port), START_TIMEOUT_S)
        self.call("Network.enable")
        self.call("Page.enable")

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _devtools_port(self) -> int:
        deadline = time.monotonic() + START_TIMEOUT_S
        assert self.proc.stderr is not None
        while time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line:
                break
            self.stderr_lines.append(line)
            if m := re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line):
                # Keep draining stderr so chromium never blocks on a full pipe.
                threading.Thread(target=self._drain, daemon=True).start()
                return int(m.group(1))
        self.close()
        raise RuntimeError("chromium printed no DevTools address; its stderr:\n"
                           + "".join(self.stderr_lines[-20:]))

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr_lines.append(line)

    async def _connect(self, port: int) -> None:
        import websockets

        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            tabs = json.load(r)
        page = next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"]
        self._ws = await websockets.connect(page, max_size=None)
        self._reader_task = self._loop.create_task(self._reader())

    async def _reader(self) -> None:
        async for raw in self._ws:
            msg = json.loads(raw)
            if "id" in msg:
                fut = self._waiting.pop(msg["id"], None)
                if fut is not None and not fut.done():
                    fut.set_result(msg)
                continue
            params = msg.get("params", {})
            method = msg.get("method")
            if method == "Network.requestWillBeSent":
                self.log.requests[params["requestId"]] = Request(params["request"]["url"])
            elif method == "Network.dataReceived":
                if (req := self.log.requests.get(params["requestId"])) is not None:
                    req.bytes += int(params.get("dataLength", 0))
            elif method == "Network.loadingFailed":
                if (req := self.log.requests.get(params["requestId"])) is not None:
                    req.failed = params.get("errorText", "failed")

    def _run(self, coro: Any, timeout_s: float) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout_s)

    async def _call(self, method: str, params: dict[str, Any]) -> Any:
        self._next_id += 1
        fut: asyncio.Future[Any] = self._loop.create_future()
        self._waiting[self._next_id] = fut
        await self._ws.send(json.dumps({"id": self._next_id, "method": method,
                                        "params": params}))
        msg = await fut
        if "error" in msg:
            raise RuntimeError(f"DevTools {method}: {msg['error']}")
        return msg.get("result", {})

    def call(self, method: str, timeout_s: float = 30.0, **params: Any) -> Any:
        """One DevTools command; its result."""
        return self._run(self._call(method, params), timeout_s)

    def navigate(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-serialisable values)."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def screenshot(self) -> bytes:
        """A PNG of the page as it is now."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        if self._ws is not None:
            # Ends the reader's loop; a browser that already died has nothing left to close.
            with contextlib.suppress(Exception):
                self._run(self._ws.close(), 5.0)
            with contextlib.suppress(Exception):
                self._run(asyncio.wait_for(self._reader_task, 5.0), 10.0)
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)
        if not self._loop.is_running():
            self._loop.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        self._profile.cleanup()


def wait_for(condition: Any, timeout_s: float, what: str, poll_s: float = 0.5) -> Any:
    """Poll ``condition()`` until it returns a truthy value; AssertionError naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout_s:g} s for {what}")
        time.sleep(poll_s)

