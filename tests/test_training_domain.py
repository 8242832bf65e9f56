"""Where evaluation episodes come from: the scoop loop's accepted loads and the dual-velocity pairing."""

from __future__ import annotations

import numpy as np
import pytest

from powderbot.controller.lab.config import ScoopConfig, VelocityConfig
from powderbot.controller.research.training import domain, worlds
from powderbot.controller.research.training.evaluate import episode_velocity
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import physics

LIBRARY = builtin_library()


def _draws(name: str, n: int = 40) -> list[domain.LoadDraw]:
    rng = np.random.default_rng(4)
    return [domain.scoop_loop_load(LIBRARY.get(name), rng) for _ in range(n)]


@pytest.mark.parametrize("name", ["SiO2", "sugar", "NaCl", "semolina", "NaHCO3", "pectin", "flour"])
def test_scoop_loop_loads_are_accepted_or_over_scoops_the_loop_could_not_correct(name: str) -> None:
    cfg = ScoopConfig()
    material = LIBRARY.get(name)
    for draw in _draws(name):
        fill = physics.fill_fraction_percent(draw.load.volume_mm3(material))
        assert cfg.pitch_min_deg <= draw.scoop_pitch_deg <= cfg.pitch_max_deg
        assert fill >= cfg.t_empty
        if fill > cfg.t_clumps:  # handed over at the limit, as the controller does (Algorithm 2, over side)
            assert draw.scoop_pitch_deg == cfg.pitch_max_deg or draw.scoop_depth_mm < cfg.depth_init_mm


def test_an_over_scoop_is_dispensed_at_the_loops_limit_instead_of_failing() -> None:
    cfg = ScoopConfig(t_empty=2.0, t_clumps=3.0)  # every scoop is an over-scoop
    draw = domain.scoop_loop_load(LIBRARY.get("flour"), np.random.default_rng(0), cfg)
    assert draw.scoop_pitch_deg == cfg.pitch_max_deg
    assert physics.fill_fraction_percent(draw.load.volume_mm3(LIBRARY.get("flour"))) > cfg.t_clumps


def test_cohesive_powders_end_the_loop_at_a_steeper_pitch_than_free_flowing_ones() -> None:
    sand = [d.scoop_pitch_deg for d in _draws("SiO2")]
    flour = [d.scoop_pitch_deg for d in _draws("flour")]
    assert np.mean(flour) > np.mean(sand)


def test_a_loop_that_can_never_accept_says_so() -> None:
    impossible = ScoopConfig(t_empty=physics.FILL_MAX_PERCENT + 1.0, t_clumps=physics.FILL_MAX_PERCENT + 4.0)
    with pytest.raises(RuntimeError, match="SiO2"):
        domain.scoop_loop_load(LIBRARY.get("SiO2"), np.random.default_rng(0), impossible)


def test_episode_velocity_follows_the_dual_rule_or_the_fixed_profile() -> None:
    cfg = VelocityConfig()
    slow, fast = cfg.slow[0], cfg.fast[0]
    assert episode_velocity("dual", 0, 35.0, cfg) == slow
    assert episode_velocity("dual", 0, 40.0, cfg) == fast
    assert [episode_velocity("both", i, 25.0, cfg) for i in range(3)] == [slow, fast, slow]
    assert episode_velocity("fast", 1, 25.0, cfg) == fast
    with pytest.raises(ValueError, match="unknown speed"):
        episode_velocity("medium", 0, 25.0, cfg)


def test_training_episodes_at_full_dual_share_use_the_dual_pairing(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = VelocityConfig()
    flour = LIBRARY.get("flour")
    for pitch, expected in ((35.0, cfg.slow[0]), (45.0, cfg.fast[0])):
        load = domain.LoadDraw(physics.SpoonLoad(100.0), pitch, 15.0)
        monkeypatch.setattr(domain, "scoop_loop_load", lambda *a, _load=load, **k: _load)
        rng = np.random.default_rng(9)
        speeds = [
            domain.new_episode(rng, [flour], load_source="scoop-loop", dual_speed_share=1.0).velocity
            for _ in range(10)
        ]
        assert np.allclose(speeds, expected), (pitch, speeds)


def test_training_episodes_without_dual_share_draw_both_speeds_and_goals_in_range() -> None:
    rng = np.random.default_rng(2)
    episodes = [domain.new_episode(rng) for _ in range(200)]
    assert {round(e.velocity, 2) for e in episodes} == {0.25, 0.4}
    assert all(domain.GOAL_RANGE_MG[0] <= e.goal_mg <= domain.GOAL_RANGE_MG[1] for e in episodes)


def test_randomised_training_episodes_draw_physics_and_balance_and_nominal_ones_do_not() -> None:
    rng = np.random.default_rng(5)
    randomised = [domain.new_episode(rng, randomise_world=True) for _ in range(60)]
    assert len({e.params for e in randomised}) == 60
    assert {e.sensor.readability_mg for e in randomised if e.sensor} == {0.1, 1.0}
    assert all(e.model.params is e.params for e in randomised)  # the physics sees the drawn constants
    nominal = [domain.new_episode(np.random.default_rng(5)) for _ in range(3)]
    assert all(e.params == physics.DispenseParams() and e.sensor == worlds.NOMINAL.sensor for e in nominal)


def test_the_scoop_loop_scoops_with_the_worlds_packing() -> None:
    sugar = LIBRARY.get("sugar")
    loose = physics.DispenseParams(packing_mean=0.62, packing_sd=0.0)
    dense = physics.DispenseParams(packing_mean=0.98, packing_sd=0.0)
    a = domain.scoop_loop_load(sugar, np.random.default_rng(1), dispense_params=loose)
    b = domain.scoop_loop_load(sugar, np.random.default_rng(1), dispense_params=dense)
    assert (a.scoop_pitch_deg, a.load.powder_mm3) != (b.scoop_pitch_deg, b.load.powder_mm3)
