"""What the CLI prints for a person by default, and for machines with `--json`: the daemon's clients
(hold, resume, cancel, abort, jobs), the weigh summary, statechart, and where `experiment all` and
`sim grid` write and report."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from powderbot.controller.cli import daemon as cli_daemon
from powderbot.controller.cli.main import main

STATE = {
    "state": "held", "held": True, "held_reason": "lunch", "hold_pending": False, "current_job": None,
    "queued": 2, "lab": "simulated-lab", "simulated": True, "speedup": 50.0,
    "containers_g": {"flour": 24.123456789012345, "NaCl": 30.0},
}
JOB = {"id": "j1", "status": "cancelled", "outcome": None, "request": {"material": "flour", "target_mg": 15.0}}


class FakeClient:
    """Stands in for the daemon's HTTP client: what each call answers."""

    def hold(self, reason: str) -> dict[str, Any]:
        return {**STATE, "held_reason": reason}

    def resume(self) -> dict[str, Any]:
        return {**STATE, "state": "idle", "held": False, "held_reason": "", "queued": 1}

    def cancel(self, job_id: str) -> dict[str, Any]:
        return {**JOB, "id": job_id}

    def abort(self) -> dict[str, Any]:
        return {"aborting": "j7"}

    def iter_jobs(self, **_: Any) -> list[dict[str, Any]]:
        done = {"material": "flour", "target_mg": 15.0, "label": ""}
        return [
            {"id": "j2", "status": "failed", "outcome": "depleted", "final_mg": 3.2, "request": done},
            {"id": "j1", "status": "done", "outcome": "out_of_tolerance", "final_mg": 18.1, "request": done},
        ]


@pytest.fixture(autouse=True)
def fake_client(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cli_daemon, "_client", lambda args: FakeClient())


@pytest.mark.parametrize(
    "argv, words",
    [
        (["hold", "--reason", "lunch"], ["cell held: lunch", "2 jobs queued", "flour 24.1 g", "NaCl 30.0 g"]),
        (["resume"], ["cell idle", "1 job queued"]),
        (["cancel", "j1"], ["job j1: cancelled", "flour 15 mg"]),
        (["abort"], ["aborting job j7", "powderbot watch --job j7"]),
    ],
)
def test_the_cell_commands_print_for_a_person_by_default(
    argv: list[str], words: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert all(w in out for w in words), out
    assert "{" not in out and "24.123456789" not in out  # no raw JSON, no 15-decimal masses


@pytest.mark.parametrize("argv", [["hold"], ["resume"], ["cancel", "j1"], ["abort"]])
def test_the_cell_commands_print_json_with_json(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*argv, "--json"]) == 0
    assert isinstance(json.loads(capsys.readouterr().out), dict)


def test_a_pending_hold_says_it_is_pending() -> None:
    pending = {**STATE, "held": False, "hold_pending": True, "current_job": "j3", "state": "execute"}
    text = cli_daemon.state_text(pending)
    assert text.startswith("hold pending: the cell holds once job j3 ends")


def test_jobs_has_an_outcome_column(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["jobs"]) == 0
    header, first, second = capsys.readouterr().out.splitlines()
    assert header.split()[:3] == ["id", "status", "outcome"]
    assert first.split()[:3] == ["j1", "done", "out_of_tolerance"]  # `done` alone would hide the miss
    assert second.split()[:3] == ["j2", "failed", "depleted"]


def test_the_weigh_summary_states_the_tolerance(capsys: pytest.CaptureFixture[str]) -> None:
    from powderbot.controller.cli.weigh import _print_result
    from powderbot.controller.modes import Mode
    from powderbot.controller.results import JobResult, Outcome

    result = JobResult("j1", "flour", 15.0, 2.0, Mode.ADAPTIVE_DUAL.value, Outcome.OK)
    result.final_mg = 15.4
    result.error_mg = 0.4
    _print_result(result)
    assert "target 15 ± 2 mg → 15.4 mg (error +0.40 mg): ok" in capsys.readouterr().out


def test_statechart_says_what_it_wrote_and_takes_a_leaf_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "chart.dot"
    assert main(["statechart", "--format", "dot", "--out", str(out), "--active", "measure"]) == 0
    said = capsys.readouterr().out
    assert f"to {out}" in said and "execute_scoopLoop_measure highlighted" in said
    assert out.stat().st_size > 100 and f"({out.stat().st_size:,} bytes" in said


def test_statechart_names_the_states_when_a_name_is_unknown_or_ambiguous(monkeypatch: pytest.MonkeyPatch) -> None:
    from powderbot.controller.cli import statechart
    from powderbot.drivers.errors import ConfigError
    from powderbot.statecharts.weighing import WEIGHING

    with pytest.raises(ConfigError, match="no state 'bogus' in the weighing statechart; states: aborted, "):
        statechart.resolve_state("bogus")
    names = [*WEIGHING.state_names(), "held_measure"]  # a second state whose own name is `measure`
    monkeypatch.setattr(type(WEIGHING), "state_names", lambda self: names)
    with pytest.raises(ConfigError, match="names several states: execute_scoopLoop_measure, held_measure"):
        statechart.resolve_state("measure")


def test_experiment_all_writes_the_checkouts_results_wherever_it_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from powderbot.controller.cli.experiments import results_file

    monkeypatch.chdir(tmp_path)
    path = results_file(None)
    assert path.is_absolute() and path.parts[-2:] == ("docs", "results.md")
    assert (path.parents[1] / "pyproject.toml").exists()
    assert results_file(tmp_path / "r.md") == tmp_path / "r.md"


def test_sim_grid_shows_progress_unless_quiet(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import powderbot.controller.research.experiments.grid as grid

    seen: list[bool] = []

    def fake_grid(*a: Any, progress: bool = False, **k: Any) -> list[Any]:
        seen.append(progress)
        return []

    monkeypatch.setattr(grid, "run_grid_search", fake_grid)
    assert main(["sim", "grid", "--out", str(tmp_path)]) == 0
    assert main(["sim", "grid", "--out", str(tmp_path), "--quiet"]) == 0
    assert seen == [True, False]
