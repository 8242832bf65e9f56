"""The DEM-against-model table: the model is evaluated on the same eqn (1) stroke the DEM ran."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from powderbot.controller.research.experiments.dem import compare
from powderbot.drivers.sim import physics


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


DATA = Path(__file__).resolve().parents[1] / "drivers" / "sim" / "dem_data" / "scoop.csv"
# The residual each powder is allowed against the committed DEM records (max |model − DEM| / DEM over
# the settings of each factor), as measured when the model was refitted (docs/simulation.md). SiO₂ is
# the powder the level was fitted on; sugar and NaCl are the two whose DEM needs SJKR cohesion to
# reach their angle of repose, and whose coarse cohesive spheres pile a taller heap than the model.
STATED_RESIDUAL_PCT = {"SiO2": 30, "NaHCO3": 40, "flour": 25, "pectin": 30, "semolina": 35, "sugar": 55, "NaCl": 50}


@pytest.fixture(scope="module")
def dem_rows() -> list[compare.Residual]:
    return compare.residuals(DATA)


def test_the_models_fitted_constants_are_what_the_committed_dem_data_give(dem_rows: list[compare.Residual]) -> None:
    at_zero, drop = compare.fit_pitch_shedding(dem_rows)
    assert physics.PITCH_SHEDDING_PER_DEG_AT_ZERO_AOR == pytest.approx(at_zero, rel=0.01)
    assert physics.PITCH_SHEDDING_DROP_PER_AOR_DEG == pytest.approx(drop, rel=0.01)
    assert physics.CARRY_FACTOR == pytest.approx(compare.fit_carry_factor(dem_rows), rel=0.01)


@pytest.mark.parametrize("powder", sorted(STATED_RESIDUAL_PCT))
def test_the_model_stays_within_its_stated_residual_of_the_dem(dem_rows: list[compare.Residual], powder: str) -> None:
    summaries = [s for s in compare.by_factor(dem_rows) if s.powder == powder]
    assert {s.factor for s in summaries} >= {"pitch", "depth"}
    for s in summaries:
        assert s.max_abs_residual_pct <= STATED_RESIDUAL_PCT[powder], s


@pytest.mark.parametrize("powder", sorted(STATED_RESIDUAL_PCT))
def test_mass_falls_with_pitch_in_the_dem_and_in_the_model_at_a_similar_rate(
    dem_rows: list[compare.Residual], powder: str
) -> None:
    pitch = next(s for s in compare.by_factor(dem_rows) if s.powder == powder and s.factor == "pitch")
    assert pitch.dem_slope < 0.0 and pitch.model_slope < 0.0
    assert 0.5 <= pitch.model_slope / pitch.dem_slope <= 1.5, pitch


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
