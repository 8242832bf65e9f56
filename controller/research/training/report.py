"""The per-powder accuracy tables of docs/policy.md.

`python -m powderbot.controller.research.training.report [--episodes 50] [--seed 0] [--model FILE]`: the policy
against the scripted baseline in the nominal world. Same episodes (scoop-loop loads, speeds, noise)
for both controllers.

`python -m powderbot.controller.research.training.report --worlds held-out [--model LABEL=FILE ...]`: per powder
and model, the MAE in the training (nominal) world, in each held-out world (`worlds.py`) and the
gap (mean held-out − nominal); every model and the baseline on the same episodes (common random
numbers). Each powder's cell averages its targets (15 and 20 mg).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np

from powderbot.controller.research.training.evaluate import Controller, EvalSummary, evaluate
from powderbot.controller.research.training.worlds import NOMINAL, World, worlds_named
from powderbot.drivers.lab.materials import Material, builtin_library
from powderbot.models import flip_actions as fa
from powderbot.models.baseline_policy import ProportionalBaseline
from powderbot.models.policy import FlipPolicy


def _cell(s: EvalSummary) -> str:
    return f"{s.mean_abs_error_mg:.2f} ± {s.std_mg:.2f}"


def table(episodes: int, seed: int, model: Path | None, targets: tuple[float, ...] = (15.0, 20.0)) -> str:
    """Dual-velocity columns first (what a weighing runs), then the policy at each fixed profile."""
    policy = FlipPolicy.load(model)
    baseline = ProportionalBaseline()

    def run_policy(material: Material, target: float, speed: str) -> EvalSummary:
        return evaluate(
            lambda w, th, g: policy.act(w, th, g).raw, material, target, episodes, seed, speed, reset=policy.reset
        )

    rows = [
        "| powder | target (mg) | slow share (dual) | policy MAE ± sd (mg) | policy overshoot | policy steps "
        "| baseline MAE ± sd (mg) | baseline overshoot | mean load (mg) | policy, slow only | policy, fast only |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    all_p, all_b, all_slow, all_fast = [], [], [], []
    for material in builtin_library().materials:
        for target in targets:
            p = run_policy(material, target, "dual")
            b = evaluate(baseline.act, material, target, episodes, seed, "dual")
            slow, fast = run_policy(material, target, "slow"), run_policy(material, target, "fast")
            all_p.append(p.mean_abs_error_mg)
            all_b.append(b.mean_abs_error_mg)
            all_slow.append(slow.mean_abs_error_mg)
            all_fast.append(fast.mean_abs_error_mg)
            rows.append(
                f"| {material.name} | {target:g} | {100 * p.slow_share:.0f} % | {_cell(p)} "
                f"| {100 * p.overshoot_rate:.0f} % | {p.mean_steps:.1f} | {_cell(b)} "
                f"| {100 * b.overshoot_rate:.0f} % | {p.mean_load_mg:.1f} | {_cell(slow)} | {_cell(fast)} |"
            )
    rows.append(
        f"| **all** | | | **{np.mean(all_p):.2f}** | | | **{np.mean(all_b):.2f}** | | "
        f"| **{np.mean(all_slow):.2f}** | **{np.mean(all_fast):.2f}** |"
    )
    return "\n".join(rows)


def world_mae(
    controller: Controller,
    reset: Callable[[fa.DispenseContext], None] | None,
    material: Material,
    world: World,
    episodes: int,
    seed: int,
    targets: tuple[float, ...] = (15.0, 20.0),
) -> float:
    """MAE (mg) of one controller on one powder in one world, averaged over the targets."""
    cells = [
        evaluate(controller, material, t, episodes, seed, reset=reset, world=world).mean_abs_error_mg for t in targets
    ]
    return float(np.mean(cells))


def generalisation(
    models: dict[str, Path | None],
    held_out: list[World],
    episodes: int,
    seed: int,
    baseline: bool = True,
    targets: tuple[float, ...] = (15.0, 20.0),
) -> dict[str, dict[str, dict[str, float]]]:
    """{model label: {powder: {world name: MAE}}}, nominal first; the same episodes for all."""
    controllers: dict[str, tuple[Controller, Callable[[fa.DispenseContext], None] | None]] = {}
    for label, path in models.items():
        policy = FlipPolicy.load(path)

        def act(w: float, th: float, g: float, p: FlipPolicy = policy) -> tuple[float, float]:
            return p.act(w, th, g).raw

        controllers[label] = (act, policy.reset)
    if baseline:
        controllers["scripted baseline"] = (ProportionalBaseline().act, None)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for label, (controller, reset) in controllers.items():
        out[label] = {}
        for material in builtin_library().materials:
            out[label][material.name] = {
                w.name: world_mae(controller, reset, material, w, episodes, seed, targets) for w in [NOMINAL, *held_out]
            }
    return out


def generalisation_table(results: dict[str, dict[str, dict[str, float]]], held_out: list[World]) -> str:
    names = [w.name for w in held_out]
    head = "| model | powder | training world (nominal) | " + " | ".join(names) + " | held-out mean | gap |"
    rows = [head, "|" + "---|" * (5 + len(names))]
    for label, per_powder in results.items():
        sums: dict[str, list[float]] = {n: [] for n in [NOMINAL.name, *names, "held", "gap"]}
        for powder, cells in per_powder.items():
            held = float(np.mean([cells[n] for n in names]))
            gap = held - cells[NOMINAL.name]
            for n in [NOMINAL.name, *names]:
                sums[n].append(cells[n])
            sums["held"].append(held)
            sums["gap"].append(gap)
            rows.append(
                f"| {label} | {powder} | {cells[NOMINAL.name]:.2f} | "
                + " | ".join(f"{cells[n]:.2f}" for n in names)
                + f" | {held:.2f} | {gap:+.2f} |"
            )
        rows.append(
            f"| **{label}** | **all** | **{np.mean(sums[NOMINAL.name]):.2f}** | "
            + " | ".join(f"**{np.mean(sums[n]):.2f}**" for n in names)
            + f" | **{np.mean(sums['held']):.2f}** | **{np.mean(sums['gap']):+.2f}** |"
        )
    return "\n".join(rows)


def _model_arg(text: str) -> tuple[str, Path | None]:
    """`LABEL=FILE`, `FILE` (label: its stem) or `shipped`."""
    if text == "shipped":
        return "shipped", None
    label, sep, path = text.partition("=")
    if not sep:
        return Path(text).stem, Path(text)
    return label, (None if path == "shipped" else Path(path))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", type=_model_arg, action="append", default=None, help="LABEL=FILE, repeatable")
    parser.add_argument(
        "--worlds", default=None, help="held-out, all, or names (worlds.py): print the generalisation table instead"
    )
    parser.add_argument("--no-baseline", action="store_true", help="leave the scripted baseline out of --worlds")
    args = parser.parse_args(argv)
    models = dict(args.model) if args.model else {"shipped": None}
    if args.worlds is None:
        if len(models) != 1:
            parser.error("the nominal table takes one --model")
        print(table(args.episodes, args.seed, next(iter(models.values()))))
        return
    held_out = [w for w in worlds_named(args.worlds) if w.name != NOMINAL.name]
    results = generalisation(models, held_out, args.episodes, args.seed, baseline=not args.no_baseline)
    print(generalisation_table(results, held_out))


if __name__ == "__main__":
    main()
