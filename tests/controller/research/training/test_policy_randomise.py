"""`powderbot policy train --randomise … --held-out-seed N` and `powderbot policy held-out`.

Parsing, one-line usage errors (exit 2), the per-category training worlds, the seeded held-out
world, and the fields of the held-out evaluation's JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from powderbot.controller.cli import policy as policy_cli
from powderbot.controller.cli.main import build_parser, main
from powderbot.controller.research.training import worlds
from powderbot.controller.research.training.env import FlipDispenseEnv
from powderbot.controller.research.training.report import world_mae
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import physics
from powderbot.models.policy import FlipPolicy


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["policy", *argv])


def test_randomise_and_held_out_seed_parse() -> None:
    args = _args("train", "--randomise", "powder,sensor", "--held-out-seed", "7", "--eval-episodes", "0")
    assert policy_cli.randomise_option(args.randomise) == frozenset({"powder", "sensor"})
    assert policy_cli.seed_option(args.held_out_seed) == 7
    assert policy_cli.count_option("--eval-episodes", args.eval_episodes, 0) == 0
    assert policy_cli.randomise_option("all") == frozenset({"powder", "sensor", "balance"})
    assert policy_cli.randomise_option(" balance , powder") == frozenset({"balance", "powder"})
    assert policy_cli.randomise_option("none") == frozenset()
    default = _args("train")
    assert policy_cli.randomise_option(default.randomise) == frozenset()
    assert policy_cli.seed_option(default.held_out_seed) is None
    assert policy_cli.count_option("--eval-episodes", default.eval_episodes, 0) == 50
    held = _args("held-out", "--held-out-seed", "3", "--randomise", "powder", "--no-fixed", "--json")
    assert policy_cli.seed_option(held.held_out_seed) == 3 and held.no_fixed and held.json
    assert policy_cli.randomise_option(held.randomise) == frozenset({"powder"})


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["train", "--randomise", "powder,moon"], "moon"),
        (["train", "--randomise", ""], "randomisation"),
        (["train", "--held-out-seed", "-1"], "-1"),
        (["train", "--held-out-seed", str(2**32)], "2**32"),
        (["train", "--held-out-seed", "x"], "'x'"),
        (["train", "--eval-episodes", "-2"], "-2"),
        (["held-out", "--randomise", "sensors"], "sensors"),
        (["held-out", "--no-fixed"], "--held-out-seed"),
        (["held-out", "--episodes", "0"], "--episodes"),
    ],
)
def test_a_bad_value_is_one_line_and_exit_2(argv: list[str], named: str, capsys: pytest.CaptureFixture[str]) -> None:
    code: int | str | None
    try:
        code = main(["policy", *argv])
    except SystemExit as exc:  # argparse's error: one line (controller/cli/main.py _Parser)
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert named in err[0]


def test_each_category_randomises_only_its_own_parameters() -> None:
    rng = np.random.default_rng(4)
    powder = [worlds.sample_world(rng, frozenset({"powder"})) for _ in range(40)]
    assert all(w.sensor == worlds.NOMINAL.sensor for w in powder)
    assert len({w.dispense.flow_unit_scale for w in powder}) == 40
    assert all(worlds.DR_RANGES["flow_unit_scale"].contains(w.dispense.flow_unit_scale) for w in powder)
    balance = [worlds.sample_world(rng, frozenset({"balance"})) for _ in range(40)]
    assert all(w.dispense == physics.DEFAULT_DISPENSE_PARAMS for w in balance)
    assert {w.sensor.readability_mg for w in balance} == {0.1, 1.0}
    assert all(w.sensor.noise_mg == worlds.NOMINAL_NOISE_MG[w.sensor.readability_mg] for w in balance)
    assert all(w.sensor.settle_lag == 0.0 and w.sensor.zero_offset_sd_mg == 0.0 for w in balance)
    sensor = [worlds.sample_world(rng, frozenset({"sensor"})) for _ in range(40)]
    assert all(w.dispense == physics.DEFAULT_DISPENSE_PARAMS and w.sensor.readability_mg == 0.1 for w in sensor)
    assert all(worlds.SENSOR_RANGES[0.1]["noise_mg"].contains(w.sensor.noise_mg) for w in sensor)
    assert len({w.sensor.noise_mg for w in sensor}) == 40
    assert worlds.sample_world(rng, frozenset()).sensor == worlds.NOMINAL.sensor


def test_all_categories_draw_in_the_historical_order() -> None:
    """Runs trained before the categories existed (`--randomise` on) must see the same worlds."""
    got = worlds.sample_world(np.random.default_rng(11))
    rng = np.random.default_rng(11)
    physics_draws = {name: r.draw(rng) for name, r in worlds.DR_RANGES.items()}
    readability = worlds.READABILITIES_MG[int(rng.integers(2))]
    ranges = worlds.SENSOR_RANGES[readability]
    noise, lag, offset = (
        ranges["noise_mg"].draw(rng),
        worlds.SETTLE_LAG.draw(rng),
        ranges["zero_offset_sd_mg"].draw(rng),
    )
    assert got.dispense == physics.DispenseParams(**physics_draws, packing_sd=physics.PACKING_SD)
    assert got.sensor == worlds.SensorParams(readability, noise, lag, offset)


@pytest.mark.parametrize("spec", ["powder", "sensor", "balance", "powder,sensor,balance", "none"])
def test_the_seeded_held_out_world_lies_outside_every_randomised_range(spec: str) -> None:
    categories = worlds.parse_categories(spec)
    expected = {
        "powder": set(worlds.DR_RANGES),
        "sensor": {"noise_mg", "zero_offset_sd_mg", "settle_lag"},
        "balance": {"readability_mg"},
    }
    for seed in range(8):
        world = worlds.held_out_world(seed, categories)
        outside = set(worlds.outside_training(world))
        wanted = set().union(*(expected[c] for c in (categories or worlds.ALL_CATEGORIES)))
        if world.sensor.readability_mg not in worlds.SENSOR_RANGES:  # no training ranges to be outside of
            wanted -= {"noise_mg", "zero_offset_sd_mg"}
        assert wanted <= outside, (seed, wanted - outside)
        assert world == worlds.held_out_world(seed, categories)  # the seed is the world
        assert 0.0 < world.dispense.shake_release_full < 1.0 and world.dispense.flow_unit_scale > 0.0
    assert worlds.held_out_world(1, categories) != worlds.held_out_world(2, categories)


def test_a_held_out_category_does_not_depend_on_the_others() -> None:
    for seed in range(10):
        every = worlds.held_out_world(seed)
        assert every.dispense == worlds.held_out_world(seed, frozenset({"powder"})).dispense
        assert every.sensor.readability_mg == worlds.held_out_world(seed, frozenset({"balance"})).sensor.readability_mg
    readabilities = {worlds.held_out_world(seed).sensor.readability_mg for seed in range(10)}
    assert readabilities == set(worlds.HELD_OUT_READABILITIES_MG)


def test_the_env_draws_only_the_categories_asked_for() -> None:
    env = FlipDispenseEnv(randomise=frozenset({"balance"}))
    readings = set()
    for seed in range(30):
        env.reset(seed=seed)
        assert env.episode is not None
        assert env.episode.params == physics.DEFAULT_DISPENSE_PARAMS
        assert env.episode.sensor is not None
        readings.add(env.episode.sensor.readability_mg)
    assert readings == {0.1, 1.0}
    with pytest.raises(ValueError, match="moon"):
        FlipDispenseEnv(randomise=frozenset({"moon"}))


def test_the_held_out_eval_reports_training_held_out_and_gap_per_powder(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["policy", "held-out", "--episodes", "3", "--held-out-seed", "5", "--powders", "sugar", "flour", "--json"]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["training_world"]["name"] == "nominal"
    names = [w["name"] for w in result["held_out_worlds"]]
    assert names == [*worlds.HELD_OUT, "held-out-5"]
    assert names[:4] == ["light-loads", "heavy-loads", "strong-release", "weak-release"]
    assert all(w["outside_training"] for w in result["held_out_worlds"])
    assert [p["powder"] for p in result["powders"]] == ["sugar", "flour"]
    for p in result["powders"]:
        assert set(p["held_out_mae_mg"]) == set(names)
        assert p["held_out_mean_mae_mg"] == pytest.approx(np.mean(list(p["held_out_mae_mg"].values())))
        assert p["gap_mg"] == pytest.approx(p["held_out_mean_mae_mg"] - p["training_world_mae_mg"])
    # The training-world figure is the nominal world's, measured independently here.
    policy = FlipPolicy.load(None)
    sugar = builtin_library().get("sugar")
    nominal = world_mae(lambda w, t, g: policy.act(w, t, g).raw, policy.reset, sugar, worlds.NOMINAL, 3, 0)
    assert result["powders"][0]["training_world_mae_mg"] == pytest.approx(nominal)
    # The sticky world (2.5× agglomerates) reaches the evaluation: flour doses differently there. (Which
    # way is the model's to say; on three episodes it is no property of the code.)
    flour = result["powders"][1]
    assert flour["held_out_mae_mg"]["sticky"] != pytest.approx(flour["training_world_mae_mg"])
    every = result["all"]
    assert every["gap_mg"] == pytest.approx(np.mean([p["gap_mg"] for p in result["powders"]]))
    assert every["held_out_mae_mg"]["held-out-5"] == pytest.approx(
        np.mean([p["held_out_mae_mg"]["held-out-5"] for p in result["powders"]])
    )


def test_train_records_the_options_and_writes_the_held_out_eval(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("stable_baselines3")
    argv = ["policy", "train", "--timesteps", "200", "--randomise", "balance,sensor", "--held-out-seed", "9"]
    assert main([*argv, "--eval-episodes", "1", "--runs-dir", str(tmp_path)]) == 0
    (run,) = tmp_path.iterdir()
    config = json.loads((run / "config.json").read_text())["config"]
    assert config["randomise"] == ["balance", "sensor"] and config["held_out_seed"] == 9
    held = json.loads((run / "held_out.json").read_text())
    assert held["model"] == str(run / "flip.onnx") and held["episodes"] == 1
    assert held["held_out_worlds"][-1]["name"] == "held-out-9"
    assert {"training_world_mae_mg", "held_out_mae_mg", "held_out_mean_mae_mg", "gap_mg"} <= set(held["powders"][0])
    assert "held_out.json" in capsys.readouterr().out
