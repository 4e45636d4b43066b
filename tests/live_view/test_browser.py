"""The live view page in a real browser: headless Chromium (Debian's `chromium` package,
installed by scripts/setup.sh) opens the page while a controller runs an episode, takes a
screenshot over the DevTools protocol and checks that every image area shows an image, not a
blank box.

    ATA_BIN=target/debug/ata .venv/bin/python -m pytest -q tests/live_view/test_browser.py
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets.sync.client
from ata_client import AtaClient
from ata_serve import Server
from live_view_controller import inputs
from PIL import Image

KINDS = ["frame", "attention mask", "action mask", "guided frame"]


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail("chromium not found: run scripts/setup.sh (apt-get install chromium)")


class DevTools:
    """A minimal Chrome DevTools Protocol client over one page target."""

    def __init__(self, ws: websockets.sync.client.ClientConnection) -> None:
        self.ws = ws
        self.next_id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=20))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def eval(self, expression: str) -> Any:
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return r["result"].get("value")


def launch(tmp: Path) -> tuple[subprocess.Popen[bytes], str]:
    """Headless Chromium with remote debugging on a free port; returns the page's CDP URL."""
    profile = tmp / "profile"
    proc = subprocess.Popen(
        [chromium(), "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
         "--no-first-run", "--no-default-browser-check", "--hide-scrollbars",
         "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0",
         f"--user-data-dir={profile}", "--window-size=1200,900", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    port_file = profile / "DevToolsActivePort"
    deadline = time.monotonic() + 30
    while not (port_file.exists() and port_file.read_text().strip()):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail("chromium did not start its DevTools server")
        time.sleep(0.1)
    port = int(port_file.read_text().split()[0])
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
        pages = [t for t in json.loads(r.read()) if t["type"] == "page"]
    return proc, pages[0]["webSocketDebuggerUrl"]


def test_page_shows_the_images_in_chromium(serve: Callable[..., Server], tmp_path: Path) -> None:
    s = serve("--attention-freq", "3", "--action-step", "2", "--layer", "4")
    stop = threading.Event()
    steps: list[int] = []
    errors: list[BaseException] = []

    def controller() -> None:
        try:
            with AtaClient(s.grpc, timeout=10.0) as client:
                obs = inputs(client)
                with client.episode() as ep:
                    while not stop.is_set() and len(steps) < 2000:
                        _, report = ep.act(**obs.kwargs())
                        steps.append(report.step)
                        time.sleep(0.05)
        except BaseException as e:  # noqa: BLE001 - reported by the test
            errors.append(e)

    runner = threading.Thread(target=controller, daemon=True)
    runner.start()
    browser, url = launch(tmp_path)
    try:
        with websockets.sync.client.connect(url, max_size=None, open_timeout=10) as ws:
            check_page(s, DevTools(ws), errors)
    finally:
        stop.set()
        runner.join(timeout=10)
        browser.terminate()
        try:
            browser.wait(timeout=10)
        except subprocess.TimeoutExpired:
            browser.kill()
    assert not errors, errors
    assert len(steps) > 5


def check_page(s: Server, cdp: DevTools, errors: list[BaseException]) -> None:
    """Waits for the four images, checks the counters move, screenshots, checks the pixels."""
    cdp.call("Page.enable")
    cdp.call("Page.navigate", url=f"http://{s.view}/")
    images: list[dict[str, Any]] = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        images = cdp.eval("""Array.from(document.querySelectorAll('img.view')).map(i => ({
            alt: i.alt, ok: i.complete && i.naturalWidth > 0,
            r: (({x, y, width, height}) => ({x, y, width, height}))(i.getBoundingClientRect())}))""") or []
        if len(images) == 4 and all(i["ok"] for i in images):
            break
        time.sleep(0.2)
    assert not errors, errors
    assert sorted(i["alt"] for i in images) == sorted(KINDS), images
    assert all(i["ok"] for i in images), images
    step_before = int(cdp.eval("document.querySelector('[data-counter=step] b').textContent"))
    time.sleep(1.2)  # the page polls every 500 ms: the step shown moves on
    step_after = int(cdp.eval("document.querySelector('[data-counter=step] b').textContent"))
    assert step_after > step_before, (step_before, step_after)
    counters = cdp.eval("document.querySelector('.counters').textContent")
    assert "attention: " in counters and "action: 1" in counters, counters
    task = cdp.eval("document.querySelector('.task').textContent")
    guidance = cdp.eval("document.querySelector('.guidance').textContent")
    assert "pick up the red cube" in task, task
    assert guidance.startswith("guidance: preset ") and "Schedule {" not in guidance, guidance
    shot = cdp.call("Page.captureScreenshot", format="png")
    png = base64.b64decode(shot["data"])
    out = os.environ.get("ATA_LIVE_VIEW_SCREENSHOT")
    if out:
        Path(out).write_bytes(png)
    page = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(float)
    scale = page.shape[1] / cdp.eval("window.innerWidth")
    for i in images:
        r = i["r"]
        x0, y0 = int(r["x"] * scale), int(r["y"] * scale)
        x1, y1 = int((r["x"] + r["width"]) * scale), int((r["y"] + r["height"]) * scale)
        area = page[y0:y1, x0:x1]
        assert area.size > 0 and area.shape[0] >= 100 and area.shape[1] >= 100, (i, area.shape)
        assert area.std() > 8, f"{i['alt']}: the image area is blank (std {area.std():.1f})"
