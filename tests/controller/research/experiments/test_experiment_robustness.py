"""`powderbot experiment robustness`: the grid, the worlds reaching the weighing, the JSON, bad usage.

Small on purpose: one run of one or two powders. The numbers themselves are benchmarks (docs/results.md).
"""

from __future__ import annotations

import json
import re
from itertools import product
from pathlib import Path
from typing import Any

import pytest

from powderbot.controller.cli.main import main
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.research.experiments import robustness
from powderbot.controller.research.experiments.tables import read_csv
from powderbot.drivers.lab.materials import library_with
from powderbot.drivers.sim.world import WorldEvent, full_container_mass_g

LIBRARY = library_with(None)
TOP_KEYS = {
    "experiment",
    "seed",
    "runs",
    "mode",
    "policy",
    "scoop_planner",
    "tolerance_mg",
    "powders",
    "targets_mg",
    "fills",
    "worlds",
    "cells",
}
CELL_KEYS = {
    "world",
    "fill",
    "jobs",
    "mae_mg",
    "worst_powder",
    "worst_powder_mae_mg",
    "within_tolerance",
    "scoop_attempts",
    "load_mg",
    "dispensed_jobs",
    "robot_time_s",
    "outcomes",
    "per_powder_mae_mg",
}


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `powderbot ARGV`, whether argparse or the command refused it."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_the_grid_is_worlds_by_fills_by_powders_by_targets_by_runs(lab: LabConfig) -> None:
    worlds = robustness.parse_worlds("nominal,weak-release")
    fills = robustness.parse_fills("full,30")
    powders = [LIBRARY.get("sugar"), LIBRARY.get("flour")]
    tasks = robustness.build_tasks(lab, powders, worlds, fills, targets=(15.0, 20.0), runs=3, seed=7)
    assert len(tasks) == 2 * 2 * 2 * 2 * 3
    keys = [(t.world.name, t.fill, t.material.name, t.target_mg, t.run) for t in tasks]
    assert set(keys) == set(
        product(["nominal", "weak-release"], [1.0, 0.3], ["sugar", "flour"], [15.0, 20.0], [1, 2, 3])
    )
    assert {t.mode for t in tasks} == {"adaptive-dual"} and {t.policy for t in tasks} == {lab.dispense.policy_model}
    # Paired: a seed is its (powder, target, run)'s, the same on every world and fill, distinct otherwise.
    seeds: dict[tuple[str, float, int], set[int]] = {}
    for t in tasks:
        seeds.setdefault((t.material.name, t.target_mg, t.run), set()).add(t.seed)
    assert all(len(s) == 1 for s in seeds.values())
    assert len({next(iter(s)) for s in seeds.values()}) == len(seeds)
    # The default set: nominal and the four held-out load and release worlds.
    every = {w.name: w.params for w in robustness.parse_worlds("all")}
    assert list(every) == ["nominal", "light-loads", "heavy-loads", "strong-release", "weak-release"]
    assert [(p.carry_scale, p.release_scale) for p in every.values()] == [
        (1.0, 1.0),
        (pytest.approx(1 / 3), 1.0),
        (1.5, 1.0),
        (1.0, 1.3),
        (1.0, 0.7),
    ]


@pytest.fixture(scope="module")
def flour_pair(lab: LabConfig) -> list[robustness.RobustTask]:
    """Flour at 15 mg from a full container, nominal and light loads, on the same seed, with the fixed
    stroke (fixed-high): an aimed scoop would make up for the lighter spoon by design."""
    worlds = robustness.parse_worlds("nominal,light-loads")
    return robustness.build_tasks(
        lab, [LIBRARY.get("flour")], worlds, [1.0], targets=(15.0,), runs=1, seed=0, mode="fixed-high"
    )


@pytest.fixture(scope="module")
def flour_rows(flour_pair: list[robustness.RobustTask]) -> list[dict[str, Any]]:
    return robustness.run_robustness(flour_pair, workers=1)


def test_a_light_loads_job_hands_over_less_than_nominal_on_the_same_seed(
    flour_pair: list[robustness.RobustTask], flour_rows: list[dict[str, Any]]
) -> None:
    nominal, light = flour_rows
    assert flour_pair[0].seed == flour_pair[1].seed
    assert (nominal["world"], light["world"]) == ("nominal", "light-loads")
    assert nominal["dispense_steps"] > 0 and light["dispense_steps"] > 0, (nominal, light)
    assert light["load_mg"] < 0.8 * nominal["load_mg"], (light["load_mg"], nominal["load_mg"])


def test_the_same_seed_gives_the_same_rows_on_two_workers(
    flour_pair: list[robustness.RobustTask], flour_rows: list[dict[str, Any]]
) -> None:
    assert robustness.run_robustness(flour_pair, workers=2) == flour_rows


