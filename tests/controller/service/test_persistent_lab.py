"""The daemon's simulated lab persists across jobs: containers deplete, seeds advance and are recorded,
a recorded seed replays its job, and the operator's refill (API, CLI) ends a depletion."""

from __future__ import annotations

import asyncio
from typing import Any, cast

import pytest
from aiohttp.test_utils import TestClient, TestServer

from powderbot.controller.controller import WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig, load_lab
from powderbot.controller.lab.devices import SimStock, build_devices
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest
from powderbot.controller.service.api import build_app
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.loop_lag import LoopLagMonitor
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.materials import builtin_library

pytestmark = pytest.mark.simtime

# The container's persistence across jobs, shown on the paper's procedure (Algorithm 2 from point A,
# judged by fill): a replay here rebuilds the job without the daemon's scoop planner.
_SHIPPED = load_lab()
LAB = _SHIPPED.model_copy(
    update={"scoop": _SHIPPED.scoop.model_copy(update={"planner": "algorithm2", "aim": "fill"})}
)
LIBRARY = builtin_library()
POLICY = load_policy(LAB.dispense.policy_model)
FINISHED = {"done", "failed", "aborted", "cancelled", "interrupted"}


async def _daemon(lab: LabConfig = LAB) -> tuple[Daemon, JobStore]:
    store = JobStore(":memory:")
    daemon = Daemon(lab, store, LIBRARY, POLICY, LoopClock())
    await daemon.start()
    return daemon, store


async def _finish(store: JobStore, job_id: str) -> dict[str, Any]:
    for _ in range(100_000):
        job = store.get(job_id)
        assert job is not None
        if job["status"] in FINISHED:
            return cast(dict[str, Any], job)  # one dose's record, read by key (its sim and result are set)
        await asyncio.sleep(1.0)
    raise AssertionError(f"job {job_id} did not finish")


async def _run(daemon: Daemon, store: JobStore, material: str = "sugar", target_mg: float = 15.0) -> dict[str, Any]:
    return await _finish(store, daemon.submit(JobRequest(material, target_mg))["id"])


async def test_twelve_identical_jobs_draw_twelve_seeds_deplete_the_container_and_differ() -> None:
    daemon, store = await _daemon()
    try:
        jobs = [await _run(daemon, store) for _ in range(12)]
    finally:
        await daemon.stop()
    assert all(j["outcome"] in ("ok", "out_of_tolerance") for j in jobs), [j["note"] for j in jobs]
    seeds = [j["sim"]["seed"] for j in jobs]
    assert len(set(seeds)) == 12
    masses = [j["sim"]["container_mass_g"] for j in jobs]
    assert all(later < earlier for earlier, later in zip(masses, masses[1:], strict=False))  # taken out stays out
    full_g = SimStock(LAB).container_mass_g(LIBRARY.get("sugar"))
    assert masses[0] == pytest.approx(full_g)
    assert daemon.containers()["sugar"] < masses[-1]
    # The jobs' paths through the world differ: not one or two outcomes repeated twelve times.
    paths = {
        (j["result"]["final_mg"], len(j["result"]["dispense_steps"]), len(j["result"]["scoop_attempts"]))
        for j in jobs
    }
    assert len(paths) >= 5, paths


async def test_the_seed_recorded_replays_the_same_job() -> None:
    daemon, store = await _daemon()
    try:
        await _run(daemon, store, "flour", 20.0)
        second = await _run(daemon, store, "flour", 20.0)  # its container is no longer full
    finally:
        await daemon.stop()
    sim = second["sim"]
    request = JobRequest(**second["request"])
    devices = build_devices(
        LAB, LIBRARY.get("flour"), LoopClock(), seed=sim["seed"], container_mass_g=sim["container_mass_g"]
    )
    replay = await WeighingController(LAB, devices, POLICY, EventBus(None)).run_job(request)
    await devices.close()
    original = second["result"]
    assert replay.final_mg == original["final_mg"]
    assert [s.reading_mg for s in replay.dispense_steps] == [s["reading_mg"] for s in original["dispense_steps"]]
    assert [a.p_fill for a in replay.scoop_attempts] == [a["p_fill"] for a in original["scoop_attempts"]]


async def test_depletion_across_jobs_asks_for_a_refill_and_the_refill_ends_it() -> None:
    """A container just above where the stroke stops finding powder runs dry within a few jobs."""
    daemon, store = await _daemon()
    sugar = LIBRARY.get("sugar")
    try:
        # Find, by refills, a container that one job can still scoop from but the stroke nearly misses.
        low_g, high_g = 0.5, SimStock(LAB).container_mass_g(sugar)
        for _ in range(8):  # to about 0.1 g, a few spoonfuls
            mid_g = (low_g + high_g) / 2
            daemon.refill("sugar", mid_g)
            await daemon.resume()
            job = await _run(daemon, store, target_mg=50.0)
            if job["outcome"] == "depleted":
                low_g = mid_g
            else:
                high_g = mid_g
        daemon.refill("sugar", high_g)
        await daemon.resume()
        jobs = []
        for _ in range(30):
            jobs.append(await _run(daemon, store, target_mg=50.0))
            if jobs[-1]["outcome"] == "depleted":
                break
        assert jobs[-1]["outcome"] == "depleted", [j["outcome"] for j in jobs]
        assert jobs[-1]["sim"]["container_mass_g"] < high_g  # earlier jobs took powder out
        assert daemon.snapshot()["held"]
        alerts = [e["data"] for e in store.events(jobs[-1]["id"]) if e["kind"] == "operator_alert"]
        asks = [a for a in alerts if a.get("alert") == "refill_needed"]
        assert asks and "powderbot refill --material sugar" in asks[0]["message"]
        assert daemon.containers()["sugar"] < high_g  # a depletion refills nothing by itself
        refilled = daemon.refill("sugar")
        assert refilled["container_mass_g"] == pytest.approx(SimStock(LAB).container_mass_g(sugar))
        await daemon.resume()
        assert (await _run(daemon, store))["outcome"] == "ok"
    finally:
        await daemon.stop()


async def test_refill_over_http_needs_the_token_and_names_bad_materials() -> None:
    daemon, _ = await _daemon()
    app = build_app(daemon, token="secret-token", max_body_bytes=65536, lag=LoopLagMonitor())
    client = TestClient(TestServer(app))
    await client.start_server()
    try:
        denied = await client.post("/refill", json={"material": "sugar"})
        assert denied.status == 401
        auth = {"Authorization": "Bearer secret-token"}
        ok = await client.post("/refill", json={"material": "salt", "mass_g": 12.5}, headers=auth)
        body = await ok.json()
        assert ok.status == 200 and body["material"] == "NaCl" and body["container_mass_g"] == 12.5
        assert daemon.containers()["NaCl"] == 12.5
        bad = await client.post("/refill", json={"material": "unobtainium"}, headers=auth)
        assert bad.status == 422 and (await bad.json())["field"] == "material"
        spec = await (await client.get("/openapi.json", headers=auth)).json()
        assert "/refill" in spec["paths"] and "RefillRequest" in spec["components"]["schemas"]
    finally:
        await client.close()
        await daemon.stop()

