"""The daemon's live web view in headless Chromium (Debian's `chromium`), driven over the DevTools
protocol with aiohttp: the page renders the statechart, follows a running job's scale trace from
the event stream, lists the queue and results, and its buttons act through the same auth.

Skipped where no chromium is installed (`make system` installs it).
"""

from __future__ import annotations

import asyncio
import base64
import io
import itertools
import json
import shutil
import subprocess
import time
from collections.abc import AsyncIterator, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest
from lab_processes import powderbot_process

from powderbot.controller.service.client import Client, DaemonError

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
TOKEN = "web-view-token-0123456789"
WAIT_S = 60.0


@contextmanager
def web_daemon(tmp: Path, token: str | None = None, speedup: float = 25.0) -> Iterator[str]:
    args = ["daemon", "--port", "0", "--db", str(tmp / "jobs.sqlite"), "--speedup", str(speedup)]
    args += ["--log-file", str(tmp / "daemon.jsonl")] + (["--token", token] if token else [])
    with powderbot_process(args, tmp / "daemon-stderr.txt", " listening on http://") as (_, line):
        yield line.rsplit(" on ", 1)[1].strip()


class Page:
    """One Chromium tab over the DevTools protocol."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws = ws
        self.ids = itertools.count(1)

    async def send(self, method: str, **params: Any) -> dict[str, Any]:
        call_id = next(self.ids)
        await self.ws.send_json({"id": call_id, "method": method, "params": params})
        async with asyncio.timeout(WAIT_S):
            while True:
                message = await self.ws.receive_json()
                if message.get("id") == call_id:
                    assert "error" not in message, message
                    return dict(message["result"])

    async def eval(self, expression: str) -> Any:
        result = await self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        assert "exceptionDetails" not in result, result
        return result["result"].get("value")

    async def until(self, expression: str, timeout_s: float = WAIT_S) -> Any:
        """Poll a JS expression until it is truthy; returns its value."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = await self.eval(expression)
            if value:
                return value
            await asyncio.sleep(0.1)
        dom = await self.eval("document.body.innerText")
        raise AssertionError(f"timed out waiting for {expression}; the page says:\n{dom}")

    async def open(self, url: str) -> None:
        await self.send("Page.navigate", url=url)
        await self.until("document.readyState === 'complete' && !!document.getElementById('trace')")

    async def screenshot(self) -> bytes:
        return base64.b64decode((await self.send("Page.captureScreenshot", format="png"))["data"])


def start_chromium(tmp_path: Path, profile: Path) -> subprocess.Popen[bytes]:
    """Headless Chromium with the DevTools protocol on a free port (written to DevToolsActivePort)."""
    assert CHROMIUM is not None
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        "--remote-debugging-port=0",
        "--window-size=1280,1100",
        "about:blank",
    ]
    with open(tmp_path / "chromium.txt", "wb") as log:
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log)


