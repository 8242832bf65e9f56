"""Issue 19: `powderbot soak` runs the real daemon behind its HTTP API with injected faults; nothing
is lost, nothing leaves the safe zone, nothing moves while the cell is held."""

from __future__ import annotations

import json

import pytest

from powderbot.controller.cli.main import main
from powderbot.controller.lab.config import load_lab
from powderbot.controller.research.soak import SoakReport, _audit, fault_cause, run_soak, table
from powderbot.controller.service.store import JobStore
from powderbot.drivers.faults import parse_faults
from powderbot.drivers.lab.materials import builtin_library


@pytest.mark.timeout(900)  # a hang guard: twenty whole weighings take minutes on a loaded machine
async def test_twenty_jobs_with_random_faults_lose_nothing_and_never_move_while_held() -> None:
    report = await run_soak(load_lab(), builtin_library(), 20, parse_faults("random", seed=1), speedup=1000.0, seed=1)
    assert report.jobs_submitted == report.jobs_started == 20
    assert report.jobs_with_outcome == 20 and report.lost_records == 0, report.lost
    assert report.motions > 100 and report.motions_outside_zone == 0 and report.motions_while_held == 0
    assert sum(report.outcomes.values()) == 20 and report.ok
    assert "| lost records | 0 |" in table(report)


def test_the_audit_counts_a_motion_while_held_and_outside_the_zone_and_a_lost_record() -> None:
    from powderbot.controller.results import JobRequest

    lab = load_lab()
    store = JobStore(":memory:")
    store.add(JobRequest("sugar", 15.0, id="lost"), status="running")
    store.append_event(None, "transition", {"state": "held"})
    store.append_event("lost", "arm_motion", {"motion": "path", "to_m": [0.5, 0.0, 0.2]})
    store.append_event(None, "transition", {"state": "idle"})
    store.append_event("lost", "arm_motion", {"motion": "path", "to_m": [0.9, 0.0, 0.2]})
    report = SoakReport()
    _audit(store, lab, report)
    assert (report.motions, report.motions_while_held, report.motions_outside_zone) == (2, 1, 1)
    assert report.lost_records == 1 and not report.ok


def test_the_soak_command_prints_json_and_refuses_a_bad_fault_option(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["soak", "--jobs", "2", "--faults", "none", "--speedup", "1000", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["jobs_started"] == 2 and report["lost_records"] == 0 and report["ok"] is True
    assert main(["soak", "--faults", "scale_melts=0.1"]) == 2
    assert "unknown fault kind" in capsys.readouterr().err


def _finished_job(store: JobStore, job_id: str, result: dict[str, object], outcome: str = "ok") -> None:
    from powderbot.controller.results import JobRequest

    store.add(JobRequest("sugar", 15.0, id=job_id), status="running")
    store._update(job_id, status="done", outcome=outcome, result=result)
    store.append_event(job_id, "job_status", {"status": "done"})


def test_the_audit_fails_a_fault_no_injected_fault_explains_and_breaks_faults_down_by_cause() -> None:
    store = JobStore(":memory:")
    base = {"target_mg": 15.0, "tolerance_mg": 1.0, "final_mg": None, "error_mg": None, "outcome": "fault"}
    watchdog = "WatchdogExpired: watchdog: execute_loadContainer took longer than 120 s (robot time)"
    _finished_job(store, "w", {**base, "reason": watchdog}, "fault")
    _finished_job(
        store, "i", {**base, "reason": "DeviceFault: sim gripper: no grip (injected: gripper_fault)"}, "fault"
    )
    report = SoakReport()
    _audit(store, load_lab(), report)
    assert report.faults_by_cause == {"watchdog: execute_loadContainer": 1, "injected: DeviceFault: sim gripper": 1}
    assert report.uninjected_faults == 1 and not report.ok
    assert report.problems == [f"job w faulted, not by an injected fault: {watchdog}"]


def test_the_audit_fails_ok_beyond_tolerance_a_non_finite_number_a_second_terminal_status_and_a_gap() -> None:
    store = JobStore(":memory:")
    _finished_job(
        store, "fine", {"target_mg": 15.0, "tolerance_mg": 1.0, "final_mg": 15.5, "error_mg": 0.5, "outcome": "ok"}
    )
    _finished_job(
        store, "far", {"target_mg": 15.0, "tolerance_mg": 1.0, "final_mg": 17.0, "error_mg": 2.0, "outcome": "ok"}
    )
    _finished_job(
        store, "nan", {"target_mg": 15.0, "tolerance_mg": 1.0, "final_mg": None, "error_mg": None, "outcome": "ok"}
    )
    store.append_event("fine", "job_status", {"status": "done"})  # a second terminal status
    report = SoakReport()
    _audit(store, load_lab(), report)
    assert (report.ok_out_of_tolerance, report.non_finite_numbers, report.terminal_status_errors) == (1, 1, 1)
    assert report.event_seq_errors == 0 and not report.ok
    store._db.execute("DELETE FROM events WHERE seq = 2")  # an event lost
    again = SoakReport()
    _audit(store, load_lab(), again)
    gap = "event 3 follows event 1: numbered out of order or one is missing"
    assert again.event_seq_errors == 1 and gap in again.problems


def test_a_batchs_vials_are_audited_one_by_one() -> None:
    store = JobStore(":memory:")
    vial = {"target_mg": 5.0, "tolerance_mg": 0.5, "final_mg": 6.0, "error_mg": 1.0, "outcome": "ok"}
    vials = [{"vial": 0, "result": vial}, {"vial": 1, "result": None}]
    _finished_job(store, "batch", {"target_mg": 10.0, "tolerance_mg": 0.5, "outcome": "ok", "vials": vials})
    report = SoakReport()
    _audit(store, load_lab(), report)
    assert report.ok_out_of_tolerance == 1 and report.non_finite_numbers == 0


@pytest.mark.timeout(900)
async def test_a_soak_with_restarts_loses_and_renumbers_no_event() -> None:
    report = await run_soak(load_lab(), builtin_library(), 6, parse_faults("none"), speedup=2000.0, seed=2, restarts=2)
    assert report.restarts == 2 and report.jobs_submitted == 6
    assert report.lost_records == 0 and report.event_seq_errors == 0 and report.terminal_status_errors == 0
    assert report.uninjected_faults == 0  # a job the soak's own shutdown stopped is the restart's, nothing else
    assert all(cause.startswith("soak restart: ") for cause in report.faults_by_cause), report.faults_by_cause
    assert report.ok, report.problems


def test_a_fault_in_a_job_with_an_injected_fault_is_explained_by_it() -> None:
    reason = "DeviceTimeout: sim camera: no frame for fill sample 1/5 in 4 attempts of 2.0 s each"
    assert fault_cause(reason, ["camera_stall"]) == ("injected camera_stall: DeviceTimeout: sim camera", True)
    assert fault_cause(reason) == ("DeviceTimeout: sim camera", False)
    store = JobStore(":memory:")
    base = {"target_mg": 15.0, "tolerance_mg": 1.0, "final_mg": None, "error_mg": None, "outcome": "fault"}
    _finished_job(store, "c", {**base, "reason": reason}, "fault")
    store.append_event("c", "faults_injected", {"kinds": ["camera_stall"]})
    report = SoakReport()
    _audit(store, load_lab(), report)
    assert report.uninjected_faults == 0 and report.faults_by_cause == {
        "injected camera_stall: DeviceTimeout: sim camera": 1
    }
