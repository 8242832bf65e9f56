"""No input or store state makes the API answer 500, and no client holds the server: deep JSON,
seqs past SQLite's integers, unknown fields, a store that cannot be used (409 with the reason, and
a hold), a damaged queued request, a huge Content-Length (413 unread), too many connections, and a
request head that never ends."""

from __future__ import annotations

import asyncio
import sqlite3
from collections.abc import AsyncIterator
from typing import Any

import pytest
from aiohttp import web
from aiohttp.test_utils import TestClient, TestServer

from powderbot.controller.lab.config import load_lab
from powderbot.controller.results import JobRequest
from powderbot.controller.service.api import GUARD, build_app, encode_cursor
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.limits import GuardedRunner
from powderbot.controller.service.loop_lag import LoopLagMonitor
from powderbot.controller.service.store import JobStore
from powderbot.controller.service.wire import Job
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.materials import builtin_library
from tests.controller.cell import ScriptedPolicy
from tests.controller.service.bay import job_status

LAB = load_lab()
LIBRARY = builtin_library()
BIG = 2**63


@pytest.fixture
async def api() -> AsyncIterator[tuple[TestClient[Any, Any], Daemon]]:
    daemon = Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start(take_jobs=False)  # nothing runs: these are the API's answers
    client = TestClient(TestServer(build_app(daemon, token=None, max_body_bytes=65536, lag=LoopLagMonitor())))
    await client.start_server()
    try:
        yield client, daemon
    finally:
        await client.close()
        await daemon.stop()
        daemon.store.close()


async def test_deeply_nested_json_is_a_400_not_a_500(api: tuple[TestClient[Any, Any], Daemon]) -> None:
    client, _ = api
    headers = {"Content-Type": "application/json"}
    for body in ("[" * 5000, '{"material": ' + "[" * 40 + "]" * 40 + "}"):
        response = await client.post("/jobs", data=body, headers=headers)
        assert response.status == 400 and "nested deeper than 32 levels" in (await response.json())["detail"]


async def test_seqs_past_sqlites_integers_are_refused_by_name(api: tuple[TestClient[Any, Any], Daemon]) -> None:
    client, _ = api
    cursor = encode_cursor(BIG, "asc", None)
    response = await client.get("/jobs", params={"cursor": cursor})
    assert response.status == 422 and (await response.json())["field"] == "cursor"
    for query, headers in (({"after": str(BIG)}, {}), ({}, {"Last-Event-ID": str(BIG)})):
        response = await client.get("/events", params=query, headers=headers)
        assert response.status == 422
        assert str(2**63 - 1) in (await response.json())["detail"]


async def test_resume_refuses_unknown_fields(api: tuple[TestClient[Any, Any], Daemon]) -> None:
    client, _ = api
    response = await client.post("/resume", json={"x": 1})
    assert response.status == 422 and (await response.json())["field"] == "x"
    assert (await client.post("/resume", json={})).status == 200


async def test_a_store_that_cannot_be_read_is_a_409_with_the_reason_and_holds_the_cell(
    api: tuple[TestClient[Any, Any], Daemon], monkeypatch: pytest.MonkeyPatch
) -> None:
    client, daemon = api

    def malformed(*args: Any, **kwargs: Any) -> None:
        raise sqlite3.DatabaseError("database disk image is malformed")

    monkeypatch.setattr(daemon.store, "get", malformed)
    response = await client.get("/jobs/abc")
    detail = (await response.json())["detail"]
    assert response.status == 409 and "database disk image is malformed" in detail and "then resume" in detail
    async with asyncio.timeout(60):
        while True:
            if daemon.cell.state == "held":
                break
            await asyncio.sleep(0)
    assert "malformed" in daemon.cell.held_reason
    submitted = await client.post("/jobs", json={"material": "sugar", "target_mg": 15})
    assert submitted.status == 409
    monkeypatch.undo()  # the damage repaired: resume clears it, no restart
    assert (await client.post("/resume", json={})).status == 200
    assert daemon.store.failure is None and daemon.cell.state == "idle"


async def test_a_huge_content_length_is_413_before_the_body_is_read(api: tuple[TestClient[Any, Any], Daemon]) -> None:
    client, _ = api
    host, port = client.server.host, client.server.port
    reader, writer = await asyncio.open_connection(host, port)
    writer.write(
        f"POST /jobs HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {10**12}\r\n\r\n{{".encode()
    )
    await writer.drain()
    async with asyncio.timeout(60):  # a hang guard only: the answer comes without the body
        answer = await reader.read()
    writer.close()
    assert answer.startswith(b"HTTP/1.1 413") and b"request body too large" in answer


def test_a_damaged_queued_request_fails_that_job_and_the_daemon_starts(tmp_path: Any) -> None:
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    store.add(JobRequest("sugar", 15.0, id="bad"))
    store.close()
    raw = sqlite3.connect(path)
    raw.execute("UPDATE jobs SET request = CAST(X'7B226D6174657269616C223A2022FF227D' AS TEXT) WHERE id = 'bad'")
    raw.commit()
    raw.close()

    async def start() -> Job | dict[str, Any]:
        store = JobStore(path)
        daemon = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
        await daemon.start()
        try:
            async with asyncio.timeout(60):
                while True:
                    if job_status(store, "bad") not in ("queued", "running"):
                        break
                    await asyncio.sleep(0.01)
            return store.get("bad") or {}
        finally:
            await daemon.stop()
            store.close()

    job = asyncio.run(start())
    assert job["status"] == "failed" and job["note"] is not None
    assert job["note"].startswith("the stored request cannot be read")


async def _guarded(daemon: Daemon, **limits: Any) -> tuple[GuardedRunner, str, int]:
    app = build_app(daemon, token=None, max_body_bytes=65536, lag=LoopLagMonitor())
    runner = GuardedRunner(app, access_log=None, handle_signals=False, **limits)
    await runner.setup()
    await web.TCPSite(runner, "127.0.0.1", 0).start()
    host, port = runner.addresses[0][:2]
    app[GUARD].bind(host, port)
    return runner, host, port


async def test_connections_past_the_limit_are_closed_and_the_rest_are_served() -> None:
    daemon = Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start(take_jobs=False)
    runner, host, port = await _guarded(daemon, max_connections=2, head_timeout_s=600)
    try:
        held = [await asyncio.open_connection(host, port) for _ in range(2)]
        await asyncio.sleep(0)
        reader, writer = await asyncio.open_connection(host, port)
        async with asyncio.timeout(60):
            assert await reader.read() == b""  # closed at once, unanswered
        writer.close()
        first_reader, first_writer = held[0]
        first_writer.write(f"GET /state HTTP/1.1\r\nHost: {host}:{port}\r\nConnection: close\r\n\r\n".encode())
        async with asyncio.timeout(60):
            assert (await first_reader.read()).startswith(b"HTTP/1.1 200")
        for _, w in held:
            w.close()
    finally:
        await runner.cleanup()
        await daemon.stop()
        daemon.store.close()


async def test_a_request_head_that_never_ends_is_closed() -> None:
    daemon = Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start(take_jobs=False)
    runner, host, port = await _guarded(daemon, head_timeout_s=0.2)
    try:
        reader, writer = await asyncio.open_connection(host, port)
        writer.write(f"GET /state HTTP/1.1\r\nHost: {host}:{port}\r\nX-Slow: ".encode())  # and nothing more
        await writer.drain()
        async with asyncio.timeout(60):
            assert await reader.read() == b""
        writer.close()
    finally:
        await runner.cleanup()
        await daemon.stop()
        daemon.store.close()
