"""Peer test: our MT-SICS driver against `mt-sics-emulator` (a third-party MT-SICS balance over TCP).

That emulator has deviations of its own (it answers `SI` with `SI S …`, not the reference's
`S S …`, and `Z` under load with `Z I`); the driver must read the first and report the second
after a bounded time, naming what arrived. It is pinned in the `test` extra.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import AsyncIterator, Iterator

import pytest

from powderbot.drivers.balances.mettler import MettlerScale
from powderbot.drivers.clock import real_clock
from powderbot.drivers.errors import DeviceTimeout
from powderbot.drivers.settings import MtSicsSettings
from tests.lab_processes import free_port

pytest.importorskip("mtsics.transport.tcp", reason="peer test needs mt-sics-emulator (pinned in the test extra)")
# Its `mtsics-tcp` script is `mtsics.transport.tcp:main`; run it with this interpreter, so a venv
# that reuses another's site-packages (without its scripts) finds it too.
_TCP = [sys.executable, "-c", "import sys; from mtsics.transport.tcp import main; sys.exit(main())"]


class Peer:
    """The running `mtsics-tcp` process and its HTTP control API."""

    def __init__(self, port: int, control: int) -> None:
        self.port, self.control = port, control

    def put_load(self, grams: float) -> None:
        body = json.dumps({"value": grams, "snap": True}).encode()
        request = urllib.request.Request(f"http://127.0.0.1:{self.control}/weight", data=body, method="POST")
        with urllib.request.urlopen(request, timeout=5) as reply:
            assert reply.status == 200


@pytest.fixture
def peer() -> Iterator[Peer]:
    port, control = free_port(), free_port()
    proc = subprocess.Popen(
        [*_TCP, "--host", "127.0.0.1", "--port", str(port), "--control-port", str(control), "--profile", "mt-xs204"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 20
        while True:
            if proc.poll() is not None:
                pytest.fail(f"mtsics-tcp exited: {proc.stderr.read().decode() if proc.stderr else ''}")
            try:
                socket.create_connection(("127.0.0.1", control), timeout=0.2).close()
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    pytest.fail("mtsics-tcp did not listen within 20 s")
                time.sleep(0.05)
        yield Peer(port, control)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@pytest.fixture
async def scale(peer: Peer) -> AsyncIterator[MettlerScale]:
    settings = MtSicsSettings(
        driver="mt-sics", port=f"socket://127.0.0.1:{peer.port}", timeout_s=1.0, poll_interval_s=0.05
    )
    driver = MettlerScale(settings, real_clock())
    await driver.connect()
    try:
        yield driver
    finally:
        await driver.close()


async def test_read_and_read_stable_accept_its_si_s_replies(scale: MettlerScale, peer: Peer) -> None:
    peer.put_load(12.3456)
    reading = await scale.read_stable(timeout_s=5)
    assert reading.mass_mg == pytest.approx(12_345.6)
    assert (await scale.read()).mass_mg == pytest.approx(12_345.6)


async def test_tare_then_read_net(scale: MettlerScale, peer: Peer) -> None:
    peer.put_load(5.0)
    await scale.read_stable(timeout_s=5)
    tared = await scale.tare(timeout_s=5)
    assert tared.mass_mg == pytest.approx(0.0, abs=0.2)
    peer.put_load(5.25)
    assert (await scale.read_stable(timeout_s=5)).mass_mg == pytest.approx(250.0, abs=0.2)


async def test_zero_on_an_empty_pan(scale: MettlerScale, peer: Peer) -> None:
    peer.put_load(0.0005)
    zeroed = await scale.zero(timeout_s=5)
    assert zeroed.mass_mg == pytest.approx(0.0, abs=0.2)


async def test_zero_refused_under_load_is_reported_after_a_bounded_time(scale: MettlerScale, peer: Peer) -> None:
    peer.put_load(100.0)
    await scale.read_stable(timeout_s=5)
    # Bounded by the driver's own retries within its timeout, not by a wall-clock check: `tries` below.
    with pytest.raises(DeviceTimeout, match=r"Z answered 'Z I' \(busy: not executable now\) \d+ times") as info:
        await scale.zero(timeout_s=2.0)
    tries = int(str(info.value).split("' (busy: not executable now) ")[1].split(" ")[0])
    assert tries <= 8, info.value


async def test_info_reads_its_identity(scale: MettlerScale) -> None:
    info = await scale.info()
    assert info.serial == "B246813579"
