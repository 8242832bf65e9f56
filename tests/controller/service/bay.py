"""The daemon's test bay: a `Daemon` in process whose jobs run on `powderbot.drivers.testing`'s bench of
fakes with scripted fill readings, and the waits the daemon's in-process tests share. The `bay` fixture
(conftest.py) is one started on an in-memory store.

Every wait here is on wall time (simulated time races ahead while devices are built in a thread) and
only catches a hang: no verdict depends on how long it took.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import pytest

from powderbot.controller import controller as controller_module
from powderbot.controller.lab.config import load_lab
from powderbot.controller.results import JobRequest
from powderbot.controller.service import daemon as daemon_module
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.devices import Devices
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.testing import FakeBench
from tests.controller.cell import ScriptedFills, ScriptedPolicy

LAB = load_lab()
LIBRARY = builtin_library()
FINISHED = {"done", "failed", "aborted", "cancelled", "interrupted"}


async def until(cond: Callable[[], bool], what: str, wall_s: float = 600.0) -> None:
    """Wait until `cond()` holds; `wall_s` is a hang guard far above any busy machine's wait."""
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        if cond():
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def job_status(store: JobStore, job_id: str) -> str | None:
    """The stored job's status; None while it is not in the store."""
    job = store.get(job_id)
    return None if job is None else job["status"]


async def finished(store: JobStore, job_id: str) -> dict[str, Any]:
    """The stored job once its status is final."""
    await until(lambda: job_status(store, job_id) in FINISHED, f"job {job_id} to finish")
    return store.get(job_id)  # type: ignore[return-value]


class Bay:
    """A daemon whose jobs run on fake devices; `fills`, `pour_mg` … script the next jobs."""

    def __init__(self, daemon: Daemon, store: JobStore, fills: ScriptedFills) -> None:
        self.daemon, self.store, self.fills = daemon, store, fills
        self.pour_mg: float | list[float] = 5.0
        self.scoop_mg = 1000.0
        self.benches: list[FakeBench] = []
        self.built: list[dict[str, Any]] = []
        self.on_build: Callable[[FakeBench], None] | None = None
        self.worlds: list[tuple[Any, FakeBench, float]] = []  # each job's world, its bench, what it first held

    def build(self, lab: Any, material: Any, clock: Any, seed: Any = None, container_mass_g: Any = None) -> Devices:
        bench = FakeBench(lab.locations.home.pose(), self.pour_mg, self.scoop_mg)
        if self.on_build is not None:
            self.on_build(bench)
        self.benches.append(bench)
        self.built.append({"material": material.name, "seed": seed, "container_mass_g": container_mass_g, "lab": lab})
        if container_mass_g is None:  # a real lab: no simulated world
            return bench.devices(clock)
        # The world's container: what it held, less what reached the pan (`settle_worlds`).
        world = SimpleNamespace(material=material, container_mass_mg=container_mass_g * 1000.0)
        sim = SimpleNamespace(camera=SimpleNamespace(prepare=lambda: None), world=world)
        self.worlds.append((world, bench, world.container_mass_mg))
        devices = bench.devices(clock)
        devices.sim = sim  # type: ignore[assignment]
        return devices

    def settle_worlds(self) -> None:
        for world, bench, start_mg in self.worlds:
            world.container_mass_mg = start_mg - bench.pan_mg

    def submit(self, material: str = "sugar", target_mg: float = 15.0, **kw: Any) -> str:
        job_id: str = self.daemon.submit(JobRequest(material, target_mg, **kw))["id"]
        return job_id

    async def finished(self, job_id: str) -> dict[str, Any]:
        """Jobs on fake devices take milliseconds of CPU; the wait only catches a hang."""
        return await finished(self.store, job_id)

    def statuses(self, job_id: str) -> list[Any]:
        return [e["data"]["status"] for e in self.store.events(job_id) if e["kind"] == "job_status"]

    def data(self, job_id: str | None, kind: str) -> list[dict[str, Any]]:
        if job_id is None:
            return [e["data"] for e in self.store.events_after(0, limit=100_000) if e["kind"] == kind]
        return [e["data"] for e in self.store.events(job_id) if e["kind"] == kind]


def bay_daemon(monkeypatch: pytest.MonkeyPatch, lab: Any = LAB, store: JobStore | None = None, **kw: Any) -> Bay:
    """A daemon (not started) whose jobs run on fake devices, for tests that start and stop it themselves."""
    fills = ScriptedFills([22.0])
    monkeypatch.setattr(controller_module, "FillSampler", fills)
    monkeypatch.setattr(daemon_module, "build_scoop_planner", lambda *args: None)
    store = store or JobStore(":memory:")
    bay = Bay(Daemon(lab, store, LIBRARY, ScriptedPolicy(), LoopClock(), **kw), store, fills)
    monkeypatch.setattr(daemon_module, "build_devices", bay.build)
    return bay
