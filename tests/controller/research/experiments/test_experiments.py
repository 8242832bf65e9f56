"""The experiments package: the t_empty rule, and reduced runs checking files and schemas."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from powderbot.controller.cli.main import build_parser
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.research.experiments import end_to_end, grid, lighting
from powderbot.controller.research.experiments.runner import task_seed
from powderbot.controller.research.experiments.tables import read_csv
from powderbot.controller.research.experiments.threshold import NoFeasibleThreshold, choose_t_empty
from powderbot.controller.research.experiments.trials import DeviceScoopSource
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.materials import library_with

LIBRARY = library_with(None)
JOB_COLUMNS = [
    "powder",
    "mode",
    "target_mg",
    "run",
    "seed",
    "outcome",
    "final_mg",
    "error_mg",
    "abs_error_mg",
    "scoop_attempts",
    "final_pitch_deg",
    "final_depth_mm",
    "final_p_fill",
    "scooped_mg",
    "dispense_velocity",
    "dispense_steps",
    "robot_time_s",
]
CELL_COLUMNS = [
    "target_mg",
    "mode",
    "powder",
    "runs",
    "mae_mg",
    "sd_mg",
    "mean_signed_error_mg",
    "ok",
    "not_dispensed",
    "scoop_attempts",
    "robot_time_s",
    "paper_mae_mg",
    "paper_sd_mg",
]
GRID_COLUMNS = [
    "powder",
    "parameter",
    "pitch_deg",
    "depth_mm",
    "length_mm",
    "trial",
    "mass_mg",
    "p_fill",
    "lumps",
    "seed",
]

# Hand-made calibration data: (P_fill %, mass mg).
SAND = [(10.0, 5.0), (15.0, 15.0), (20.0, 25.0), (25.0, 30.0)]  # fails up to 15 %
SUGAR = [(12.0, 8.0), (18.0, 22.0), (30.0, 40.0)]  # fails up to 12 %
FLUFFY = [(5.0, 10.0), (14.0, 12.0), (17.0, 15.0)]  # light: fails at every fill it reaches


def test_t_empty_is_the_smallest_fill_that_guarantees_20_mg_for_every_powder() -> None:
    choice = choose_t_empty({"sand": SAND, "sugar": SUGAR})
    assert choice.t_empty == 16.0
    assert choice.guaranteed == ("sand", "sugar")
    assert choice.feasible_range == (12.0, 25.0)


def test_t_empty_follows_the_search_resolution() -> None:
    assert choose_t_empty({"sand": SAND, "sugar": SUGAR}, resolution=0.5).t_empty == 15.5


def test_t_empty_stays_inside_every_powders_range_even_if_one_powder_is_never_guaranteed() -> None:
    choice = choose_t_empty({"sand": SAND, "sugar": SUGAR, "fluffy": FLUFFY})
    assert choice.t_empty == 16.0  # the largest subset (sand, sugar); 17 % would not add fluffy
    assert choice.not_guaranteed == ("fluffy",)
    assert choice.feasible_range[1] == 17.0


def test_t_empty_prefers_more_powders_over_a_lower_threshold() -> None:
    sparse = [(14.0, 30.0), (19.0, 10.0), (26.0, 40.0)]  # guaranteed only from 20 %
    choice = choose_t_empty({"sand": SAND, "sparse": sparse})
    assert choice.t_empty == 20.0 and choice.guaranteed == ("sand", "sparse")


def test_t_empty_refuses_disjoint_fill_ranges() -> None:
    with pytest.raises(NoFeasibleThreshold, match="highest minimum"):
        choose_t_empty({"a": [(5.0, 10.0), (9.0, 30.0)], "b": [(12.0, 25.0), (20.0, 40.0)]})


def test_task_seeds_are_stable_and_distinct() -> None:
    assert task_seed(0, "e2e", "flour", 1) == task_seed(0, "e2e", "flour", 1)
    assert len({task_seed(0, "e2e", "flour", k) for k in range(50)}) == 50
    assert task_seed(0, "flour") != task_seed(1, "flour")


def test_cli_registers_calibrate_and_experiment() -> None:
    parser = build_parser()
    args = parser.parse_args(["experiment", "end-to-end", "--runs", "2", "--workers", "1"])
    assert (args.which, args.runs, args.workers) == ("end-to-end", 2, 1)
    args = parser.parse_args(["calibrate", "fill", "--powders", "flour", "sand", "--trials", "3"])
    assert args.powders == ["flour", "sand"] and args.trials == 3


def test_reduced_end_to_end_writes_tables_with_the_documented_schema(lab: LabConfig, tmp_path: Path) -> None:
    materials = [LIBRARY.get("sand"), LIBRARY.get("flour")]
    rows, paths = end_to_end.run_end_to_end(
        lab,
        materials,
        tmp_path,
        runs=2,
        targets=(15.0,),
        modes=("fixed-high", "adaptive-dual"),
        workers=1,
        policy="scripted:proportional",
    )
    assert [p.name for p in paths] == [
        "end_to_end.csv",
        "end_to_end_summary.csv",
        "end_to_end.png",
        "end_to_end.md",
    ]
    assert all(p.stat().st_size > 0 for p in paths)
    jobs = read_csv(paths[0])
    assert list(jobs[0]) == JOB_COLUMNS and len(jobs) == 8
    assert all(abs(abs(float(j["error_mg"])) - float(j["abs_error_mg"])) < 1e-3 for j in jobs)
    assert {j["seed"] for j in jobs if j["mode"] == "fixed-high"} == {
        j["seed"] for j in jobs if j["mode"] == "adaptive-dual"
    }  # paired design
    cells = read_csv(paths[1])
    assert list(cells[0]) == CELL_COLUMNS and len(cells) == 4
    sand_fixed = next(c for c in cells if c["powder"] == "SiO2" and c["mode"] == "fixed-high")
    assert float(sand_fixed["paper_mae_mg"]) == 0.73  # Table 2
    assert "Table 2" in paths[3].read_text()


def test_reduced_lighting_writes_confusion_counts_and_accuracies(lab: LabConfig, tmp_path: Path) -> None:
    materials = [LIBRARY.get("sand"), LIBRARY.get("flour")]
    result, paths = lighting.run_lighting(lab, materials, tmp_path, per_class=1, lux_levels=(40.0, 700.0))
    assert [p.name for p in paths] == [
        "lighting.csv",
        "lighting_confusion.png",
        "lighting.json",
        "lighting.md",
    ]
    saved = json.loads(paths[2].read_text())
    assert set(saved) == {"seed", "chosen", "at_paper_t_empty", "paper"}
    per_lux = saved["chosen"]["per_lux"]
    assert set(per_lux) == {"40", "700"}
    for counts in per_lux.values():
        assert set(counts) == {"tp", "fn", "tn", "fp", "positive_accuracy", "negative_accuracy"}
        assert counts["tp"] + counts["fn"] == 2  # one successful scoop per powder
        assert counts["tn"] + counts["fp"] == 3  # one empty container, one failed scoop in flour and in sand
    rows = read_csv(paths[0])
    assert all((float(r["mass_mg"]) >= 20.0) == (r["kind"] == "positive") for r in rows)


def test_reduced_grid_search_covers_the_three_sweeps(lab: LabConfig, tmp_path: Path) -> None:
    paths = grid.run_grid_search(lab, [LIBRARY.get("sugar")], tmp_path, trials=1, seed=3)
    assert [p.name for p in paths] == ["grid.csv", "grid.png", "grid.md"]
    rows = read_csv(paths[0])
    assert list(rows[0]) == GRID_COLUMNS and len(rows) == 15
    assert {r["parameter"] for r in rows} == {"pitch_deg", "depth_mm", "length_mm"}
    lengths = sorted({float(r["length_mm"]) for r in rows if r["parameter"] == "length_mm"})
    assert lengths == [21.0, 23.0, 25.0, 27.0, 29.0]


def test_grid_lab_centres_the_stroke_and_fits_the_longest_one_in_the_container(lab: LabConfig) -> None:
    wide = grid.lab_for_length(lab, 29.0)
    station_x = lab.locations.scoop_station.x_m
    assert wide.locations.scoop_start.x_m == pytest.approx(station_x - 0.0145)
    assert wide.container.inner_radius_mm >= 14.5 + 6.0
    assert grid.lab_for_length(lab, 25.0).container == lab.container


@pytest.mark.simtime
async def test_device_source_weighs_a_free_flowing_scoop_through_the_tared_vial(lab: LabConfig) -> None:
    devices = build_devices(lab, LIBRARY.get("sand"), LoopClock(), seed=5)
    source = DeviceScoopSource(lab, devices)
    await source.prepare()
    measured = await source.trial(25.0, 15.0, 25.0)  # sand keeps no heap at 40°: a low pitch fills
    assert devices.sim is not None
    scooped = [e for e in devices.sim.world.events if e.kind == "scoop"][-1].detail["mass_mg"]
    await source.finish()
    assert measured.mass_mg == pytest.approx(scooped, abs=2.0)
    assert measured.p_fill > lab.scoop.t_empty


def test_disjoint_fill_ranges_fall_back_to_the_mass_criterion_when_allowed_and_say_so() -> None:
    samples = {"a": [(5.0, 10.0), (9.0, 30.0)], "b": [(12.0, 25.0), (20.0, 40.0)]}
    choice = choose_t_empty(samples, allow_infeasible=True)
    assert "highest minimum is 12.00 %" in choice.infeasible and choice.feasible_range == (12.0, 9.0)
    assert choice.t_empty == 6.0 and choice.guaranteed == ("a", "b")  # the smallest t that guarantees both
    assert choose_t_empty({"a": [(5.0, 10.0), (9.0, 30.0)]}).infeasible == ""
