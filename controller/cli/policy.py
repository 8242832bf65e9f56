"""`powderbot policy train|export|eval`: the Random FLIP dispensing policy.

`train` and `export` need the optional `train` extra (torch, stable-baselines3, gymnasium, onnx);
`eval` runs the ONNX policy and the scripted baseline on the runtime dependencies alone.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from powderbot.drivers.errors import ConfigError


def register(subparsers: argparse._SubParsersAction) -> None:
    policy = subparsers.add_parser("policy", help="train, export and evaluate the FLIP dispensing policy")
    sub = policy.add_subparsers(dest="policy_command", metavar="POLICY_COMMAND", required=True)

    train = sub.add_parser("train", help="train Random FLIP with SAC in the simulated dispensing model")
    train.add_argument("--timesteps", type=int, default=60_000, help="environment steps (default 60000)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--runs-dir", type=Path, default=Path("runs"), help="parent of the run folder")
    train.add_argument(
        "--loads",
        choices=("range", "scoop-loop"),
        default="range",
        help="spoon loads: uniform over the accepted fill range (default) or what the scoop loop accepts",
    )
    train.add_argument(
        "--dual-share",
        type=float,
        default=0.0,
        help="share of episodes dispensed at the speed dual velocity would pick (default 0: random speed)",
    )
    train.add_argument(
        "--memory",
        action="store_true",
        help="give the actor the previous observation and action as well (one step of history)",
    )
    train.set_defaults(func=_run_train)

    export = sub.add_parser("export", help="write a run's deterministic actor as ONNX")
    export.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    export.add_argument("--out", type=Path, default=Path("models/flip_random.onnx"))
    export.set_defaults(func=_run_export)

    ev = sub.add_parser("eval", help="MAE of the ONNX policy and the scripted baseline on one powder")
    ev.add_argument("--material", required=True, help="powder name or alias")
    ev.add_argument("--materials", type=Path, default=None, help="TOML file with extra [[material]] tables")
    ev.add_argument("--target-mg", type=float, required=True)
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument(
        "--speed",
        choices=("dual", "slow", "fast", "both"),
        default="dual",
        help="dispensing speed profile: dual (default) picks slow or fast from the scoop loop's final pitch "
        "as a weighing does; slow or fast fixes one; both alternates them",
    )
    ev.add_argument("--model", type=Path, default=None, help="ONNX file (default: the shipped model)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(func=_run_eval)


def _run_train(args: argparse.Namespace) -> int:
    try:
        from powderbot.models.training.train import TrainConfig, train
    except ImportError as exc:
        raise ConfigError(f"training needs the 'train' extra (pip install 'powderbot[train]'): {exc}") from None
    command = "powderbot " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    if args.timesteps < 1 or not 0.0 <= args.dual_share <= 1.0:
        raise ConfigError("--timesteps must be ≥ 1 and --dual-share within [0, 1]")
    config = TrainConfig(
        seed=args.seed,
        total_timesteps=args.timesteps,
        load_source=args.loads,
        dual_speed_share=args.dual_share,
        memory=args.memory,
    )
    run_dir = train(config, args.runs_dir, command)
    print(f"run directory: {run_dir}")
    return 0


def _run_export(args: argparse.Namespace) -> int:
    try:
        from powderbot.models.training.export import export_run
    except ImportError as exc:
        raise ConfigError(f"export needs the 'train' extra (pip install 'powderbot[train]'): {exc}") from None
    if not (args.run_dir / "model.zip").is_file():
        raise ConfigError(f"{args.run_dir}: no model.zip (not a finished training run)")
    export_run(args.run_dir, args.out)
    print(f"wrote {args.out}")
    return 0


def _run_eval(args: argparse.Namespace) -> int:
    from powderbot.drivers.lab.materials import library_with
    from powderbot.models.baseline_policy import ProportionalBaseline
    from powderbot.models.policy import FlipPolicy
    from powderbot.models.training.evaluate import evaluate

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