def test_the_json_has_the_documented_keys(lab: LabConfig, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["experiment", "robustness", "--json", "--runs", "1", "--powders", "pectin", "--target-mg", "15"]
    argv += ["--worlds", "nominal", "--fills", "30", "--workers", "1", "--quiet", "--out", str(tmp_path)]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    report = json.loads(out)
    assert set(report) == TOP_KEYS
    assert (report["fills"], report["powders"], report["targets_mg"]) == (["30%"], ["pectin"], [15.0])
    assert set(report["worlds"]) == {"nominal"}
    (cell,) = report["cells"]
    assert set(cell) == CELL_KEYS
    assert set(cell["outcomes"]) == {"ok", "out_of_tolerance", "depleted", "aborted", "fault"}
    assert sum(cell["outcomes"].values()) == cell["jobs"] == 1
    documented = set(re.findall(r"`(\w+)`", robustness.ROBUSTNESS_NOTE))
    assert TOP_KEYS | CELL_KEYS <= documented, (TOP_KEYS | CELL_KEYS) - documented
    (row,) = read_csv(tmp_path / "robustness" / "robustness.csv")
    assert float(row["container_g"]) == pytest.approx(0.3 * full_container_mass_g(lab, LIBRARY.get("pectin")), abs=1e-3)


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--worlds", "nominal,mars"], "--worlds"),
        (["--worlds", "nominal,nominal"], "--worlds"),
        (["--fills", "0"], "--fills"),
        (["--fills", "150"], "--fills"),
        (["--fills", "half"], "--fills"),
        (["--runs", "0"], "--runs"),
        (["--workers", "0"], "--workers"),
        (["--target-mg", "-1"], "--target-mg"),
        (["--mode", "sideways"], "--mode"),
        (["--seed", "-3"], "--seed"),
    ],
)
def test_bad_options_are_exit_2_with_one_line(
    extra: list[str], words: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run_cli(["experiment", "robustness", "--out", str(tmp_path), *extra], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "error: " in lines[0] and words in lines[0], lines[0]
    assert out == ""


def test_robustness_options_are_refused_by_the_other_experiments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run_cli(["experiment", "grid-search", "--worlds", "nominal", "--out", str(tmp_path)], capsys)
    assert code == 2 and err.count("\n") == 1 and "--worlds" in err, err


def test_the_load_handed_over_is_the_last_stroke_less_what_fell_elsewhere_before_the_vial() -> None:
    def event(kind: str, **detail: float | str) -> WorldEvent:
        return WorldEvent(kind, 0.0, dict(detail))

    log = [
        event("scoop", mass_mg=180.0),
        event("tilt", released_mg=20.0, into="container"),  # a rejected load, dumped back
        event("scoop", mass_mg=90.0),
        event("tilt", released_mg=4.0, into="container"),
        event("shake", released_mg=1.5, into="spilled"),
        event("shake", released_mg=3.0, into="vial"),
        event("shake", released_mg=9.0, into="container"),  # after dispensing began: not counted
    ]
    assert robustness.handed_over_mg(log) == pytest.approx(84.5)
    assert robustness.handed_over_mg(log[:2]) == pytest.approx(160.0)
    assert robustness.handed_over_mg([]) is None


def test_a_cell_summarises_its_world_and_fill() -> None:
    def row(world: str, powder: str, error: float, outcome: str, load: float | None) -> dict[str, Any]:
        return {
            "world": world,
            "fill": "full",
            "powder": powder,
            "abs_error_mg": error,
            "outcome": outcome,
            "load_mg": load,
            "scoop_attempts": 2,
            "robot_time_s": 50.0,
        }

    rows = [
        row("nominal", "sugar", 0.5, "ok", 80.0),
        row("nominal", "sugar", 1.5, "ok", 120.0),
        row("nominal", "flour", 15.0, "depleted", None),
        row("nominal", "flour", 3.0, "out_of_tolerance", 200.0),
        row("heavy-loads", "sugar", 1.0, "ok", 150.0),
    ]
    nominal, heavy = robustness.summarise(rows)
    assert (nominal["world"], nominal["jobs"], heavy["jobs"]) == ("nominal", 4, 1)
    assert nominal["mae_mg"] == pytest.approx(5.0)
    assert (nominal["worst_powder"], nominal["worst_powder_mae_mg"]) == ("flour", pytest.approx(9.0))
    assert nominal["within_tolerance"] == 0.5
    assert nominal["load_mg"] == pytest.approx(400.0 / 3) and nominal["dispensed_jobs"] == 3
    assert nominal["outcomes"] == {"ok": 2, "out_of_tolerance": 1, "depleted": 1, "aborted": 0, "fault": 0}
    table = robustness.table_markdown([nominal, heavy]).splitlines()
    assert len(table) == 4 and table[2].startswith("| nominal | full | 4 | 5.00 | flour 9.00 | 50 % |")
    assert table[2].endswith("| 2 / 1 / 1 / 0 |")


def test_the_experiments_held_out_worlds_are_trainings() -> None:
    """Research keeps experiments and training apart, so each names the four worlds; they must agree."""
    from powderbot.controller.research.training.worlds import LOAD_AND_RELEASE_WORLDS

    ours = {n: w.params for n, w in robustness.WORLDS.items() if n != "nominal"}
    assert ours == {w.name: w.dispense for w in LOAD_AND_RELEASE_WORLDS}
