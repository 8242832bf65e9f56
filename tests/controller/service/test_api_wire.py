"""The one wire model: the OpenAPI document states exactly the limits the daemon enforces (its
lab's powders, target range and rack, the page sizes), the answers are the wire shapes, and the
clients check what they get (the blocking one being the async one run on its own loop)."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import jsonschema_rs
import pytest
from aiohttp import web
from aiohttp.test_utils import TestClient, TestServer

from powderbot.controller.lab.config import load_lab
from powderbot.controller.service import wire
from powderbot.controller.service.api import build_app, openapi
from powderbot.controller.service.client import AsyncClient, Client, DaemonError, DaemonUnavailable
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.loop_lag import LoopLagMonitor
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.materials import builtin_library
from tests.controller.cell import ScriptedPolicy

LAB = load_lab()
LIBRARY = builtin_library()
Api = tuple[TestClient[Any, Any], Daemon, dict[str, Any]]


@pytest.fixture
async def api() -> AsyncIterator[Api]:
    daemon = Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start(take_jobs=False)  # jobs are queued, none runs: these are the API's answers
    client = TestClient(TestServer(build_app(daemon, token=None, max_body_bytes=65536, lag=LoopLagMonitor())))
    await client.start_server()
    try:
        spec = await (await client.get("/openapi.json")).json()
        yield client, daemon, spec
    finally:
        await client.close()
        await daemon.stop()
        daemon.store.close()


def _valid(spec: dict[str, Any], name: str, value: Any) -> bool:
    schema = {"$ref": f"#/components/schemas/{name}", "components": spec["components"]}
    return jsonschema_rs.Draft202012Validator(schema).is_valid(value)


async def _post(client: TestClient[Any, Any], body: dict[str, Any]) -> tuple[int, dict[str, Any]]:
    response = await client.post("/jobs", json=body)
    return response.status, await response.json()


async def test_the_document_names_the_labs_powders_and_the_daemon_takes_exactly_those(api: Api) -> None:
    client, _, spec = api
    enum = spec["components"]["schemas"]["JobSubmission"]["properties"]["material"]["enum"]
    keys = {key for m in LIBRARY.materials for key in (m.name, *m.aliases)}
    assert set(enum) == keys
    for name in ("flour", "salt"):  # a name and an alias
        assert name in enum and (await _post(client, {"material": name, "target_mg": 15.0}))[0] == 201
    status, problem = await _post(client, {"material": "plutonium", "target_mg": 15.0})
    assert "plutonium" not in enum and status == 422 and problem["field"] == "material"


async def test_the_documents_target_range_is_the_labs_and_its_edges_are_the_servers(api: Api) -> None:
    client, _, spec = api
    lo, hi = LAB.dispense.target_min_mg, LAB.dispense.target_max_mg
    target = spec["components"]["schemas"]["JobSubmission"]["properties"]["target_mg"]
    assert (target["minimum"], target["maximum"]) == (lo, hi)
    for mg, accepted in ((lo, True), (hi, True), (lo - 0.01, False), (hi + 0.01, False)):
        body = {"material": "flour", "target_mg": mg}
        status, problem = await _post(client, body)
        assert _valid(spec, "JobSubmission", body) is accepted
        assert (status == 201) is accepted, (mg, problem)
        if not accepted:
            assert problem["field"] == "target_mg"


async def test_the_documents_rack_is_the_labs(api: Api) -> None:
    client, _, spec = api
    rack = len(LAB.locations.vials)
    assert spec["components"]["schemas"]["BatchSubmission"]["properties"]["vials"]["maxItems"] == rack
    vial = spec["components"]["schemas"]["VialSubmission"]["properties"]["target_mg"]
    assert vial["maximum"] == LAB.dispense.target_max_mg
    full = {"material": "sugar", "vials": [{"target_mg": 10.0}] * rack}
    assert _valid(spec, "BatchSubmission", full) and (await _post(client, full))[0] == 201
    over = {"material": "sugar", "vials": [{"target_mg": 10.0}] * (rack + 1)}
    status, problem = await _post(client, over)
    assert not _valid(spec, "BatchSubmission", over) and status == 422 and problem["field"] == "vials"


async def test_the_page_sizes_the_document_states_are_the_ones_enforced(api: Api) -> None:
    client, _, spec = api
    params = {p["name"]: p["schema"] for p in spec["paths"]["/jobs"]["get"]["parameters"]}
    top = params["limit"]["maximum"]
    assert (await client.get("/jobs", params={"limit": str(top)})).status == 200
    refused = await client.get("/jobs", params={"limit": str(top + 1)})
    assert refused.status == 422 and (await refused.json())["field"] == "limit"
    events = {p["name"]: p["schema"] for p in spec["paths"]["/jobs/{id}/events"]["get"]["parameters"]}
    assert (events["after"]["maximum"], events["limit"]["maximum"]) == (2**62, 100_000)


async def test_a_document_without_a_lab_states_the_shapes_alone() -> None:
    material = openapi()["components"]["schemas"]["JobSubmission"]["properties"]["material"]
    assert "enum" not in material and material["type"] == "string"


async def test_every_answer_is_its_wire_shape(api: Api) -> None:
    client, daemon, spec = api
    created = await (await client.post("/jobs", json={"material": "NaCl", "target_mg": 12.0, "seed": 3})).json()
    job_id = created["id"]
    answers = {
        "JobCreated": created,
        "Job": await (await client.get(f"/jobs/{job_id}")).json(),
        "JobPage": await (await client.get("/jobs")).json(),
        "JobEvents": await (await client.get(f"/jobs/{job_id}/events")).json(),
        "State": await (await client.get("/state")).json(),
        "Metrics": await (await client.get("/metrics")).json(),
    }
    for name, value in answers.items():
        kind = getattr(wire, name)
        assert wire.check(kind, value) == value, name  # the typed shape keeps every field as sent
        assert _valid(spec, name, value), name
    assert daemon.job(job_id) == answers["Job"]
    with pytest.raises(wire.WireError, match="status"):
        wire.check(wire.Job, {**answers["Job"], "status": "lost"})
    with pytest.raises(wire.WireError, match="surprise"):
        wire.check(wire.State, {**answers["State"], "surprise": 1})


# --- the clients check what they get ---------------------------------------------------------------
@pytest.fixture
async def liar() -> AsyncIterator[str]:
    """A server that answers GET /state with something that is not a State."""

    async def state(request: web.Request) -> web.Response:
        return web.json_response({"state": "idle", "held": "no"})

    app = web.Application()
    app.router.add_get("/state", state)
    server = TestServer(app)
    await server.start_server()
    try:
        yield str(server.make_url("")).rstrip("/")
    finally:
        await server.close()


async def test_an_answer_that_is_not_its_shape_is_refused_by_name(liar: str) -> None:
    async with AsyncClient(liar) as client:
        with pytest.raises(DaemonUnavailable, match="GET /state: .*not a State: .*held"):
            await client.state()
    with pytest.raises(DaemonUnavailable, match="not a State"):
        await asyncio.to_thread(Client(liar).state)


async def test_the_blocking_client_works_from_a_thread_whose_event_loop_is_running(api: Api) -> None:
    client, _, _ = api
    url = str(client.make_url("")).rstrip("/")

    def from_a_coroutine() -> tuple[str, int]:
        async def inside() -> tuple[str, int]:  # blocks this loop, as any blocking call would
            sync = Client(url)
            with pytest.raises(DaemonError) as refused:
                sync.job("nope")
            return sync.state()["state"], refused.value.status

        return asyncio.run(inside())

    assert await asyncio.to_thread(from_a_coroutine) == ("idle", 404)
