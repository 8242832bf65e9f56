"""Batch jobs through the daemon over real HTTP (issue 18): a `powderbot daemon` subprocess on the
simulated lab doses one powder into several vials of the rack as one job, records one result per
vial, and leaves what a depletion or a crash stopped it short of queued as one remainder job that
doses the rack positions left; an abort ends the whole batch; a bad batch is a 422 naming the field.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import jsonschema_rs
import pytest

from powderbot.controller.lab.config import load_lab
from tests.lab_processes import DaemonProcess
from tests.system.daemon_api import EventStream, crash_and_restart, finished, get, in_dispense, open_stream, post

LAB = load_lab()
RACK = [(v.x_m, v.y_m) for v in LAB.locations.vials]


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    d = DaemonProcess(tmp_path_factory.mktemp("batch"), speedup=50.0).start()
    try:
        yield d
        assert d.terminate() == 0
    finally:
        d.stop()


async def submit_batch(http: aiohttp.ClientSession, d: DaemonProcess, **body: Any) -> str:
    async with http.post(f"{d.url}/jobs", json=body, headers=d.headers()) as resp:
        assert resp.status == 201, await resp.text()
        job_id: str = (await resp.json())["id"]
        return job_id


async def events(http: aiohttp.ClientSession, d: DaemonProcess, job_id: str) -> list[dict[str, Any]]:
    listed: list[dict[str, Any]] = (await get(http, d, f"/jobs/{job_id}/events"))["events"]
    return listed


def vial_started(vial: int) -> Any:
    """The controller's `job_started` for that vial of a batch (the first vial's carries no index)."""
    return lambda kind, p: kind == "job_started" and p["data"].get("vial", 0) == vial


def transfer_targets(job_events: list[dict[str, Any]]) -> list[tuple[float, float]]:
    """The rack positions the arm took the spatula to, in order: (x, y) of each transfer's end
    (a top-up returns to the same vial: counted once)."""
    targets: list[tuple[float, float]] = []
    after_transfer = False
    for event in job_events:
        if event["kind"] == "transition":
            after_transfer = event["data"].get("state") == "execute_transfer"
        elif event["kind"] == "arm_motion" and after_transfer and event["data"].get("motion") == "path":
            x, y, _ = event["data"]["to_m"]
            if not targets or targets[-1] != (round(x, 4), round(y, 4)):
                targets.append((round(x, 4), round(y, 4)))
            after_transfer = False
    return targets


# --- a batch that runs to its end ----------------------------------------------------------------
async def test_a_batch_doses_each_vial_in_one_trip_and_records_one_result_per_vial(
    daemon: DaemonProcess, http: aiohttp.ClientSession
) -> None:
    stream = await open_stream(http, daemon)
    vials = [{"target_mg": 15.0}, {"target_mg": 20.0, "tolerance_mg": 1.0}, {"target_mg": 12.0}]
    job_id = await submit_batch(http, daemon, material="sugar", vials=vials, seed=3, label="rack A")
    await stream.until(finished(job_id))
    job = await get(http, daemon, f"/jobs/{job_id}")
    spec = await get(http, daemon, "/openapi.json")
    jsonschema_rs.Draft202012Validator({"$ref": "#/components/schemas/Job", "components": spec["components"]}).validate(
        job
    )
    assert job["request"]["target_mg"] == pytest.approx(47.0) and job["request"]["first_vial"] == 0
    result = job["result"]
    assert [v["vial"] for v in result["vials"]] == [0, 1, 2] and [v["rack"] for v in result["vials"]] == [0, 1, 2]
    assert [v["target_mg"] for v in result["vials"]] == [15.0, 20.0, 12.0]
    assert [v["result"]["target_mg"] for v in result["vials"]] == [15.0, 20.0, 12.0]
    default_tolerance = LAB.dispense.tolerance_mg
    assert [v["tolerance_mg"] for v in result["vials"]] == [default_tolerance, 1.0, default_tolerance]
    for v in result["vials"]:
        assert v["status"] == "done" and v["queued_as"] is None
        assert v["final_mg"] == pytest.approx(v["target_mg"], abs=3.0)
        assert v["outcome"] == ("ok" if abs(v["error_mg"]) <= v["tolerance_mg"] else "out_of_tolerance")
    assert job["status"] == "done" and result["remainder"] is None
    assert job["outcome"] == ("ok" if all(v["outcome"] == "ok" for v in result["vials"]) else "out_of_tolerance")
    assert result["final_mg"] == pytest.approx(sum(v["final_mg"] for v in result["vials"]))
    assert result["total_s"] == pytest.approx(sum(v["total_s"] for v in result["vials"]))
    job_events = await events(http, daemon, job_id)
    # Every event of the trip is the batch job's; the vial results come in rack order.
    assert [e["data"]["vial"] for e in job_events if e["kind"] == "job_result"] == [0, 1, 2]
    states = [e["data"]["state"] for e in job_events if e["kind"] == "transition"]
    assert states.count("execute_loadContainer") == 1 and states.count("execute_unload") == 1
    assert transfer_targets(job_events) == [RACK[i] for i in range(3)]


def test_submit_vials_on_the_cli_waits_for_the_batch_and_prints_each_vial(
    daemon: DaemonProcess,
) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "powderbot.controller.cli.main", "submit", "--url", daemon.url]
        + ["--material", "NaCl", "--vials", "15,18", "--seed", "4", "--wait"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode in (0, 1), out.stderr
    lines = out.stdout.splitlines()
    assert [line.split(":")[0].strip() for line in lines if "(rack" in line] == ["vial 0 (rack 0)", "vial 1 (rack 1)"]
    bad = subprocess.run(
        [sys.executable, "-m", "powderbot.controller.cli.main", "submit", "--url", daemon.url]
        + ["--material", "NaCl", "--vials", "15,0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "--vials" in bad.stderr and "positive" in bad.stderr


# --- bad batches -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"vials": [{"target_mg": 15.0}] * (len(LAB.locations.vials) + 1)}, "vials"),
        ({"vials": []}, "vials"),
        ({"vials": [{"target_mg": 15.0}, {"target_mg": LAB.dispense.target_max_mg + 1}]}, "vials.1.target_mg"),
        ({"vials": [{"target_mg": -1.0}]}, "vials.0.target_mg"),
        ({"vials": [{"target_mg": 15.0, "tolerance_mg": 16.0}]}, "vials.0.tolerance_mg"),
        ({"vials": [{"target_mg": 15.0, "mass": 1}]}, "vials.0.mass"),
        ({"vials": [{"target_mg": 15.0}], "target_mg": 15.0}, "target_mg"),
        ({"vials": [{"target_mg": 15.0}], "material": "unobtainium"}, "material"),
        ({"vials": "15,20"}, "vials"),
    ],
)
async def test_a_bad_batch_is_refused_with_422_naming_the_field_and_queues_nothing(
    daemon: DaemonProcess, http: aiohttp.ClientSession, body: dict[str, Any], field: str
) -> None:
    before = len((await get(http, daemon, "/jobs?limit=1000"))["jobs"])
    status, error = await post(http, daemon, "/jobs", json={"material": "sugar", **body})
    assert status == 422 and error["field"] == field, error
    assert error["detail"] and "Traceback" not in error["detail"]
    assert len((await get(http, daemon, "/jobs?limit=1000"))["jobs"]) == before


# --- abort ---------------------------------------------------------------------------------------
async def test_an_abort_mid_batch_ends_the_whole_batch_and_the_queue_goes_on(
    daemon: DaemonProcess, http: aiohttp.ClientSession
) -> None:
    stream = await open_stream(http, daemon)
    job_id = await submit_batch(http, daemon, material="flour", vials=[{"target_mg": 30.0}] * 4)
    behind = await submit_batch(http, daemon, material="sugar", vials=[{"target_mg": 12.0}])
    await stream.until(vial_started(1))
    await stream.until(in_dispense)
    status, body = await post(http, daemon, "/abort")
    assert status == 202 and body["aborting"] == job_id
    await stream.until(finished(job_id))
    job = await get(http, daemon, f"/jobs/{job_id}")
    assert (job["status"], job["outcome"]) == ("aborted", "aborted")
    fates = [v["status"] for v in job["result"]["vials"]]
    assert fates == ["done", "aborted", "not_started", "not_started"]
    assert job["result"]["remainder"] is None
    assert all(j["request"].get("remainder_of") != job_id for j in (await get(http, daemon, "/jobs"))["jobs"])
    await stream.until(finished(behind))  # an abort leaves the cell idle: the next job runs
    assert (await get(http, daemon, f"/jobs/{behind}"))["status"] == "done"


# --- depletion -------------------------------------------------------------------------------------
VIALS = 3  # of the lab's largest dose: the spatula runs short, and is refilled, in every vial


async def _probe(http: aiohttp.ClientSession, d: DaemonProcess, stream: Any, mass_g: float) -> dict[str, Any]:
    """Refill to `mass_g`, run a batch of VIALS full-size doses, and return the batch job as stored."""
    await post(http, d, "/refill", json={"material": "NaCl", "mass_g": mass_g})
    await post(http, d, "/resume")
    vials = [{"target_mg": LAB.dispense.target_max_mg}] * VIALS
    batch = await submit_batch(http, d, material="NaCl", vials=vials, seed=11)
    await stream.until(finished(batch), timeout_s=60)
    job: dict[str, Any] = await get(http, d, f"/jobs/{batch}")
    return job


async def test_a_batch_that_runs_the_source_dry_records_the_vials_done_and_queues_the_rest(
    tmp_path: Path, http: aiohttp.ClientSession
) -> None:
    d = DaemonProcess(tmp_path, speedup=100.0).start()
    stream = await open_stream(http, d)
    # Bisect the container's mass, by refills, down to one the batch can start from but not finish.
    low_g, high_g = 0.5, (await post(http, d, "/refill", json={"material": "NaCl"}))[1]["container_mass_g"]
    for _ in range(10):
        job = await _probe(http, d, stream, (low_g + high_g) / 2)
        dosed = [v for v in job["result"]["vials"] if v["status"] in ("done", "failed")]
        if job["outcome"] != "depleted" or len(dosed) == VIALS:  # enough powder for every vial
            high_g = (low_g + high_g) / 2
        elif not dosed:  # it ran dry before the first vial: its remainder (every vial) is not wanted
            low_g = (low_g + high_g) / 2
            status, _ = await post(http, d, f"/jobs/{job['result']['remainder']}/cancel")
            assert status == 200
        else:
            break
    assert job["outcome"] == "depleted" and 0 < len(dosed) < VIALS, (low_g, high_g, job["note"])
    batch, vials = job["id"], job["result"]["vials"]
    assert job["status"] == "failed"
    assert all(v["final_mg"] is not None and v["result"]["dispense_steps"] for v in dosed)
    assert [v["status"] for v in vials[len(dosed) :]] == ["queued"] * (VIALS - len(dosed))
    remainder_id = job["result"]["remainder"]
    assert all(v["queued_as"] == remainder_id for v in vials[len(dosed) :])
    remainder = await get(http, d, f"/jobs/{remainder_id}")
    assert remainder["status"] == "queued" and remainder["request"]["remainder_of"] == batch
    assert remainder["request"]["first_vial"] == len(dosed)
    assert len(remainder["request"]["vials"]) == VIALS - len(dosed)
    assert (await get(http, d, "/state"))["held"]
    alerts = [e["data"] for e in await events(http, d, batch) if e["kind"] == "operator_alert"]
    assert any(a.get("alert") == "refill_needed" and remainder_id in a["message"] for a in alerts)

    # The operator refills and resumes: the remainder doses the rack positions the batch left.
    await post(http, d, "/refill", json={"material": "NaCl"})
    await post(http, d, "/resume")
    await stream.until(finished(remainder_id), timeout_s=60)
    remainder = await get(http, d, f"/jobs/{remainder_id}")
    assert remainder["status"] == "done"
    assert [v["rack"] for v in remainder["result"]["vials"]] == list(range(len(dosed), VIALS))
    assert transfer_targets(await events(http, d, remainder_id)) == RACK[len(dosed) : VIALS]
    assert d.terminate() == 0


# --- crash recovery ------------------------------------------------------------------------------
async def test_kill_9_mid_batch_keeps_the_vials_done_and_queues_the_ones_not_started(
    tmp_path: Path, http: aiohttp.ClientSession
) -> None:
    d = DaemonProcess(tmp_path, speedup=30.0).start()
    stream = await open_stream(http, d)
    batch = await submit_batch(http, d, material="sugar", vials=[{"target_mg": 15.0}] * 4, seed=2)
    status, created = await post(http, d, "/jobs", json={"material": "NaCl", "target_mg": 12.0})
    assert status == 201
    behind = created["id"]
    await stream.until(vial_started(2))
    await stream.until(in_dispense)
    stream = await crash_and_restart(http, d, stream)
    state = await get(http, d, "/state")
    assert state["held"] and batch in state["held_reason"] and state["queued"] == 2
    job = await get(http, d, f"/jobs/{batch}")
    assert job["status"] == "interrupted"
    fates = [v["status"] for v in job["result"]["vials"]]
    assert fates[:3] == ["done", "done", "interrupted"] and fates[3] == "queued"
    assert all(v["final_mg"] is not None for v in job["result"]["vials"][:2])
    remainder_id = job["result"]["remainder"]
    remainder = await get(http, d, f"/jobs/{remainder_id}")
    assert remainder["status"] == "queued" and remainder["request"]["first_vial"] == 3

    # After the resume the remainder runs first: it continues the batch, ahead of the job behind it.
    await post(http, d, "/resume")
    await stream.until(finished(behind), timeout_s=60)
    remainder, after = await get(http, d, f"/jobs/{remainder_id}"), await get(http, d, f"/jobs/{behind}")
    assert remainder["status"] == "done" and after["status"] == "done"
    assert remainder["finished_at"] <= after["started_at"]
    assert [v["rack"] for v in remainder["result"]["vials"]] == [3]
    assert transfer_targets(await events(http, d, remainder_id)) == [RACK[3]]
    assert d.terminate() == 0


async def _replayed_stream(http: aiohttp.ClientSession, d: DaemonProcess) -> EventStream:
    """The event stream from the first stored event on (a job may end before a new stream subscribes)."""
    response = await http.get(f"{d.url}/events?after=0", headers=d.headers(), timeout=aiohttp.ClientTimeout(total=None))
    assert response.status == 200
    return EventStream(response)


async def test_sigterm_mid_batch_leaves_the_vials_not_started_queued_for_the_next_start(
    tmp_path: Path, http: aiohttp.ClientSession
) -> None:
    d = DaemonProcess(tmp_path, speedup=30.0).start()
    stream = await open_stream(http, d)
    batch = await submit_batch(http, d, material="sugar", vials=[{"target_mg": 15.0}] * 3, seed=6)
    await stream.until(vial_started(1))
    await stream.until(in_dispense)
    assert d.terminate() == 0
    stream.response.close()

    d.start()
    job = await get(http, d, f"/jobs/{batch}")
    assert (job["status"], job["outcome"]) == ("aborted", "aborted") and "daemon shutdown" in job["note"]
    assert [v["status"] for v in job["result"]["vials"]] == ["done", "aborted", "queued"]
    remainder_id = job["result"]["remainder"]
    assert remainder_id in job["note"]
    await (await _replayed_stream(http, d)).until(finished(remainder_id))  # a clean shutdown leaves the cell idle
    remainder = await get(http, d, f"/jobs/{remainder_id}")
    assert remainder["status"] == "done" and remainder["request"]["first_vial"] == 2
    assert transfer_targets(await events(http, d, remainder_id)) == [RACK[2]]
    assert d.terminate() == 0


# --- rebuilding a batch from its events (the crash record), in process -----------------------------
def _event(kind: str, at: float, **data: Any) -> dict[str, Any]:
    return {"seq": int(at * 10), "at": at, "kind": kind, "data": data}


def _vial_events(vial: int, at: float, *, closed: bool, dispensed: bool) -> list[dict[str, Any]]:
    started = _event("job_started", at, material="sugar", target_mg=15.0, **({"vial": vial} if vial else {}))
    out = [started, _event("transition", at + 1, state="execute_transfer")]
    if dispensed:
        out += [
            _event("transition", at + 2, state="execute_dispense_prepare"),
            _event(
                "dispense_step",
                at + 3,
                index=1,
                raw_action=[0.5, 0.5],
                incline_deg=1.0,
                pitch_deg=11.0,
                shake_mm=5.0,
                reading_mg=14.6,
                error_mg=-0.4,
                duration_s=3.0,
            ),
        ]
    if closed:
        out.append(_event("job_result", at + 4, outcome="ok", final_mg=14.6, error_mg=-0.4, reason="", vial=vial))
    return out


@pytest.mark.parametrize(
    ("open_vial", "fates", "first_queued"),
    [
        ("dispensing", ["done", "done", "interrupted", "queued"], 3),  # powder may be in vial 2: not redone
        ("scooping", ["done", "done", "queued", "queued"], 2),  # vial 2 never reached dispensing: redone
        (None, ["done", "done", "queued", "queued"], 2),  # died between vials 1 and 2
    ],
)
def test_an_interrupted_batch_keeps_the_closed_vials_and_queues_from_the_first_not_dosed(
    open_vial: str | None, fates: list[str], first_queued: int
) -> None:
    from powderbot.controller.service.batch import BatchRequest, VialSpec
    from powderbot.controller.service.recovery import interrupted_batch

    batch = BatchRequest.of("sugar", [VialSpec(15.0)] * 4, first_vial=1)
    events = _vial_events(0, 0.0, closed=True, dispensed=True) + _vial_events(1, 10.0, closed=True, dispensed=True)
    if open_vial is not None:
        events += _vial_events(2, 20.0, closed=False, dispensed=open_vial == "dispensing")
    record, remainder = interrupted_batch(batch, events, LAB.dispense.tolerance_mg)
    assert [v["status"] for v in record.vials] == fates
    assert [v["rack"] for v in record.vials] == [1, 2, 3, 4]
    assert record.outcome.value == "fault" and record.reason.startswith("interrupted: the daemon stopped")
    assert ("after vial 1 ended" in record.reason) == (open_vial is None)
    assert remainder is not None and remainder.remainder_of == batch.id
    assert remainder.first_vial == 1 + first_queued and len(remainder.vials) == 4 - first_queued
    assert record.remainder == remainder.id
    assert [v["final_mg"] for v in record.vials[:2]] == [14.6, 14.6]


def test_a_batch_interrupted_before_its_first_vial_queues_every_vial_and_one_finished_queues_none() -> None:
    from powderbot.controller.service.batch import BatchRequest, VialSpec
    from powderbot.controller.service.recovery import interrupted_batch

    batch = BatchRequest.of("sugar", [VialSpec(15.0), VialSpec(20.0)])
    record, remainder = interrupted_batch(batch, [_event("job_status", 0.0, status="running")], 2.0)
    assert remainder is not None and remainder.first_vial == 0 and [v.target_mg for v in remainder.vials] == [15, 20]
    assert [v["status"] for v in record.vials] == ["queued", "queued"]
    done = _vial_events(0, 0.0, closed=True, dispensed=True) + _vial_events(1, 10.0, closed=True, dispensed=True)
    record, remainder = interrupted_batch(batch, done, 2.0)
    assert remainder is None and [v["status"] for v in record.vials] == ["done", "done"]
