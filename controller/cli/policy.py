"""`powderbot policy train|export|eval|held-out`: the Random FLIP dispensing policy.

`train` and `export` need the optional `train` extra (torch, stable-baselines3, gymnasium, onnx);
`eval` (the ONNX policy against the scripted baseline) and `held-out` (training world against
held-out worlds, per powder) run on the runtime dependencies alone.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from powderbot.controller.cli.arg_types import seed_int
from powderbot.controller.cli.common import integer, json_parent, materials_parent, number, seed_parent, use
from powderbot.drivers.errors import ConfigError

RANDOMISE_HELP = (
    "domain randomisation, drawn per episode: a comma-separated subset of powder (the dispensing physics' "
    "uncertain constants: hysteresis, flow unit, shake release, overrun, bowl hold, lump roll-off, packing), "
    "balance (which of the lab's balances reads: 0.1 or 1 mg) and sensor (that balance's draft noise, zero "
    "offset and settle lag), or all, or none (default none: the nominal world). The powder itself (AoR, "
    "density, size) is always drawn. Ranges and their reasons: controller/research/training/worlds.py, docs/policy.md"
)
ALGORITHMS = ("sac", "recurrent-ppo")  # training.train.ALGORITHMS, which the parser cannot import (torch)
HELD_OUT_SEED_HELP = (
    "also judge the policy in a world drawn from this seed beyond the training ranges (every parameter of "
    "the randomised categories, or of all of them, lies outside its range; the same seed, the same world)"
)


def randomise_option(text: str) -> frozenset[str]:
    """--randomise as categories; a bad name is a ConfigError (one line, exit 2), checked when the command runs."""
    from powderbot.controller.research.training.worlds import parse_categories

    try:
        return parse_categories(text)
    except ValueError as exc:
        raise ConfigError(f"--randomise: {exc}") from None


def count_option(name: str, text: str, minimum: int) -> int:
    """An integer option ≥ `minimum`, or a ConfigError naming the option and the value."""
    try:
        value = int(text)
    except ValueError:
        raise ConfigError(f"{name}: not an integer: {text!r}") from None
    if value < minimum:
        raise ConfigError(f"{name} must be ≥ {minimum}, got {value}")
    return value


def seed_option(text: str | None) -> int | None:
    """--held-out-seed: None, or a seed as `arg_types.seed_int` takes it (else a ConfigError naming it)."""
    if text is None:
        return None
    try:
        return seed_int(text)
    except argparse.ArgumentTypeError as exc:
        raise ConfigError(f"--held-out-seed: {exc}") from None


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    policy = subparsers.add_parser("policy", help="train, export and evaluate the FLIP dispensing policy")
    sub = policy.add_subparsers(dest="policy_command", metavar="POLICY_COMMAND", required=True)

    train = sub.add_parser(
        "train",
        help="train Random FLIP with SAC in the simulated dispensing model",
        description="Train Random FLIP (SAC with an MLP actor, or RecurrentPPO with an LSTM actor) in the "
        "simulated dispensing model. With --randomise the episodes also draw powder physics, balance and/or "
        "sensor parameters within physical ranges; the run is then judged in the training world and in "
        "held-out worlds it never saw (--held-out-seed, --eval-episodes). Writes a run folder under --runs-dir: "
        "config.json (the command included), model.zip, episodes.csv and curve.png.",
    )
    train.add_argument(
        "--algorithm",
        choices=ALGORITHMS,
        default="sac",
        help="sac: SAC (stable-baselines3), MLP actor; recurrent-ppo: RecurrentPPO (sb3-contrib), LSTM actor "
        "(default sac; why: docs/decisions/0002-flip-policy-algorithm.md)",
    )
    train.add_argument(
        "--timesteps", type=integer(1, 1_000_000_000), default=60_000, help="environment steps (default 60000)"
    )
    use(train, seed_parent(0))
    train.add_argument("--runs-dir", type=Path, default=Path("runs"), help="parent of the run folder")
    train.add_argument(
        "--loads",
        choices=("range", "scoop-loop", "mass"),
        default="range",
        help="spoon loads: uniform over the accepted fill range (default), what Algorithm 2's scoop loop accepts, "
        "or any mass from a near-empty spoon to an over-scoop (mass: 15–300 mg, with the controller's "
        "load estimate off by up to 40 %%)",
    )
    train.add_argument("--dual-share",
        type=number(0, 1),
        default=0.0,
        help="share of episodes dispensed at the speed dual velocity would pick (default 0: random speed)",
    )
    train.add_argument(
        "--memory",
        action="store_true",
        help="give the actor the previous observation and action as well (one step of history)",
    )
    train.add_argument(
        "--net-arch",
        type=integer(1, 65_536),
        nargs="+",
        default=None,
        metavar="WIDTH",
        help="the actor's (and critic's) hidden layer widths (default 128 128)",
    )
    train.add_argument(
        "--randomise",
        nargs="?",
        const="all",
        default="none",
        metavar="CATS",
        help=RANDOMISE_HELP + "; given without a value, all",
    )
    train.add_argument("--held-out-seed", default=None, metavar="N", help=HELD_OUT_SEED_HELP)
    train.add_argument(
        "--max-wall-s",
        type=number(0, None, lo_open=True),
        default=None,
        help="stop learning and save the run after this many wall-clock seconds (default: no limit)",
    )
    train.add_argument(
        "--max-cpu-s",
        type=number(0, None, lo_open=True),
        default=None,
        help="stop learning and save the run after this many seconds of process CPU time (default: no limit)",
    )
    train.add_argument(
        "--resume",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="continue this run folder's model (and SAC's replay buffer) for --timesteps more steps, in a new "
        "run folder; the options must be the run's own (default: a fresh model)",
    )
    train.add_argument(
        "--eval-episodes",
        default="50",
        metavar="N",
        help="after training: export RUN/flip.onnx and write RUN/held_out.json, the error per powder in the "
        "training world (nominal), in the held-out worlds and the gap, N episodes per powder and target "
        "(default 50; 0 skips it)",
    )
    train.set_defaults(func=_run_train)

    export = sub.add_parser("export", help="write a run's deterministic actor as ONNX")
    export.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    export.add_argument("--out", type=Path, default=Path("models/flip_random.onnx"))
    export.set_defaults(func=_run_export)

    bands = sub.add_parser(
        "bands",
        help="measure the policy's error against spoon load: the load bands the scoop loop aims at",
        description="Run the policy through seeded dispensing episodes at fixed loads (20–230 mg), per built-in "
        "powder, target (5–50 mg) and profile, and write the table the scoop loop aims by (the band of loads "
        "the policy doses best from, and the profile to dispense with). The table is stamped with the model's "
        "SHA-256; the controller refuses a table measured on another model.",
    )
    bands.add_argument("--model", type=Path, default=None, help="ONNX file (default: the shipped model)")
    bands.add_argument("--out", type=Path, default=None, help="the table (default: next to the shipped model)")
    bands.add_argument("--episodes", default="40", metavar="N", help="episodes per cell (default 40)")
    bands.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    bands.add_argument("--plot", type=Path, default=None, help="also draw the error-against-load curves (PNG)")
    bands.set_defaults(func=_run_bands)

    ev = sub.add_parser("eval", help="MAE of the ONNX policy and the scripted baseline on one powder")
    ev.add_argument("--material", required=True, help="powder name or alias")
    use(ev, materials_parent(help='TOML file with extra [[material]] tables'))
    ev.add_argument("--target-mg", type=number(0, 100_000, lo_open=True), required=True)
    ev.add_argument("--episodes", type=integer(1, 1_000_000), default=50)
    use(ev, seed_parent(0))
    ev.add_argument(
        "--speed",
        choices=("dual", "slow", "fast", "both"),
        default="dual",
        help="dispensing speed profile: dual (default) picks slow or fast from the scoop loop's final pitch "
        "as a weighing does; slow or fast fixes one; both alternates them",
    )
    ev.add_argument("--model", type=Path, default=None, help="ONNX file (default: the shipped model)")
    use(ev, json_parent(help='print one JSON object'))
    ev.set_defaults(func=_run_eval)

    held = sub.add_parser(
        "held-out",
        help="per powder: the policy's error in the training world, in held-out worlds, and the gap",
        description="Per powder, the MAE (mg, mean of the 15 and 20 mg targets) in the training world (nominal: "
        "the lab's constants), in each held-out world (sticky, slippery, coarse-balance, and with "
        "--held-out-seed one drawn beyond the training ranges) and the gap (held-out mean − training). "
        "Every world runs the same episodes.",
    )
    held.add_argument("--model", type=Path, default=None, help="ONNX file (default: the shipped model)")
    held.add_argument("--held-out-seed", default=None, metavar="N", help=HELD_OUT_SEED_HELP)
    held.add_argument(
        "--randomise",
        default="none",
        metavar="CATS",
        help="the categories the policy was trained with (powder,balance,sensor, all, none): the seeded "
        "world lies beyond their ranges (default none: beyond all of them)",
    )
    held.add_argument("--no-fixed", action="store_true", help="only the seeded world, not the three fixed ones")
    held.add_argument("--episodes", default="50", help="per powder, world and target (default 50)")
    use(held, seed_parent(0, help="the episodes' seed (the same in every world)"))
    held.add_argument("--powders", nargs="+", default=None, help="powder names or aliases (default: the built-ins)")
    use(held, materials_parent(help='TOML file with extra [[material]] tables'))
    use(held, json_parent(help='print one JSON object'))
    held.set_defaults(func=_run_held_out)


TRAIN_MODULES = ("torch", "stable_baselines3", "sb3_contrib", "gymnasium", "onnx")


def _needs_train_extra() -> None:
    """Before any work: every package of the `train` extra importable (they load lazily, deep inside)."""
    import importlib.util

    def absent(name: str) -> bool:
        try:
            return importlib.util.find_spec(name) is None
        except (ImportError, ValueError):  # a broken install, or a module blocked in sys.modules
            return True

    missing = [name for name in TRAIN_MODULES if absent(name)]
    if missing:
        raise ConfigError(
            f"training needs the 'train' extra (pip install 'powderbot[train]'); missing: {', '.join(missing)}"
        )


def _run_train(args: argparse.Namespace) -> int:
    randomise, held_out_seed = randomise_option(args.randomise), seed_option(args.held_out_seed)
    eval_episodes = count_option("--eval-episodes", args.eval_episodes, 0)
    if args.algorithm == "recurrent-ppo" and args.memory:
        raise ConfigError("--memory is for the SAC MLP actor only: an LSTM actor carries its own memory")
    if args.resume is not None and not (args.resume / "model.zip").is_file():
        raise ConfigError(f"--resume {args.resume}: no model.zip (not a finished training run)")
    _needs_train_extra()
    try:
        from powderbot.controller.research.training.train import TrainConfig, train
    except ImportError as exc:
        raise ConfigError(f"training needs the 'train' extra (pip install 'powderbot[train]'): {exc}") from None
    command = "powderbot " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    if args.timesteps < 1 or not 0.0 <= args.dual_share <= 1.0:
        raise ConfigError("--timesteps must be ≥ 1 and --dual-share within [0, 1]")
    extra: dict[str, Any] = {"net_arch": args.net_arch} if args.net_arch else {}
    config = TrainConfig(
        seed=args.seed,
        total_timesteps=args.timesteps,
        load_source=args.loads,
        dual_speed_share=args.dual_share,
        memory=args.memory,
        randomise=tuple(sorted(randomise)),
        held_out_seed=held_out_seed,
        algorithm=args.algorithm,
        max_wall_s=args.max_wall_s,
        max_cpu_s=args.max_cpu_s,
        resume_from=None if args.resume is None else str(args.resume),
        **extra,
    )
    run_dir = train(config, args.runs_dir, command)
    print(f"run directory: {run_dir}")
    if eval_episodes > 0:
        from powderbot.controller.research.training.export import export_run
        from powderbot.controller.research.training.generalisation import generalisation, held_out_worlds, text_table

        onnx = run_dir / "flip.onnx"
        export_run(run_dir, onnx)
        worlds = held_out_worlds(held_out_seed, randomise)
        result = generalisation(onnx, worlds, episodes=eval_episodes, seed=args.seed)
        (run_dir / "held_out.json").write_text(json.dumps(result, indent=2))
        print(text_table(result))
        print(f"wrote {run_dir / 'held_out.json'}")
    return 0


def _run_held_out(args: argparse.Namespace) -> int:
    from powderbot.controller.research.training.generalisation import generalisation, held_out_worlds, text_table
    from powderbot.drivers.lab.materials import library_with

    randomise, held_out_seed = randomise_option(args.randomise), seed_option(args.held_out_seed)
    episodes = count_option("--episodes", args.episodes, 1)
    if args.no_fixed and held_out_seed is None:
        raise ConfigError("--no-fixed leaves no held-out world: give --held-out-seed N")
    if args.model is not None and not args.model.is_file():
        raise ConfigError(f"{args.model}: no such ONNX file")
    library = library_with(args.materials)
    materials = [library.get(n) for n in args.powders] if args.powders else None
    worlds = held_out_worlds(held_out_seed, randomise, fixed=not args.no_fixed)
    result = generalisation(args.model, worlds, episodes=episodes, seed=args.seed, materials=materials)
    print(json.dumps(result, indent=2) if args.json else text_table(result))
    return 0


def _run_bands(args: argparse.Namespace) -> int:
    from powderbot.controller.research.training import bands
    from powderbot.models.load_bands import shipped_bands_path
    from powderbot.models.policy import shipped_model_path

    episodes = count_option("--episodes", args.episodes, 1)
    model = args.model or shipped_model_path()
    if not model.is_file():
        raise ConfigError(f"{model}: no such ONNX file")
    out = args.out or shipped_bands_path()
    table = bands.write(bands.measure(model, episodes, args.seed), out)
    print(bands.text_table(table))
    print(f"wrote {out}")
    if args.plot is not None:
        bands.plot(table, args.plot)
        print(f"wrote {args.plot}")
    return 0


def _run_export(args: argparse.Namespace) -> int:
    _needs_train_extra()
    try:
        from powderbot.controller.research.training.export import export_run
    except ImportError as exc:
        raise ConfigError(f"export needs the 'train' extra (pip install 'powderbot[train]'): {exc}") from None
    if not (args.run_dir / "model.zip").is_file():
        raise ConfigError(f"{args.run_dir}: no model.zip (not a finished training run)")
    export_run(args.run_dir, args.out)
    print(f"wrote {args.out}")
    return 0


def _run_eval(args: argparse.Namespace) -> int:
    from powderbot.controller.research.training.evaluate import evaluate
    from powderbot.drivers.lab.materials import library_with
    from powderbot.models.baseline_policy import ProportionalBaseline
    from powderbot.models.policy import FlipPolicy

    if args.episodes < 1 or args.target_mg <= 0:
        raise ConfigError("--episodes must be ≥ 1 and --target-mg > 0")
    material = library_with(args.materials).get(args.material)
    policy = FlipPolicy.load(args.model)

    def policy_controller(w: float, pitch: float, goal: float) -> tuple[float, float]:
        return policy.act(w, pitch, goal).raw

    common = dict(episodes=args.episodes, seed=args.seed, speed=args.speed)
    result = {
        "policy": evaluate(policy_controller, material, args.target_mg, reset=policy.reset, **common).as_dict(),
        "baseline": evaluate(ProportionalBaseline().act, material, args.target_mg, **common).as_dict(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"{material.name}, target {args.target_mg:g} mg, {args.episodes} episodes, seed {args.seed}, "
        f"speed {args.speed} (slow in {100 * result['policy']['slow_share']:.0f} % of episodes)"
    )
    for name, s in result.items():
        print(
            f"  {name:8s} MAE {s['mean_abs_error_mg']:.2f} mg  std {s['std_mg']:.2f} mg  "
            f"mean error {s['mean_error_mg']:+.2f} mg  steps {s['mean_steps']:.1f}  "
            f"overshoot {100 * s['overshoot_rate']:.0f} %  within 2 mg {100 * s['success_rate']:.0f} %"
        )
    return 0
