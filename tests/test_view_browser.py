"""``edge-run --view`` on the EMG demo, opened in a real headless browser (issue 15, part 1).

The runtime serves Rerun's web viewer and the recording from its own process; Debian's
chromium (headless, software WebGL, every host but 127.0.0.1 unresolvable) opens the printed
address. The test waits for the viewer's canvas, for the recording to stream over gRPC into
the page, and for the view to change as data arrives, saves a screenshot
(``artifacts/test-view/view.png`` and the test's tmp dir), then stops the run with SIGINT and
reads the runtime's own account: the view logged decisions and EMG and saw a viewer connect.
Skipped, with the reason, where chromium is not installed (``apt-get install chromium``).
"""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
from browser import Chromium, find_chromium, wait_for

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO / "artifacts" / "test-view"
CHROMIUM = find_chromium()
# The one request the bundled page makes to the internet: its loading screen's font
# stylesheet (index.html links Google Fonts). It fails offline and the viewer does not need it.
KNOWN_EXTERNAL = ("fonts.googleapis.com",)
# edge-run starts the armband simulator, the robots and the model; a loaded 2-core machine can
# take a minute. The wasm viewer (48 MB) compiles in software in chromium: as long again.
START_S = 120.0

pytestmark = [
    pytest.mark.ros,
    pytest.mark.slow,
    pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium for a headless browser"
                       " (apt-get install chromium)"),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def is_local(url: str) -> bool:
    return url.startswith("data:") or urlparse(url).hostname in ("127.0.0.1", "localhost")


def test_edge_run_view_in_headless_chromium(tmp_path: Path, shared_data: Path) -> None:
    pytest.importorskip("rerun", reason="needs rerun-sdk (the view extra)")
    assert CHROMIUM is not None
    port = free_port()
    # --loop: the replay never ends by itself, so the run lasts until the test has seen what
    # it waits for, however slow the machine; SIGINT then ends it with its summary.
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.run", "--profile", "profiles/dev-2core.toml",
         "--data", str(shared_data), "--view", str(port), "--quiet", "--sim-myo-arg=--loop"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Each pipe has its own reader for the whole run: communicate() would read stdout too, and
    # whatever it took (the summary printed at SIGINT) would never reach ``out``.
    out: list[str] = []
    errs: list[str] = []
    readers = [threading.Thread(target=lambda f=f, sink=sink: sink.extend(iter(f.readline, "")),
                                daemon=True)
               for f, sink in ((proc.stdout, out), (proc.stderr, errs))]
    for reader in readers:
        reader.start()
    try:
        url = wait_for(lambda: next((line.split()[1] for line in list(out)
                                     if line.startswith("view: ")), None),
                       START_S, "edge-run to print the view's address")
        grpc = urlparse(url.split("url=", 1)[1].split("&", 1)[0].replace("%2B", "+"))
        assert urlparse(url).port == port and grpc.port not in (None, port)
        with Chromium(CHROMIUM) as browser:
            browser.navigate(url)
            wait_for(lambda: browser.evaluate(
                "document.getElementById('the_canvas_id')?.classList.contains('visible')"),
                START_S, "the viewer's canvas to show (the wasm viewer started)")
            # The recording streams over gRPC-web into the page: more than the static part
            # (names, blueprint: a few kB) means samples and decisions arrived.
            wait_for(lambda: browser.log.received(f"127.0.0.1:{grpc.port}/") > 50_000,
                     START_S, f"50 kB of the recording from the gRPC port {grpc.port}")
            first = browser.screenshot()
            shot = wait_for(lambda: (s := browser.screenshot()) != first and s, START_S,
                            "the view to change as new data arrives")
            requests = browser.log.urls()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    for reader in readers:
        reader.join(10)
    proc.stdout.close()
    proc.stderr.close()
    err = "".join(errs)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for folder in (tmp_path, ARTIFACTS):
        (folder / "view.png").write_bytes(shot)
    import cv2

    image = cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert image is not None and image.shape[1] >= 1000
    assert float(image.std()) > 10.0, "the screenshot is blank"
    assert proc.returncode == 130, err[-2000:]
    text = "".join(out)
    view = re.search(r"view (\d+) decisions logged, (\d+) dropped, (\d+) EMG samples.*"
                     r"most at once (\d+)", text)
    assert view is not None, text[-3000:]
    logged, _dropped, samples, viewers = (int(g) for g in view.groups())
    assert logged > 0 and samples > 0
    assert viewers >= 1, "the runtime never saw the browser connect to its gRPC port"
    assert "viewer connected" in err
    external = [u for u in requests if not is_local(u)]
    assert all(urlparse(u).hostname in KNOWN_EXTERNAL for u in external), external
