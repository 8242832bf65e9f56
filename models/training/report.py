"""The per-powder accuracy table of docs/policy.md: policy against the scripted baseline.

Run as `python -m powderbot.models.training.report [--episodes 50] [--seed 0] [--model FILE]`;
prints Markdown. Same episodes (scoop-loop loads, speeds, noise) for both controllers.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from powderbot.drivers.lab.materials import Material, builtin_library
from powderbot.models.baseline_policy import ProportionalBaseline
from powderbot.models.policy import FlipPolicy
from powderbot.models.training.evaluate import EvalSummary, evaluate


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", type=Path, default=None)
    args = parser.parse_args()
    print(table(args.episodes, args.seed, args.model))


if __name__ == "__main__":
    main()
