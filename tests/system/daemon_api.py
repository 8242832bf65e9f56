"""Talking to a daemon subprocess (tests/lab_processes.py) over HTTP: its SSE stream read as events,
and the requests the daemon tests share. Every wait is a hang guard (`WAIT_S`), never a verdict.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import aiohttp

from tests.lab_processes import WAIT_S, DaemonProcess

FINISHED = {"done", "failed", "aborted", "cancelled", "interrupted"}


class EventStream:
    """The daemon's SSE stream, read as (kind, payload) pairs."""

    def __init__(self, response: aiohttp.ClientResponse) -> None:
        self.response = response

    async def next(self) -> tuple[str, dict[str, Any]]:
        kind, data = "message", ""
        while True:
            line = (await self.response.content.readline()).decode().rstrip("\n")
            if line.startswith("event:"):
                kind = line[6:].strip()
            elif line.startswith("data:"):
                data = line[5:].strip()
            elif not line and data:
                return kind, json.loads(data)

    async def until(self, predicate: Any, timeout_s: float = WAIT_S) -> list[tuple[str, dict[str, Any]]]:
        """Every event up to and including the first that satisfies `predicate(kind, payload)`."""
        seen: list[tuple[str, dict[str, Any]]] = []
        try:
            async with asyncio.timeout(timeout_s):
                while True:
                    kind, payload = await self.next()
                    seen.append((kind, payload))
                    if predicate(kind, payload):
                        return seen
        except TimeoutError:
            tail = [(k, p.get("data", p)) for k, p in seen[-8:]]
            raise TimeoutError(f"no such event in {timeout_s} s; {len(seen)} seen, the last: {tail}") from None


async def open_stream(http: aiohttp.ClientSession, d: DaemonProcess) -> EventStream:
    response = await http.get(f"{d.url}/events", headers=d.headers(), timeout=aiohttp.ClientTimeout(total=None))
    assert response.status == 200
    stream = EventStream(response)
    kind, _ = await stream.next()
    assert kind == "state"  # subscribed: nothing after this point can be missed
    return stream


def finished(job_id: str) -> Any:
    return lambda kind, p: kind == "job_status" and p["job_id"] == job_id and p["data"]["status"] in FINISHED


def in_dispense(kind: str, payload: dict[str, Any]) -> bool:
    return kind == "transition" and str(payload["data"].get("state", "")).startswith("execute_dispense")


async def submit(http: aiohttp.ClientSession, d: DaemonProcess, **body: Any) -> str:
    body = {"material": "NaCl", "target_mg": 15.0, **body}
    async with http.post(f"{d.url}/jobs", json=body, headers=d.headers()) as resp:
        assert resp.status == 201, await resp.text()
        job_id: str = (await resp.json())["id"]
        return job_id


async def get(http: aiohttp.ClientSession, d: DaemonProcess, path: str) -> Any:
    async with http.get(f"{d.url}{path}", headers=d.headers()) as resp:
        assert resp.status == 200, await resp.text()
        return await resp.json()


async def post(http: aiohttp.ClientSession, d: DaemonProcess, path: str, **kwargs: Any) -> tuple[int, Any]:
    async with http.post(f"{d.url}{path}", headers=d.headers(), **kwargs) as resp:
        return resp.status, await resp.json()




async def crash_and_restart(http: aiohttp.ClientSession, d: DaemonProcess, stream: EventStream) -> EventStream:
    """SIGKILL the daemon (a crash: no cleanup), start it again on the same store, and subscribe anew."""
    d.kill()
    stream.response.close()
    d.start()
    return await open_stream(http, d)
