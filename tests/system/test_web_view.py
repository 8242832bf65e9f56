"""The operator's web page in headless Chromium (Debian's `chromium` and `chromium-driver`), driven
with Selenium against a daemon subprocess on the simulated lab, as an operator uses it: submit a
job from the form, watch it (live statechart, scale trace with target and tolerance band), ask for
a hold while it runs (shown as pending), see it held when the job ends, read the finished job's
trace and result from the history, queue another, resume, abort it; then the same page at a
phone's width. Every wait is on a condition of the page; the bound on each wait only turns a hang
into a failure.

Skipped only where chromium is not installed (`make system` installs it, so CI runs it).
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import pytest

from powderbot.controller.service import wire
from powderbot.controller.service.client import Client, DaemonError
from tests.lab_processes import daemon

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = [
    pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium chromium-driver)"),
    pytest.mark.timeout(600),
]
TOKEN = "web-view-token-0123456789"
WAIT_S = 120.0  # turns a hang into a failure; nothing is decided by it


class Browser:
    """One headless Chromium tab under chromedriver."""

    def __init__(self, profile: Path) -> None:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        driver_path = shutil.which("chromedriver")
        assert driver_path is not None, "chromium is installed without chromedriver (apt-get install chromium-driver)"
        options = webdriver.ChromeOptions()
        assert CHROMIUM is not None
        options.binary_location = CHROMIUM
        for arg in (
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={profile}",
            "--window-size=1280,1000",
        ):
            options.add_argument(arg)
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        self.driver = webdriver.Chrome(service=Service(driver_path), options=options)

    def js(self, script: str, *args: Any) -> Any:
        return self.driver.execute_script(script, *args)

    def until(self, expression: str, what: str = "") -> Any:
        """Wait for a JS expression to be truthy; returns its value."""
        from selenium.common.exceptions import TimeoutException
        from selenium.webdriver.support.ui import WebDriverWait

        try:
            return WebDriverWait(self.driver, WAIT_S, poll_frequency=0.1).until(
                lambda d: d.execute_script(f"return ({expression})")
            )
        except TimeoutException:
            text = self.js("return document.body.innerText")
            raise AssertionError(f"waited in vain for {what or expression}; the page says:\n{text}") from None

    def text(self, element_id: str) -> str:
        return str(self.js("return document.getElementById(arguments[0]).textContent", element_id))

    def click(self, css: str) -> None:
        self.driver.find_element("css selector", css).click()

    def type(self, css: str, value: str) -> None:
        field = self.driver.find_element("css selector", css)
        field.clear()
        if value:
            field.send_keys(value)

    def width(self, px: int) -> None:
        """Lay the page out as a phone of that width."""
        self.driver.execute_cdp_cmd(
            "Emulation.setDeviceMetricsOverride", {"width": px, "height": 800, "deviceScaleFactor": 2, "mobile": True}
        )
        self.until(f"window.innerWidth === {px}", f"a {px} px viewport")

    def console_errors(self) -> list[str]:
        return [e["message"] for e in self.driver.get_log("browser") if e["level"] == "SEVERE"]

    def close(self) -> None:
        self.driver.quit()


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Browser]:
    b = Browser(tmp_path / "chromium-profile")
    try:
        yield b
    finally:
        b.close()


def is_nice(ticks: list[float]) -> bool:
    """0, then equal steps of 1, 2 or 5 × 10^k."""
    if len(ticks) < 3 or ticks[0] != 0:
        return False
    step = ticks[1] - ticks[0]
    mantissa = step / 10 ** math.floor(math.log10(step))
    even = all(math.isclose(b - a, step, rel_tol=1e-6) for a, b in zip(ticks, ticks[1:], strict=False))
    return even and any(math.isclose(mantissa, m, rel_tol=1e-6) for m in (1, 2, 5))


TRACE_LAYOUT = """
const svg = document.getElementById(arguments[0]);
const box = (e) => e.getBoundingClientRect();
const unit = box(svg.querySelector('.ylabel')), labels = [...svg.querySelectorAll('.ytick, .xtick')].map(box);
const apart = (a, b) => a.right <= b.left || b.right <= a.left || a.bottom <= b.top || b.bottom <= a.top;
return {
  yticks: svg.dataset.yticks.split(',').map(Number), xticks: svg.dataset.xticks.split(',').map(Number),
  clear: labels.every((l) => apart(l, unit)), inside: labels.every((l) => l.left >= box(svg).left - 1
    && l.right <= box(svg).right + 1 && l.top >= box(svg).top - 1 && l.bottom <= box(svg).bottom + 1),
  band: !!svg.querySelector('rect.band'), target: !!svg.querySelector('line.target'),
  bandTop: svg.querySelector('rect.band') && box(svg.querySelector('rect.band')).top,
  targetY: svg.querySelector('line.target') && box(svg.querySelector('line.target')).top,
};
"""

CHART_LAYOUT = """
const box = document.getElementById('statechart'), node = box.querySelector('.active-node');
if (!node) return null;
const texts = [...node.querySelectorAll('text')].map((t) => t.getBoundingClientRect());
const b = node.getBoundingClientRect(), c = box.getBoundingClientRect();
return {height: Math.min(...texts.map((t) => t.height)), inside: b.left >= c.left && b.right <= c.right
  && b.top >= c.top && b.bottom <= c.bottom, state: box.querySelector('svg').dataset.active};
