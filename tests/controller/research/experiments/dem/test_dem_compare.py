"""The DEM-against-model table: the model is evaluated on the same eqn (1) stroke the DEM ran."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from powderbot.controller.research.experiments.dem import CENTRE, compare
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import physics
from tests import REPO


def test_the_central_stroke_is_the_sim_labs_reference_stroke() -> None:
    stroke = compare.stroke_for(15.0, 25.0, 40.0)
    assert stroke.penetration_mm == pytest.approx(physics.REFERENCE_PENETRATION_MM)
    assert stroke.chord_mm == pytest.approx(physics.REFERENCE_CHORD_MM, abs=0.05)  # 25·√0.8 = 22.36


def test_residuals_average_the_seeds_and_skip_failed_runs(tmp_path: Path) -> None:
    csv = tmp_path / "scoop.csv"
    csv.write_text(
        "powder,seed,pitch_deg,depth_mm,length_mm,ok,scooped_mg\n"
        "flour,0,40.0,15.0,25.0,True,100.0\n"
        "flour,1,40.0,15.0,25.0,True,140.0\n"
        "flour,2,40.0,15.0,25.0,False,0.0\n"
        "flour,0,20.0,15.0,25.0,True,90.0\n"
    )
    rows = compare.residuals(csv)
    assert [(r.pitch_deg, r.runs) for r in rows] == [(20.0, 1), (40.0, 2)]
    at_40 = rows[1]
    assert at_40.dem_mg == pytest.approx(120.0)
    assert at_40.model_mg == pytest.approx(compare.model_mass_mg("flour", 40.0, 15.0, 25.0))
    assert at_40.residual_mg == pytest.approx(at_40.model_mg - 120.0)
    assert "| flour | 40 | 15 | 25 | 2 | 120 ± 28 |" in compare.markdown(rows)


def test_a_deeper_stroke_is_a_larger_model_scoop() -> None:
    assert compare.model_mass_mg("semolina", 40.0, 17.0, 25.0) > compare.model_mass_mg("semolina", 40.0, 13.0, 25.0)


DATA_DIR = REPO / "drivers" / "sim" / "dem_data"
DATA = DATA_DIR / "scoop.csv"
# What the comparison with the committed DEM records may allow, decided before looking at the residual:
# - only powders whose DEM heap angle is within ±2° of Table 1 are ground truth (the DEM of the others
#   misses their angle of repose, so its trends are not theirs);
# - a model trend may sit SEED_SCATTER_K = 3 standard errors of the DEM's mean away (the DEM's own
#   seed-to-seed scatter per powder), plus the resolution error: how far the 1× DEM's centre scoop is
#   from the finest resolved one (`powderbot sim dem resolution`), as a share of the ratio;
# - the coarse DEM's level (mg) is not compared: it is a coarse-graining artefact; the model's level is
#   bounded by geometry, and the resolved DEM is checked against that bound instead.


@pytest.fixture(scope="module")
def dem_rows() -> list[compare.Residual]:
    return compare.residuals(DATA)


def _ground_truth_powders() -> list[str]:
    cal = json.loads((DATA_DIR / "calibration.json").read_text())
    return sorted(name for name, e in cal.items()
                  if abs(e["achieved_angle_deg"] - e["target_angle_deg"]) <= compare.TABLE1_TOLERANCE_DEG)


def test_the_fitted_pitch_shedding_is_what_the_committed_dem_data_give(dem_rows: list[compare.Residual]) -> None:
    at_zero, drop = compare.fit_pitch_shedding(dem_rows)
    assert physics.PITCH_SHEDDING_PER_DEG_AT_ZERO_AOR == pytest.approx(at_zero, rel=0.01)
    assert physics.PITCH_SHEDDING_DROP_PER_AOR_DEG == pytest.approx(drop, rel=0.01)


def test_sio2_is_among_the_dem_powders_calibrated_to_table_1() -> None:
    assert "SiO2" in _ground_truth_powders()  # else the comparisons below test nothing


def _resolution_error(dem_rows: list[compare.Residual]) -> float:
    centre = next(r for r in dem_rows if r.powder == "SiO2" and (r.pitch_deg, r.depth_mm, r.length_mm) == CENTRE)
    return compare.resolution_error(DATA_DIR / "resolution.jsonl", centre.dem_mg)


@pytest.mark.parametrize("powder", _ground_truth_powders())
def test_the_models_pitch_and_depth_trends_are_within_the_dems_scatter_and_resolution_error(
    dem_rows: list[compare.Residual], powder: str
) -> None:
    trends = [t for t in compare.relative_trends(dem_rows, _resolution_error(dem_rows)) if t.powder == powder]
    assert {t.factor for t in trends} == {"pitch", "depth"} and len(trends) == 8
    assert all(t.ok for t in trends), [t for t in trends if not t.ok]


def test_the_resolved_dem_scoops_fit_in_the_cavity_plus_a_full_heap(dem_rows: list[compare.Residual]) -> None:
    # The bound the model keeps is checked on the data: in bulk volume at the DEM bed's own density,
    # every resolved (≤ 0.5×) scoop of SiO₂, the centre and each grid end run so far, holds no more
    # than cavity + heap, within 3 of the DEM's seed-to-seed standard deviations.
    finest = compare.finest_resolution_records(DATA_DIR / "resolution.jsonl")
    resolved = {setting: (mg, bulk) for setting, (scale, mg, bulk) in finest.items() if scale <= 0.5}
    assert CENTRE in resolved
    m = builtin_library().get("SiO2")
    allowed = 1.0 + compare.SEED_SCATTER_K * compare.pooled_relative_sd(dem_rows, "SiO2")
    over = {setting: mg / bulk for setting, (mg, bulk) in resolved.items()
            if mg / bulk > physics.carry_bound_mm3(m) * allowed}
    assert not over, f"resolved scoops above the bound (mm³): {over}"


def test_the_models_trends_are_within_counting_noise_of_the_resolved_dem(dem_rows: list[compare.Residual]) -> None:
    # Each grid end run at the finest scale, relative to the resolved centre, against the model's
    # ratio. The gap allowed is 3 standard errors of sphere-counting noise (the 1× sweep's seed scatter
    # scaled by √(spheres at 1× / spheres in the record)): a bound from the count, written down after
    # the first four ends were seen (docs/simulation.md says so), and binding on every record added.
    resolved = compare.resolved_records(DATA_DIR / "resolution.jsonl")
    trends = compare.resolved_trends(resolved, compare.pooled_relative_sd(dem_rows, "SiO2"),
                                     compare.coarse_bowl_spheres(DATA_DIR / "scoop.jsonl"))
    assert {(t.factor, t.level) for t in trends} >= {("pitch", 20.0), ("pitch", 60.0), ("depth", 13.0), ("depth", 17.0)}
    assert all(0.0 < t.allowed < 0.15 for t in trends), trends  # resolved records: a sharp test, not a loose one
    assert all(t.ok for t in trends), [t for t in trends if not t.ok]


def test_a_resolved_trend_fails_when_the_model_misses_it_by_more_than_the_counting_noise() -> None:
    centre = compare.ResolvedRecord(CENTRE, 0.35, 4.5, 200.0, 600, 1.7)
    end = compare.ResolvedRecord((60.0, 15.0, 25.0), 0.35, 4.5, 200.0, 600, 1.7)  # flat: the model falls 27 %
    coarse = compare.ResolvedRecord((40.0, 17.0, 25.0), 1.0, 6.5, 250.0, 30, 1.6)  # another scale: not compared
    [t] = compare.resolved_trends({CENTRE: centre, end.setting: end, coarse.setting: coarse}, 0.1, 30.0)
    assert (t.factor, t.level, t.dem_ratio) == ("pitch", 60.0, 1.0)
    assert t.dem_se == pytest.approx(math.hypot(0.1 * math.sqrt(30 / 600), 0.1 * math.sqrt(30 / 600)))
    assert not t.ok and t.allowed == pytest.approx(3.0 * t.dem_se)


def test_each_powders_bulk_density_is_the_one_its_dem_bed_was_built_to() -> None:
    # The DEM beds and the simulated lab share the library's typical public bulk densities; the DEM bed
    # reaches its target by construction (particle density from the bed's packing), within 5 %.
    cal = json.loads((DATA_DIR / "calibration.json").read_text())
    lib = builtin_library()
    for name, e in cal.items():
        assert lib.get(name).bulk_density_g_per_cm3 == pytest.approx(e["target_bulk_density_g_cm3"], rel=1e-6), name
        assert e["achieved_bed_bulk_density_g_cm3"] == pytest.approx(e["target_bulk_density_g_cm3"], rel=0.05), name


def test_factor_summaries_split_the_one_factor_grid_and_share_the_centre() -> None:
    rows = [compare.Residual("x", 40.0, 15.0, 25.0, 2, 100.0, 1.0, 110.0),
            compare.Residual("x", 20.0, 15.0, 25.0, 2, 200.0, 1.0, 180.0),
            compare.Residual("x", 40.0, 17.0, 25.0, 1, 120.0, float("nan"), 120.0)]
    by = {s.factor: s for s in compare.by_factor(rows)}
    assert by["pitch"].settings == 2 and by["depth"].settings == 2 and by["length"].settings == 1
    assert by["pitch"].mean_residual_pct == pytest.approx((10.0 - 10.0) / 2)
    assert by["pitch"].max_abs_residual_pct == pytest.approx(10.0)
    assert by["pitch"].dem_slope == pytest.approx(-5.0) and by["depth"].model_slope == pytest.approx(5.0)
    assert "| x | pitch | 2 | +0 % | 10 % | -5.00 mg/° | -3.50 mg/° |" in compare.factor_markdown(list(by.values()))


def test_release_residuals_replay_the_dems_own_actions_on_the_model(tmp_path: Path) -> None:
    acts = [{"pitch_deg": 12.0, "shake_mm": 5.0, "released_mg": 10.0},
            {"pitch_deg": 40.0, "shake_mm": 15.0, "released_mg": 30.0}]
    lines = [
        {"ok": True, "powder": "SiO2", "result": {"scooped_mg": 200.0, "actions": acts}},
        {"ok": False, "powder": "SiO2", "result": {"scooped_mg": 100.0, "actions": acts}},  # failed: skipped
        {"ok": True, "powder": "SiO2", "result": {"scooped_mg": 100.0, "actions": []}},  # no episode: skipped
    ]
    f = tmp_path / "scoop.jsonl"
    f.write_text("\n".join(json.dumps(x) for x in lines) + "\n{torn")
    (row,) = compare.release_residuals(f)
    assert (row.powder, row.episodes, row.load_mg, row.final_pitch_deg) == ("SiO2", 1, 200.0, 40.0)
    assert row.dem_released_pct == pytest.approx(20.0)
    assert row.model_released_pct == pytest.approx(100.0 * compare.model_release_mg("SiO2", 200.0, acts) / 200.0)
    assert 0.0 < row.model_released_pct <= 100.0  # tilting sand to 40° pours some of it, never more than the load
