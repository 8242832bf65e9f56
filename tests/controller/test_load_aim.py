"""The scoop judged by its load: fill → mass, the band the camera can judge, and the verdicts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from powderbot.controller.lab.config import ScoopConfig
from powderbot.controller.load_aim import aimed_band, classify_load, estimated_mass_mg, load_estimate_mg
from powderbot.controller.scoop_loop import ScoopVerdict
from powderbot.drivers.errors import ConfigError
from powderbot.drivers.lab.materials import builtin_library
from powderbot.models.load_bands import LoadBand, LoadBands

SCOOP = ScoopConfig()  # 0.21 %/mm³, saturating at 27 %
SUGAR, FLOUR = builtin_library().get("sugar"), builtin_library().get("flour")


def test_the_same_fill_is_more_mass_for_a_denser_powder() -> None:
    sugar = estimated_mass_mg(10.5, SUGAR.bulk_density_g_per_cm3, SCOOP)
    flour = estimated_mass_mg(10.5, FLOUR.bulk_density_g_per_cm3, SCOOP)
    assert sugar == pytest.approx(50.0 * SUGAR.bulk_density_g_per_cm3)  # 10.5 % / 0.21 = 50 mm³
    assert flour is not None and sugar is not None and sugar > flour


def test_a_saturated_reading_has_no_mass() -> None:
    assert estimated_mass_mg(26.9, 1.0, SCOOP) is not None
    assert estimated_mass_mg(27.0, 1.0, SCOOP) is None


def _band(lo: float, hi: float) -> LoadBand:
    return LoadBand(lo, hi, "fast", 0.8, "sugar")


def test_the_band_is_capped_where_the_camera_still_sees_the_mass() -> None:
    aimed = aimed_band(_band(40.0, 200.0), 15.0, FLOUR.bulk_density_g_per_cm3, SCOOP)
    assert aimed.visible_max_mg == pytest.approx(27.0 / 0.21 * FLOUR.bulk_density_g_per_cm3)
    assert aimed.hi_mg == pytest.approx(aimed.visible_max_mg) and aimed.lo_mg == 40.0


def test_the_band_never_starts_below_the_dose() -> None:
    assert aimed_band(_band(20.0, 90.0), 30.0, 1.0, SCOOP).lo_mg == pytest.approx(37.5)


def test_a_narrow_band_is_widened_upward() -> None:
    aimed = aimed_band(_band(20.0, 23.0), 15.0, 1.0, SCOOP)
    assert aimed.lo_mg == pytest.approx(18.75 + 1.25) or aimed.lo_mg == pytest.approx(20.0)
    assert aimed.hi_mg == pytest.approx(aimed.lo_mg * 1.6)


@pytest.mark.parametrize(
    ("mass", "verdict"),
    [(39.9, ScoopVerdict.UNDER), (40.0, ScoopVerdict.ACCEPTED), (80.0, ScoopVerdict.ACCEPTED),
     (80.1, ScoopVerdict.OVER), (None, ScoopVerdict.OVER)],
)  # fmt: skip
def test_verdicts_by_mass(mass: float | None, verdict: ScoopVerdict) -> None:
    band = aimed_band(_band(40.0, 80.0), 15.0, 1.6, SCOOP)  # sand: the camera sees up to 206 mg
    assert classify_load(mass, band) is verdict


def test_a_saturated_reading_is_enough_when_the_camera_cannot_see_the_band() -> None:
    band = aimed_band(_band(120.0, 200.0), 50.0, FLOUR.bulk_density_g_per_cm3, SCOOP)  # sees ≤ 75 mg
    assert classify_load(None, band) is ScoopVerdict.ACCEPTED
    assert classify_load(60.0, band) is ScoopVerdict.UNDER


def test_the_policy_is_told_the_fill_mass_else_the_prediction_else_the_visible_least() -> None:
    band = aimed_band(_band(40.0, 80.0), 15.0, 1.0, SCOOP)
    assert load_estimate_mg(55.0, band, 90.0) == 55.0
    assert load_estimate_mg(None, band, 300.0) == 300.0
    assert load_estimate_mg(None, band, None) == pytest.approx(band.visible_max_mg)


def _table(tmp_path: Path, fast: list[list[float]], slow: list[list[float]]) -> Path:
    data = {
        "model_sha256": "0" * 64, "targets_mg": [10.0, 20.0], "loads_mg": [20.0, 40.0, 80.0, 160.0],
        "powders": {"sugar": {"angle_of_repose_deg": 30.93, "bulk_density_g_per_cm3": 0.84,
                              "particle_size_um": 500.0, "error_mg": {"fast": fast, "slow": slow}}},
    }  # fmt: skip
    path = tmp_path / "bands.json"
    path.write_text(json.dumps(data))
    return path


def test_the_band_is_the_contiguous_loads_near_the_best_and_the_better_profile(tmp_path: Path) -> None:
    fast = [[9.0, 1.0, 1.1, 4.0], [9.0, 1.0, 1.2, 4.0]]
    slow = [[9.0, 1.5, 1.4, 2.0], [9.0, 1.5, 1.4, 2.0]]
    bands = LoadBands.load(_table(tmp_path, fast, slow))
    band = bands.band(SUGAR, 15.0)
    assert (band.lo_mg, band.hi_mg, band.profile) == (40.0, 80.0, "fast")
    assert band.expected_error_mg == pytest.approx(1.0)


def test_slow_wins_where_it_doses_better(tmp_path: Path) -> None:
    fast = [[9.0, 3.0, 3.1, 4.0], [9.0, 3.0, 3.2, 4.0]]
    slow = [[9.0, 1.5, 1.4, 2.0], [9.0, 1.5, 1.4, 2.0]]
    band = LoadBands.load(_table(tmp_path, fast, slow)).band(SUGAR, 15.0)
    assert band.profile == "slow" and band.lo_mg == 40.0 and band.hi_mg == 80.0


def test_a_profile_worse_at_every_load_does_not_win_by_being_evenly_worse(tmp_path: Path) -> None:
    # slow is within its own slack of its best over 40–160 mg, fast only over 40 mg, but fast's 0.8 mg
    # is the better dose: one limit (the best of any profile + slack) judges both curves.
    fast = [[9.0, 0.8, 1.5, 4.0], [9.0, 0.8, 1.5, 4.0]]
    slow = [[9.0, 1.6, 1.6, 1.7], [9.0, 1.6, 1.6, 1.7]]
    band = LoadBands.load(_table(tmp_path, fast, slow)).band(SUGAR, 15.0)
    assert band.profile == "fast" and band.expected_error_mg == pytest.approx(0.8)


def test_a_table_of_another_model_is_refused(tmp_path: Path) -> None:
    bands = LoadBands.load(_table(tmp_path, [[1.0] * 4] * 2, [[1.0] * 4] * 2))
    model = tmp_path / "m.onnx"
    model.write_bytes(b"not the measured model")
    with pytest.raises(ConfigError, match="powderbot policy bands"):
        bands.check_model(model)


def test_a_table_with_the_wrong_shape_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="error table"):
        LoadBands.load(_table(tmp_path, [[1.0] * 3] * 2, [[1.0] * 4] * 2))


def test_the_shipped_table_belongs_to_the_shipped_policy() -> None:
    from powderbot.models.load_bands import shipped_bands_path
    from powderbot.models.policy import shipped_model_path

    bands = LoadBands.load(shipped_bands_path())
    bands.check_model(shipped_model_path())
    assert set(bands.targets_mg) >= {15.0, 20.0} and np.all(np.diff(bands.loads_mg) > 0)
