"""`powderbot experiment session`: several jobs on one persistent simulated lab (`SimStock`).

The container depletes across the jobs of one run, every job draws and records its own seed, a
recorded row replays its job, and a depleted container is refilled only when the run asks for it.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from powderbot.controller.cli.main import main
from powderbot.controller.lab.config import load_lab
from powderbot.controller.lab.devices import SimStock
from powderbot.controller.research.experiments import session
from powderbot.controller.research.experiments.report import session_section
from powderbot.controller.research.experiments.tables import read_csv
from powderbot.drivers.lab.materials import builtin_library

LAB = load_lab()
LIBRARY = builtin_library()
SUGAR, FLOUR = LIBRARY.get("sugar"), LIBRARY.get("flour")


@pytest.fixture(scope="module")
def four_jobs() -> list[session.SessionRow]:
    rows, _ = session.run_session(LAB, [SUGAR, FLOUR], None, jobs=4, seed=3)
    return rows


def test_the_container_mass_decreases_across_the_jobs_of_one_run(four_jobs: list[session.SessionRow]) -> None:
    for powder in ("sugar", "flour"):
        jobs = [r for r in four_jobs if r["powder"] == powder]
        assert len(jobs) == 2
        material = LIBRARY.get(powder)
        assert jobs[0]["container_g_before"] == pytest.approx(SimStock(LAB).container_mass_g(material))  # full
        assert jobs[1]["container_g_before"] == pytest.approx(jobs[0]["container_g_after"])  # not refilled
        assert jobs[1]["container_g_after"] < jobs[1]["container_g_before"] < jobs[0]["container_g_before"]
        assert all(r["final_mg"] > 0 and r["taken_mg"] >= r["final_mg"] - 0.5 for r in jobs)  # ≥ the vial's
    assert {r["outcome"] for r in four_jobs} <= {"ok", "out_of_tolerance"}


def test_every_job_draws_the_next_seed_of_the_run(four_jobs: list[session.SessionRow]) -> None:
    stock = SimStock(LAB, seed=3)
    assert [r["seed"] for r in four_jobs] == [stock.next_seed() for _ in range(4)]
    assert len({r["seed"] for r in four_jobs}) == 4


def test_a_recorded_row_replays_its_job(four_jobs: list[session.SessionRow]) -> None:
    later = four_jobs[3]  # flour's second job: its container was no longer full
    result, left_g = session.replay_job(LAB, session.session_job(later, [SUGAR, FLOUR]))
    assert result.final_mg == later["final_mg"]
    assert len(result.scoop_attempts) == later["scoop_attempts"]
    assert left_g == pytest.approx(later["container_g_after"])


def test_a_depleted_container_is_refilled_only_when_asked() -> None:
    # 60 mg is below what the loop needs to scoop: the first job ends depleted.
    kept, _ = session.run_session(LAB, [SUGAR], None, jobs=2, container_g=0.06)
    assert [r["outcome"] for r in kept] == ["depleted", "depleted"]
    assert not any(r["refilled_before"] for r in kept)
    refilled, _ = session.run_session(LAB, [SUGAR], None, jobs=2, container_g=0.06, refill=True)
    assert refilled[0]["outcome"] == "depleted"
    assert refilled[1]["outcome"] in ("ok", "out_of_tolerance")  # it dispensed: judged, not depleted
    assert refilled[1]["refilled_before"] is True
    assert refilled[1]["container_g_before"] == pytest.approx(SimStock(LAB).container_mass_g(SUGAR))


def test_the_cli_writes_the_session_and_rejects_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "exp"
    assert main(["experiment", "session", "--jobs", "2", "--powders", "sugar", "--out", str(out), "--quiet"]) == 0
    rows = read_csv(out / "session" / "session.csv")
    assert [int(r["job"]) for r in rows] == [1, 2]
    assert float(rows[1]["container_g_before"]) == pytest.approx(float(rows[0]["container_g_after"]))
    assert "persistent" in (out / "session" / "session.md").read_text()
    section = session_section(out / "session" / "session.md")  # as docs/results.md shows it
    assert section.startswith("## A lab session on one persistent lab\n") and "| sugar | 2 |" in section
    capsys.readouterr()
    for bad in (["--jobs", "0"], ["--container-g", "-1"], ["--mode", "sideways"], ["--target-mg", "0"]):
        assert main(["experiment", "session", "--out", str(out), "--quiet", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and bad[0] in err[0], err