"""


def test_operator_submits_watches_holds_resumes_and_aborts(browser: Browser, tmp_path: Path) -> None:
    b = browser
    with daemon(tmp_path, speedup=10.0) as url:
        client = Client(url)
        b.driver.get(url)
        b.until("document.getElementById('connection').dataset.status === 'live'", "the live stream")
        b.until("document.querySelector('#statechart svg')?.dataset.active === 'idle'", "the chart, idle lit")
        assert b.text("state") == "idle"
        modes = client.openapi()["components"]["schemas"]["JobSubmission"]["properties"]["mode"]["enum"]
        offered = "[...document.querySelectorAll('#sub-mode option')].map(o => o.value).join()"
        b.until(f"{offered} === {json.dumps(','.join(modes))}", "the modes offered as the daemon lists them")
        assert b.js("return document.getElementById('sub-mode').value") == "adaptive-dual"

        # Submit from the form.
        b.type("#sub-material", "flour")
        b.type("#sub-target", "30")
        b.click("#submit-button")
        job_id = b.until("document.getElementById('message').dataset.job", "the queued job's id")
        assert b.text("message") == f"queued job {job_id}"

        # Watch: the panel follows it, the chart lights the running state at a readable size.
        b.until(f"document.getElementById('job-id').textContent === {json.dumps(job_id)}", "the panel on the job")
        assert b.text("job-title") == "Running job"
        b.until("document.getElementById('job-state').textContent.startsWith('execute_')", "a running stage")
        chart = b.until(f"(() => {{{CHART_LAYOUT}}})()", "the active state drawn")
        assert chart["height"] >= 11 and chart["inside"], chart
        b.until("document.getElementById('trace').dataset.target === '30'", "the target on the trace")
        tolerance = float(b.until("document.getElementById('trace').dataset.tolerance", "the tolerance band"))
        assert b.text("job-target") == f"30.0 mg ± {tolerance:.1f}"

        # Hold while it runs: pending, and the cell still runs the job.
        b.click("#hold")
        b.until("document.body.dataset.hold === 'pending'", "the hold shown as pending")
        assert "pending" in b.text("hold-status") and b.text("state").startswith("execute")
        state = client.state()
        assert state["hold_pending"] and not state["held"] and state["current_job"] == job_id

        # The job ends: the panel says so, and the cell is held.
        b.until("document.getElementById('job').dataset.phase === 'ended'", "the panel saying the job ended")
        assert b.text("job-title") == "Job ended"
        b.until("document.body.dataset.hold === 'held'", "the cell held")
        assert b.text("state") == "held" and "held from the web page" in b.text("hold-status")
        job = client.job(job_id)
        assert job["status"] in ("done", "failed") and b.text("job-state") == job["status"]
        b.until(f"document.getElementById('job-outcome').textContent.includes({json.dumps(job['outcome'])})",
                "the outcome on the panel")
        steps = [e for e in client.job_events(job_id)["events"] if e["kind"] == "dispense_step"]
        assert int(b.js("return document.getElementById('trace').dataset.points")) == len(steps) + 1  # + the tare
        assert float(b.js("return document.getElementById('trace').dataset.maxMg")) == pytest.approx(
            max(s["data"]["reading_mg"] for s in steps)
        )
        layout = b.js(TRACE_LAYOUT, "trace")
        assert is_nice(layout["yticks"]) and is_nice(layout["xticks"]), layout
        assert layout["clear"] and layout["inside"] and layout["band"] and layout["target"], layout
        assert layout["yticks"][-1] >= 30 + tolerance

        # The history has it; its trace and result open from there.
        row = f"#results tr[data-id={json.dumps(job_id)}]"
        b.until(f"document.querySelector({json.dumps(row)})", "the job in the history")
        assert job["outcome"] in b.js(f"return document.querySelector({json.dumps(row)}).innerText")
        b.click(f"{row} button.show")
        b.until(f"!document.getElementById('detail').hidden && document.getElementById('detail').dataset.id === "
                f"{json.dumps(job_id)} && document.getElementById('detail-traces').dataset.traces === '1'",
                "the job's detail")
        summary = b.text("detail-summary")
        assert job["outcome"] is not None and job["result"] is not None
        result = cast(wire.JobResult, job["result"])  # one dose, not a batch
        assert job["outcome"] in summary and f"final {result['final_mg']:.1f} mg" in summary
        assert f"± {result['tolerance_mg']:.1f}" in summary
        assert b.js("return +document.querySelector('#detail-traces svg').dataset.points") == len(steps) + 1
        history = b.js(TRACE_LAYOUT.replace("getElementById(arguments[0])", "querySelector('#detail-traces svg')"))
        assert is_nice(history["yticks"]) and history["clear"] and history["band"], history

        # Queue a second while held: it waits in the queue.
        b.type("#sub-target", "40")
        b.click("#submit-button")
        second = b.until(f"(j => j !== {json.dumps(job_id)} && j)(document.getElementById('message').dataset.job)",
                         "the second job queued")
        b.until(f"document.querySelector('#queue tr[data-id={json.dumps(second)}]')?.innerText.includes('queued')",
                "the second job in the queue")
        assert client.job(second)["status"] == "queued"

        # Resume: it runs; abort it mid-job.
        b.click("#resume")
        b.until(f"document.getElementById('job-id').textContent === {json.dumps(second)}", "the second job running")
        b.until("document.body.dataset.hold === 'none'", "the hold gone")
        b.until("document.getElementById('job-state').textContent.startsWith('execute_')", "the second job's stage")
        b.click("#abort")
        b.until("document.getElementById('message').textContent.startsWith('aborting job')", "the abort accepted")
        b.until("document.getElementById('job').dataset.phase === 'ended'", "the aborted job ended")
        assert b.text("job-state") == "aborted" and b.text("job-title") == "Job ended"
        assert client.job(second)["status"] == "aborted"
        b.until("document.getElementById('state').textContent === 'idle'", "the cell idle again")

        # A phone's width: no sideways scroll, the job panel whole, the chart still readable.
        for px in (360, 420):
            b.width(px)
            b.until("document.documentElement.scrollWidth <= window.innerWidth", f"no sideways scroll at {px} px")
            right = b.js("return document.getElementById('job').getBoundingClientRect().right")
            assert right <= px, (px, right)
            b.until(f"(+document.getElementById('trace').getAttribute('viewBox').split(' ')[2]) <= {px}",
                    "the trace redrawn to the width")
            layout = b.js(TRACE_LAYOUT, "trace")
            assert layout["clear"] and layout["inside"] and is_nice(layout["yticks"]), (px, layout)
            chart = b.js(CHART_LAYOUT)
            assert chart is not None and chart["height"] >= 11 and chart["inside"], (px, chart)
        errors = b.console_errors()
    assert errors == [], errors


def test_the_page_asks_for_the_token_once_and_its_buttons_use_it(browser: Browser, tmp_path: Path) -> None:
    b = browser
    with daemon(tmp_path, speedup=10.0, extra=("--token", TOKEN)) as url:
        client = Client(url, TOKEN)
        b.driver.get(url)  # the page itself needs no token; the data does
        b.until("document.getElementById('connection').textContent === 'token needed'", "the token asked for")
        with pytest.raises(DaemonError) as refused:
            Client(url).state()
        assert refused.value.status == 401
        b.console_errors()  # the refused request is logged by the browser; drop it

        b.type("#token", TOKEN)
        b.click("#token-form button")
        b.until("document.getElementById('connection').dataset.status === 'live'", "the live stream with the token")
        assert b.js("return sessionStorage.getItem('powderbot.token')") == TOKEN
        b.click("#hold")  # an idle cell holds at once
        b.until("document.body.dataset.hold === 'held'", "the cell held")
        assert client.state()["held_reason"] == "held from the web page"
        b.click("#resume")
        b.until("document.getElementById('state').textContent === 'idle' && document.body.dataset.hold === 'none'",
                "the cell idle")
        b.type("#sub-vials", "10, 12")
        b.click("#submit-button")
        batch = b.until("document.getElementById('message').dataset.job", "the batch queued")
        assert b.text("message") == f"queued batch of 2 vials, job {batch}"
        assert [v["target_mg"] for v in client.job(batch)["request"]["vials"]] == [10.0, 12.0]
        b.until("document.getElementById('job-vial').textContent === 'vial 1 of 2'", "the batch's first vial")
        b.until("document.getElementById('trace').dataset.target === '10'", "the first vial's target")
        b.click("#abort")
        b.until("document.getElementById('job').dataset.phase === 'ended'", "the batch ended")
        assert client.job(batch)["status"] == "aborted"
        errors = b.console_errors()
    assert errors == [], errors
