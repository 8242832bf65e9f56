"""The DEM-against-model table: the model is evaluated on the same eqn (1) stroke the DEM ran."""

from __future__ import annotations

from pathlib import Path

import pytest

from powderbot.controller.experiments.dem import compare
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