@pytest.fixture
async def page(tmp_path: Path) -> AsyncIterator[Page]:
    profile = tmp_path / "chromium-profile"
    proc = await asyncio.to_thread(start_chromium, tmp_path, profile)
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + WAIT_S
        while not (port_file.exists() and len(port_file.read_text().splitlines()) >= 2):
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "chromium.txt").read_text()
            await asyncio.sleep(0.1)
        port = int(port_file.read_text().splitlines()[0])
        async with aiohttp.ClientSession() as http:
            async with http.get(f"http://127.0.0.1:{port}/json/list") as resp:
                targets = json.loads(await resp.text())
            target = next(t for t in targets if t["type"] == "page")
            async with http.ws_connect(target["webSocketDebuggerUrl"], max_msg_size=0) as ws:
                p = Page(ws)
                await p.send("Page.enable")
                await p.send("Runtime.enable")
                yield p
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def picture_stats(png: bytes) -> tuple[int, int]:
    """(width, distinct colours) of a PNG screenshot."""
    import matplotlib.image

    pixels = matplotlib.image.imread(io.BytesIO(png), format="png")
    flat = (pixels[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
    return pixels.shape[1], len(np.unique(flat, axis=0))


async def test_page_follows_a_running_job_live_and_lists_the_results(page: Page, tmp_path: Path) -> None:
    with web_daemon(tmp_path) as url:
        client = Client(url)
        await page.open(url)
        await page.until("document.getElementById('connection').dataset.status === 'live'")
        await page.until("document.querySelector('#statechart svg')?.dataset.active === 'idle'")
        assert await page.eval("document.getElementById('state').textContent") == "idle"
        idle_png = await page.screenshot()

        job_id = (await asyncio.to_thread(client.submit, "flour", 30.0, seed=4))["id"]
        await page.until(f"document.getElementById('job-id').textContent === {json.dumps(job_id)}")
        stage = await page.until(
            "(s => s.startsWith('execute_') && s)(document.getElementById('job-state').textContent)"
        )
        assert stage.startswith("execute_")
        # The trace grows while the job dispenses (points come from the live event stream).
        first = await page.until("(n => n >= 3 && n)(+document.getElementById('trace').dataset.points)")
        await page.until(f"+document.getElementById('trace').dataset.points > {first}")
        mid_png = await page.screenshot()
        active = await page.eval("document.querySelector('#statechart svg').dataset.active")
        assert active.startswith("execute")  # the chart was redrawn with the running state lit

        await page.until("document.getElementById('job-state').textContent === 'done'")
        job = await asyncio.to_thread(client.job, job_id)
        points = await page.eval("+document.getElementById('trace').dataset.points")
        events = (await asyncio.to_thread(client.job_events, job_id))["events"]
        steps = [e for e in events if e["kind"] == "dispense_step"]
        assert points >= len(steps) > 0  # every dispense step (and the tare) is on the trace
        max_mg = float(await page.eval("document.getElementById('trace').dataset.maxMg"))
        assert max_mg == pytest.approx(max(s["data"]["reading_mg"] for s in steps))
        row = await page.until(
            f"document.querySelector('#results tr[data-id={json.dumps(job_id)}]')?.innerText"
        )
        assert "done" in row and job["outcome"] in row and "flour" in row
        await page.until("document.getElementById('state').textContent === 'idle'")

    width, colours = picture_stats(mid_png)
    assert width == 1280 and colours > 30, "the screenshot is blank"
    assert mid_png != idle_png and len(mid_png) > 20_000


async def test_buttons_act_with_the_token_entered_once(page: Page, tmp_path: Path) -> None:
    with web_daemon(tmp_path, token=TOKEN, speedup=10.0) as url:
        client = Client(url, TOKEN)
        await page.open(url)  # the page itself needs no token; the data does
        await page.until("document.getElementById('connection').textContent === 'token needed'")
        with pytest.raises(DaemonError) as excinfo:
            await asyncio.to_thread(Client(url).state)
        assert excinfo.value.status == 401

        await page.eval(
            f"document.getElementById('token').value = {json.dumps(TOKEN)};"
            "document.getElementById('token-form').requestSubmit()"
        )
        await page.until("document.readyState === 'complete' && !!document.getElementById('trace')")
        await page.until("document.getElementById('connection').dataset.status === 'live'")
        assert await page.eval("sessionStorage.getItem('powderbot.token')") == TOKEN

        await page.eval("document.getElementById('hold').click()")
        await page.until("document.getElementById('state').textContent === 'held'")
        assert (await asyncio.to_thread(client.state))["held_reason"] == "held from the web view"
        await page.eval("document.getElementById('resume').click()")
        await page.until("document.getElementById('state').textContent === 'idle'")

        job_id = (await asyncio.to_thread(client.submit, "flour", 40.0, seed=1))["id"]
        await page.until("document.getElementById('job-state').textContent.startsWith('execute_')")
        await page.eval("document.getElementById('abort').click()")
        await page.until("document.getElementById('message').textContent.startsWith('aborting job')")
        await page.until("document.getElementById('job-state').textContent === 'aborted'")
        assert (await asyncio.to_thread(client.job, job_id))["status"] == "aborted"
        await page.eval("document.getElementById('abort').click()")  # nothing to abort: the problem is shown
        message = await page.until(
            "(m => m.includes('no job') && m)(document.getElementById('message').textContent)"
        )
        assert "running" in message
