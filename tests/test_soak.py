"""Issue 19: `powderbot soak` runs the real daemon behind its HTTP API with injected faults; nothing
is lost, nothing leaves the safe zone, nothing moves while the cell is held."""

from __future__ import annotations

import json

import pytest

from powderbot.controller.cli.main import main
from powderbot.controller.lab.config import load_lab
from powderbot.controller.research.soak import SoakReport, _audit, run_soak, table
from powderbot.controller.service.store import JobStore
from powderbot.drivers.faults import parse_faults
from powderbot.drivers.lab.materials import builtin_library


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
