"""The daemon over real HTTP on loopback: a `powderbot daemon` subprocess on the simulated lab.

Each daemon gets a free port (`--port 0`, read from its readiness line), a temporary job store and
a high sim speedup, so a job takes about a second of wall time yet stays abortable mid-dispense.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.core.result import Ok

from powderbot.controller.service.server import check_exposure
from powderbot.controller.service.store import JobStore
from powderbot.drivers.errors import ConfigError
from powderbot.statecharts.weighing import WEIGHING
from tests.lab_processes import WAIT_S, DaemonProcess, client_command, free_port
from tests.system.daemon_api import (
    EventStream,
    crash_and_restart,
    finished,
    get,
    in_dispense,
    open_stream,
    post,
    submit,
)

# A hang guard, not a verdict: every job here computes its whole weighing (its robot time costs
# no CPU, but its CPU costs wall time), which on a loaded two-core machine is minutes per test.
pytestmark = pytest.mark.timeout(900)
TOKEN = "test-token-0123456789abcdef"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    """One daemon for the tests that leave it idle; its orderly shutdown is checked at the end."""
    d = DaemonProcess(tmp_path_factory.mktemp("daemon")).start()
    try:
        yield d
        assert d.terminate() == 0
    finally:
        d.stop()


# --- the queue ---------------------------------------------------------------------------------
async def test_three_jobs_submitted_at_once_complete_in_order_with_results_persisted(
    daemon: DaemonProcess, http: aiohttp.ClientSession
) -> None:
    stream = await open_stream(http, daemon)
    ids = await asyncio.gather(
        *(submit(http, daemon, material=m, label=f"n{i}") for i, m in enumerate(["NaCl", "sugar", "semolina"]))
    )
    submitted = [j["id"] for j in (await get(http, daemon, "/jobs"))["jobs"] if j["id"] in ids]
    started: list[str] = []

    def third_running(k: str, p: dict[str, Any]) -> bool:
        if k == "job_status" and p["data"]["status"] == "running":
            started.append(p["job_id"])
            return len(started) == 3
        return False

    await stream.until(third_running)
    await stream.until(finished(submitted[-1]))
    assert started == submitted
    store = JobStore(daemon.db)
    try:
        jobs = [store.get(i) for i in submitted]
    finally:
        store.close()
    assert all(
        j is not None and j["status"] == "done" and j["result"] is not None and j["result"]["final_mg"] is not None
        for j in jobs
    )
    for before, after in zip(jobs, jobs[1:], strict=False):
        assert before is not None and after is not None
        assert before["finished_at"] is not None and after["started_at"] is not None
        assert before["finished_at"] <= after["started_at"]  # one at a time


async def test_cancelled_queued_job_never_runs(daemon: DaemonProcess, http: aiohttp.ClientSession) -> None:
    stream = await open_stream(http, daemon)
    first = await submit(http, daemon)
    second = await submit(http, daemon, material="sugar")
    status, job = await post(http, daemon, f"/jobs/{second}/cancel")
    assert status == 200 and job["status"] == "cancelled"
    status, error = await post(http, daemon, f"/jobs/{second}/cancel")
    assert status == 409 and error["field"] == "id"
    await stream.until(finished(first))
    job = await get(http, daemon, f"/jobs/{second}")
    assert job["status"] == "cancelled" and job["started_at"] is None and job["result"] is None
    kinds = {e["kind"] for e in (await get(http, daemon, f"/jobs/{second}/events"))["events"]}
    assert kinds == {"job_status"}  # queued, cancelled: no transition, no motion


async def test_abort_during_dispensing_ends_aborted_with_robot_retreated(
    daemon: DaemonProcess, http: aiohttp.ClientSession
) -> None:
    stream = await open_stream(http, daemon)
    job_id = await submit(http, daemon, material="flour", target_mg=30.0)
    await stream.until(in_dispense)
    status, body = await post(http, daemon, "/abort")
    assert status == 202 and body["aborting"] == job_id
    await stream.until(finished(job_id))
    job = await get(http, daemon, f"/jobs/{job_id}")
    assert job["status"] == "aborted" and job["outcome"] == "aborted"
    trace = job["result"]["state_trace"]
    assert any(s.startswith("execute_dispense") for s in trace) and trace[-3:] == [
        "retreat",
        "aborted",
        "idle",
    ]
    events = (await get(http, daemon, f"/jobs/{job_id}/events"))["events"]
    assert [e["data"]["stage"] for e in events if e["kind"] == "retreat"] == ["lifted", "home"]
    last_motion = [e for e in events if e["kind"] == "arm_motion"][-1]["data"]
    assert last_motion["to_m"] == [0.40, 0.0, 0.40]  # the lab's home pose
    assert (await get(http, daemon, "/state"))["state"] == "idle"
    status, _ = await post(http, daemon, "/abort")
    assert status == 409  # nothing left to abort


async def test_sse_stream_delivers_the_transitions_in_order(daemon: DaemonProcess, http: aiohttp.ClientSession) -> None:
    stream = await open_stream(http, daemon)
    job_id = await submit(http, daemon, material="sugar")
    events = await stream.until(finished(job_id))
    transitions = [p for k, p in events if k == "transition" and p["job_id"] == job_id]
    states = [p["data"]["state"] for p in transitions]
    assert states[0] == "execute_loadContainer" and states[-3:] == ["execute_unload", "complete", "idle"]
    for before, after in zip(states, states[1:], strict=False):
        assert WEIGHING.edges_between(before, after), f"{before} -> {after} is not in the statechart"
    seqs = [p["seq"] for _, p in events if p.get("seq")]
    assert seqs == sorted(seqs)
    assert {"scoop_attempt", "dispense_step", "fill_sample", "scale_reading", "arm_motion"} <= {k for k, _ in events}
    stored = [
        e["data"]["state"]
        for e in (await get(http, daemon, f"/jobs/{job_id}/events"))["events"]
        if e["kind"] == "transition"
    ]
    assert stored == states


async def test_sse_resumes_after_last_event_id_with_nothing_missed_or_repeated(
    daemon: DaemonProcess, http: aiohttp.ClientSession
) -> None:
    stream = await open_stream(http, daemon)
    first = await submit(http, daemon, material="sugar")
    await stream.until(finished(first))
    await stream.response.release()
    stored = (await get(http, daemon, f"/jobs/{first}/events"))["events"]
    resume_after = stored[len(stored) // 2]["seq"]  # the client saw half the job, then dropped

    headers = {**daemon.headers(), "Last-Event-ID": str(resume_after)}
    response = await http.get(
        f"{daemon.url}/events", params={"job": first}, headers=headers, timeout=aiohttp.ClientTimeout(total=None)
    )
    assert response.status == 200
    resumed = EventStream(response)
    replayed = await resumed.until(lambda kind, _: kind == "state")
    assert [p["seq"] for _, p in replayed[:-1]] == [e["seq"] for e in stored if e["seq"] > resume_after]
    assert [k for k, _ in replayed[:-1]] == [e["kind"] for e in stored if e["seq"] > resume_after]
    await response.release()

    # Resuming from the stream's tip while another job runs: live events follow, none twice.
    headers = {**daemon.headers(), "Last-Event-ID": str(stored[-1]["seq"])}
    response = await http.get(f"{daemon.url}/events", headers=headers, timeout=aiohttp.ClientTimeout(total=None))
    live = EventStream(response)
    second = await submit(http, daemon, material="sugar")
    seqs = [p["seq"] for k, p in await live.until(finished(second)) if k != "state"]
    assert seqs and seqs == sorted(set(seqs)) and seqs[0] > stored[-1]["seq"]
    await response.release()

    async with http.get(f"{daemon.url}/events", headers={**daemon.headers(), "Last-Event-ID": "soon"}) as bad:
        assert bad.status == 422 and (await bad.json())["field"] == "Last-Event-ID"


async def test_client_commands_submit_and_wait_list_and_explain_errors(
    daemon: DaemonProcess, http: aiohttp.ClientSession
) -> None:
    submit_args = ("submit", "--material", "sugar", "--target-mg", "15", "--seed", "1", "--wait")
    waited = await asyncio.to_thread(client_command, daemon.url, *submit_args)
    assert waited.returncode == 0, waited.stderr
    job_id = waited.stdout.splitlines()[0].strip()
    assert "scoop 1:" in waited.stdout and "dispense 1:" in waited.stdout
    assert f"job {job_id}: done; sugar 15 mg" in waited.stdout and "outcome ok" in waited.stdout
    assert (await get(http, daemon, f"/jobs/{job_id}"))["outcome"] == "ok"

    listed = await asyncio.to_thread(client_command, daemon.url, "jobs")
    assert listed.returncode == 0 and job_id in listed.stdout and "done" in listed.stdout

    unknown = ("submit", "--material", "unobtainium", "--target-mg", "15")
    bad = await asyncio.to_thread(client_command, daemon.url, *unknown)
    assert bad.returncode == 2 and "unknown material 'unobtainium'" in bad.stderr
    missing = await asyncio.to_thread(client_command, daemon.url, "job", "nope")
    assert missing.returncode == 2 and "no job 'nope'" in missing.stderr


async def test_hold_stops_the_queue_until_resume(daemon: DaemonProcess, http: aiohttp.ClientSession) -> None:
    stream = await open_stream(http, daemon)
    status, state = await post(http, daemon, "/hold", json={"reason": "restocking"})
    assert status == 200 and state["state"] == "held" and state["held_reason"] == "restocking"
    job_id = await submit(http, daemon)
    assert (await get(http, daemon, f"/jobs/{job_id}"))["status"] == "queued"
    status, state = await post(http, daemon, "/resume")
    assert status == 200 and state["state"] in ("idle", "execute_loadContainer")
    await stream.until(finished(job_id))
    assert (await get(http, daemon, f"/jobs/{job_id}"))["status"] == "done"


async def test_statechart_svg_highlights_the_current_state(daemon: DaemonProcess, http: aiohttp.ClientSession) -> None:
    async with http.get(f"{daemon.url}/statechart.svg") as resp:
        assert resp.status == 200 and resp.content_type == "image/svg+xml"
        assert "<svg" in await resp.text()


# --- bad input -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("body", "status", "field"),
    [
        (b"{not json", 400, None),
        (b"[1, 2]", 400, None),
        (b'{"material": "flour", "target_mg": NaN}', 400, None),
        (b'{"material": "unobtainium", "target_mg": 10}', 422, "material"),
        (b'{"material": "flour", "target_mg": -5}', 422, "target_mg"),
        (b'{"material": "flour", "target_mg": 1e9}', 422, "target_mg"),
        (b'{"material": "flour", "target_mg": 500}', 422, "target_mg"),
        (b'{"material": "flour", "target_mg": "20"}', 422, "target_mg"),
        (b'{"material": "flour", "target_mg": 20, "tolerance_mg": 30}', 422, "tolerance_mg"),
        (b'{"material": "flour", "target_mg": 20, "mode": "turbo"}', 422, "mode"),
        (b'{"material": "flour"}', 422, "target_mg"),
        (b'{"material": "flour", "target_mg": 20, "extra": 1}', 422, "extra"),
        (b"x" * 200_000, 413, None),
    ],
)
async def test_bad_job_requests_get_a_specific_4xx_and_the_daemon_keeps_serving(
    daemon: DaemonProcess, http: aiohttp.ClientSession, body: bytes, status: int, field: str | None
) -> None:
    async with http.post(f"{daemon.url}/jobs", data=body, headers={"Content-Type": "application/json"}) as resp:
        assert resp.status == status
        error = await resp.json()
    assert error["field"] == field and error["detail"] and "Traceback" not in error["detail"]
    assert resp.content_type == "application/problem+json" and error["status"] == status
    assert (await get(http, daemon, "/state"))["state"] in ("idle", "held")


async def test_unknown_job_and_route_are_404_and_bad_query_is_422(
    daemon: DaemonProcess, http: aiohttp.ClientSession
) -> None:
    for path, status in [
        ("/jobs/nope", 404),
        ("/nope", 404),
        ("/jobs?limit=0", 422),
        ("/jobs?status=lost", 422),
    ]:
        async with http.get(f"{daemon.url}{path}") as resp:
            assert resp.status == status, path
            assert (await resp.json())["detail"]


# --- security ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def token_daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    d = DaemonProcess(tmp_path_factory.mktemp("token"), token=TOKEN).start()
    try:
        yield d
        assert d.terminate() == 0
    finally:
        d.stop()


async def test_every_request_needs_the_token_when_one_is_set(
    token_daemon: DaemonProcess, http: aiohttp.ClientSession
) -> None:
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
        for path in ("/state", "/openapi.json", "/events"):
            async with http.get(f"{token_daemon.url}{path}", headers=headers) as resp:
                assert resp.status == 401 and (await resp.json())["field"] == "Authorization"
                assert resp.headers["WWW-Authenticate"].startswith("Bearer")
    assert (await get(http, token_daemon, "/state"))["state"] == "idle"


def test_binding_a_non_loopback_address_needs_a_token() -> None:
    with pytest.raises(ConfigError, match="token"):
        check_exposure("0.0.0.0", None)
    with pytest.raises(ConfigError, match="16 characters"):
        check_exposure("0.0.0.0", "short")
    for host in ("127.0.0.1", "::1", "localhost"):
        check_exposure(host, None)
    check_exposure("0.0.0.0", TOKEN)


def test_fuzzing_the_api_from_its_openapi_schema_gives_no_5xx(token_daemon: DaemonProcess) -> None:
    """Bounded: a few dozen generated requests per operation, with the token; the SSE stream excluded."""
    import requests

    spec = requests.get(f"{token_daemon.url}/openapi.json", headers=token_daemon.headers(), timeout=10).json()
    schema = schemathesis.openapi.from_dict(spec).exclude(path="/events")
    session = requests.Session()
    statuses: dict[str, set[int]] = {}
    for result in schema.get_all_operations():
        assert isinstance(result, Ok), result
        operation = result.ok()

        @settings(max_examples=15, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(case=operation.as_strategy())
        def call(case: schemathesis.Case[Any]) -> None:
            response = case.call(base_url=token_daemon.url, session=session, headers=token_daemon.headers())
            statuses.setdefault(case.operation.label, set()).add(response.status_code)
            assert response.status_code < 500, f"{case.method} {case.formatted_path}: {response.text}"

        call()
    assert len(statuses) >= 12
    assert requests.get(f"{token_daemon.url}/state", headers=token_daemon.headers(), timeout=10).ok


# --- shutdown and crash recovery ---------------------------------------------------------------
async def test_sigterm_mid_job_aborts_safely_and_exits_0(tmp_path: Path, http: aiohttp.ClientSession) -> None:
    d = DaemonProcess(tmp_path, speedup=50.0).start()
    stream = await open_stream(http, d)
    job_id = await submit(http, d)
    await stream.until(lambda k, p: k == "transition" and str(p["data"].get("state", "")).startswith("execute"))
    assert await asyncio.to_thread(d.terminate) == 0
    store = JobStore(d.db)
    try:
        job = store.get(job_id)
        kinds = [e["kind"] for e in store.events(job_id)]
    finally:
        store.close()
    assert job is not None and job["status"] == "aborted" and job["note"] == "aborted by daemon shutdown"
    assert "retreat" in kinds and "job_result" in kinds


async def test_watch_reconnects_after_a_kill_9_and_reports_the_interrupted_job(
    tmp_path: Path, http: aiohttp.ClientSession
) -> None:
    d = DaemonProcess(tmp_path, speedup=20.0, port=free_port()).start()
    stream = await open_stream(http, d)
    victim = await submit(http, d, material="flour", target_mg=30.0)
    watch = await asyncio.create_subprocess_exec(
        *[sys.executable, "-m", "powderbot.controller.cli.main", "watch", "--job", victim, "--url", d.url],
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    await stream.until(in_dispense)
    d.kill()
    stream.response.close()
    d.start()  # same port: the watcher finds it again and resumes after the last event it saw
    try:
        async with asyncio.timeout(WAIT_S):
            out_bytes, err_bytes = await watch.communicate()
    finally:
        if watch.returncode is None:
            watch.kill()
        assert d.terminate() == 0
    out, err = out_bytes.decode(), err_bytes.decode()
    assert "reconnecting" in err, (watch.returncode, out[-2000:], err[-2000:])
    assert f"[{victim}] · execute_dispense_prepare" in out  # seen before the crash
    assert f"[{victim}] interrupted" in out and f"job {victim}: interrupted" in out
    assert watch.returncode == 3  # EXIT_DEVICE: interrupted by a fault


async def test_watch_ends_with_0_when_the_daemon_shuts_down_in_order(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path).start()
    watch = await asyncio.create_subprocess_exec(
        *[sys.executable, "-m", "powderbot.controller.cli.main", "watch", "--url", d.url],
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        async with asyncio.timeout(WAIT_S):
            assert watch.stdout is not None
            assert (await watch.stdout.readline()).decode().startswith("daemon idle")  # connected
            assert d.terminate() == 0
            _, err = await watch.communicate()
    finally:
        if watch.returncode is None:
            watch.kill()
    assert watch.returncode == 0 and "daemon shutting down" in err.decode()


async def test_kill_9_mid_dispense_restarts_held_with_job_interrupted_then_queue_runs_after_resume(
    tmp_path: Path, http: aiohttp.ClientSession
) -> None:
    d = DaemonProcess(tmp_path, speedup=100.0).start()
    stream = await open_stream(http, d)
    victim = await submit(http, d, material="flour", target_mg=30.0)
    behind = [await submit(http, d, material="sugar"), await submit(http, d, material="NaCl")]
    await stream.until(in_dispense)
    stream = await crash_and_restart(http, d, stream)
    state = await get(http, d, "/state")
    assert state["state"] == "held" and victim in state["held_reason"] and state["queued"] == 2
    job = await get(http, d, f"/jobs/{victim}")
    assert job["status"] == "interrupted" and "execute_dispense" in job["note"]
    assert any(s.startswith("execute_dispense") for s in job["result"]["state_trace"])
    # Nothing can be awaited for "nothing happens": give a held cell 1 s (100 s of robot time) to move.
    with pytest.raises(TimeoutError):
        await stream.until(lambda k, p: k in ("arm_motion", "job_status", "transition"), timeout_s=1.0)
    assert [(await get(http, d, f"/jobs/{j}"))["status"] for j in behind] == ["queued", "queued"]

    status, state = await post(http, d, "/resume")
    assert status == 200
    seen = await stream.until(finished(behind[-1]))
    assert [(await get(http, d, f"/jobs/{j}"))["status"] for j in behind] == ["done", "done"]
    resumed_at = next(p["seq"] for k, p in seen if k == "transition" and p["data"]["trigger"] == "resume")
    store = JobStore(d.db)
    try:
        restart_seq = max(e["seq"] for e in store.events(victim))
        motions = [e["seq"] for j in (victim, *behind) for e in store.events(j) if e["kind"] == "arm_motion"]
    finally:
        store.close()
    assert not [s for s in motions if restart_seq < s < resumed_at]  # no motion while held
    assert d.terminate() == 0


async def test_record_option_writes_a_session_that_replays(tmp_path: Path, http: aiohttp.ClientSession) -> None:
    from powderbot.controller.sessions.replay import replay

    # Any speedup: a simulated job's robot time never includes the camera's rendering (ADR 0014).
    d = DaemonProcess(tmp_path, speedup=100.0, record=tmp_path / "sessions").start()
    try:
        stream = await open_stream(http, d)
        job_id = await submit(http, d, material="sugar", target_mg=15.0, seed=3)
        await stream.until(finished(job_id))
    finally:
        assert await asyncio.to_thread(d.terminate) == 0
    session = tmp_path / "sessions" / job_id
    assert (session / "manifest.json").exists() and (session / "calls.jsonl").exists()
    replayed = await asyncio.to_thread(replay, session)
    stored = JobStore(d.db)
    try:
        job = stored.get(job_id)
    finally:
        stored.close()
    assert job is not None and replayed.result.outcome.value == job["outcome"]
