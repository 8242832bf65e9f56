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
            domain.new_episode(rng, [flour], load_source="scoop-loop", dual_speed_share=1.0).velocity for _ in range(10)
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


def test_the_mass_source_spans_15_to_300_mg_log_uniformly_and_always_above_the_goal() -> None:
    assert domain.LOAD_RANGE_MG == (15.0, 300.0) and "mass" in domain.LOAD_SOURCES
    rng = np.random.default_rng(11)
    for name in ("SiO2", "flour"):
        material = LIBRARY.get(name)
        masses = []
        for goal in (10.0, 15.0, 20.0):
            for _ in range(150):
                draw = domain.mass_load(material, rng, goal)
                mass = draw.load.mass_mg(material)
                assert max(15.0, goal + domain.LOAD_MARGIN_MG) - 1e-9 <= mass <= 300.0 + 1e-9
                assert sum(draw.load.lumps_mg) <= 0.5 * mass + 1e-9  # lumps are at most half of a load
                assert 20.0 <= draw.scoop_pitch_deg <= 60.0
                masses.append(mass)
        logs = np.log(masses)
        # Log-uniform: the whole range is reached, and as many loads lie below the geometric mean as above.
        assert min(masses) < 30.0 and max(masses) > 250.0, name
        assert 0.4 < np.mean(logs < np.log(np.sqrt(25.0 * 300.0))) < 0.6, name
    # A goal near the top of the lab's range still gets a load it can dose.
    big = domain.mass_load(LIBRARY.get("sugar"), np.random.default_rng(0), 48.0)
    assert big.load.mass_mg(LIBRARY.get("sugar")) >= 53.0 - 1e-9


class _RecordingRng:
    """Records the arguments of the σ and error draws of `noisy_estimate`."""

    def __init__(self, sd: float) -> None:
        self.sd = sd
        self.uniform_args: tuple[float, ...] = ()
        self.normal_args: tuple[float, ...] = ()

    def uniform(self, lo: float, hi: float) -> float:
        self.uniform_args = (lo, hi)
        return self.sd

    def normal(self, mean: float, sd: float) -> float:
        self.normal_args = (mean, sd)
        return mean + sd  # one σ high


def test_the_load_estimates_error_sd_is_drawn_within_its_range() -> None:
    assert domain.LOAD_ESTIMATE_SD_RANGE == (0.0, 0.4)
    fake = _RecordingRng(0.3)
    estimate = domain.noisy_estimate(100.0, fake)  # type: ignore[arg-type]
    assert fake.uniform_args == domain.LOAD_ESTIMATE_SD_RANGE
    assert fake.normal_args == (0.0, 0.3)
    assert estimate == pytest.approx(100.0 * np.exp(0.3))
    # Over many episodes: a log-normal factor, unbiased in log, of spread √E[σ²] = 0.4/√3, never exact and never wild.
    rng = np.random.default_rng(3)
    ratios = np.log([domain.noisy_estimate(80.0, rng) / 80.0 for _ in range(4000)])
    hi = domain.LOAD_ESTIMATE_SD_RANGE[1]
    assert abs(ratios.mean()) < 0.02
    assert ratios.std() == pytest.approx(hi / np.sqrt(3.0), rel=0.08)
    assert np.max(np.abs(ratios)) < 5.0 * hi


def test_mass_episodes_carry_the_estimate_in_their_context_and_draw_wide_goals_too() -> None:
    rng = np.random.default_rng(6)
    episodes = [domain.new_episode(rng, load_source="mass") for _ in range(120)]
    for e in episodes:
        true = e.load.mass_mg(e.material)
        assert true >= e.goal_mg + domain.LOAD_MARGIN_MG - 1e-9
        assert e.load_estimate_mg is not None and e.context.load_mg == e.load_estimate_mg
        assert (e.context.start_mg, e.context.velocity) == (0.0, e.velocity)
        assert domain.WIDE_GOAL_RANGE_MG[0] <= e.goal_mg <= domain.WIDE_GOAL_RANGE_MG[1]
    narrow = [e for e in episodes if domain.GOAL_RANGE_MG[0] <= e.goal_mg <= domain.GOAL_RANGE_MG[1]]
    assert 0.5 < len(narrow) / len(episodes) < 0.9  # 70 % from the Tables' range, the rest across 5–50 mg
    # The other sources hand the policy the true load.
    plain = domain.new_episode(np.random.default_rng(6))
    assert plain.load_estimate_mg is None and plain.context.load_mg == plain.load.mass_mg(plain.material)


@pytest.mark.parametrize("name", ["sugar", "pectin", "flour"])
def test_an_aimed_load_never_exceeds_what_the_worlds_spoon_holds(name: str) -> None:
    # The light-loads world's spoon holds a third: an evaluation episode there is handed at most
    # that (a larger load would spill at the first tilt and count as the policy's overshoot).
    material = LIBRARY.get(name)
    light = physics.DispenseParams(carry_scale=1 / 3)
    bound_mg = physics.carry_bound_mm3(material, light) * material.density_mg_per_mm3
    light_loads = [domain.aimed_load(material, np.random.default_rng([0, i]), 15.0, light).load.mass_mg(material)
                   for i in range(40)]
    assert max(light_loads) <= bound_mg + 1e-6 and min(light_loads) >= 18.75 - 1e-6
    assert sum(m >= bound_mg - 1e-6 for m in light_loads) > 10  # the cap binds: the band reaches past it
    # In the nominal world the band (20–90 mg) lies under the bound: the same draws as before the cap.
    nominal = [domain.aimed_load(material, np.random.default_rng([0, i]), 15.0).load.mass_mg(material)
               for i in range(40)]
    assert max(nominal) < physics.carry_bound_mm3(material) * material.density_mg_per_mm3
    assert len(set(round(m, 6) for m in nominal)) == 40
