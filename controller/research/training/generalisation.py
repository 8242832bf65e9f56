"""Per powder: a policy's error in the training world, in held-out worlds, and the gap (JSON-ready).

The training world is `worlds.NOMINAL`: the lab's constants, the world the shipped model trained in
and the centre of every randomisation range. Held-out worlds are `worlds.HELD_OUT` and, given a
seed, one world drawn beyond the training ranges (`worlds.held_out_world`). Every world runs the
same episodes (common random numbers), so the gap is the world's doing, not the draw's.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from powderbot.controller.research.training.report import world_mae
from powderbot.controller.research.training.worlds import HELD_OUT, NOMINAL, World, held_out_world, outside_training
from powderbot.drivers.lab.materials import Material, builtin_library
from powderbot.models.policy import FlipPolicy

TARGETS_MG = (15.0, 20.0)


def held_out_worlds(seed: int | None, randomise: frozenset[str] = frozenset(), fixed: bool = True) -> list[World]:
    """The fixed held-out worlds (`fixed`) and, with a seed, the one drawn from it."""
    out = list(HELD_OUT.values()) if fixed else []
    if seed is not None:
        out.append(held_out_world(seed, randomise))
    if not out:
        raise ValueError("no held-out world: give a held-out seed or keep the fixed worlds")
    return out


def generalisation(
    model: Path | None,
    held_out: Sequence[World],
    *,
    episodes: int = 50,
    seed: int = 0,
    materials: Sequence[Material] | None = None,
    targets: Sequence[float] = TARGETS_MG,
) -> dict[str, Any]:
    """{model, episodes, seed, targets_mg, training_world, held_out_worlds, powders: [...], all: {...}}.

    Each powder's MAE in a world averages its targets (`episodes` episodes each); `gap_mg` is the
    mean over the held-out worlds minus the training world's.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}")
    if not held_out:
        raise ValueError("no held-out world to evaluate in")
    policy = FlipPolicy.load(model)

    def act(w: float, th: float, g: float) -> tuple[float, float]:
        return policy.act(w, th, g).raw

    powders: list[dict[str, Any]] = []
    for material in materials or builtin_library().materials:

        def mae(world: World, material: Material = material) -> float:
            return world_mae(act, policy.reset, material, world, episodes, seed, tuple(targets))

        training = mae(NOMINAL)
        held = {w.name: mae(w) for w in held_out}
        mean = float(np.mean(list(held.values())))
        powders.append(
            {
                "powder": material.name,
                "training_world_mae_mg": training,
                "held_out_mae_mg": held,
                "held_out_mean_mae_mg": mean,
                "gap_mg": mean - training,
            }
        )
    return {
        "model": "shipped" if model is None else str(model),
        "episodes": episodes,
        "seed": seed,
        "targets_mg": list(targets),
        "training_world": {"name": NOMINAL.name, "description": NOMINAL.description},
        "held_out_worlds": [
            {"name": w.name, "description": w.description, "outside_training": outside_training(w)} for w in held_out
        ],
        "powders": powders,
        "all": {
            "training_world_mae_mg": float(np.mean([p["training_world_mae_mg"] for p in powders])),
            "held_out_mae_mg": {
                w.name: float(np.mean([p["held_out_mae_mg"][w.name] for p in powders])) for w in held_out
            },
            "held_out_mean_mae_mg": float(np.mean([p["held_out_mean_mae_mg"] for p in powders])),
            "gap_mg": float(np.mean([p["gap_mg"] for p in powders])),
        },
    }


def text_table(result: dict[str, Any]) -> str:
    """The same figures as aligned text, one line per powder and one for all."""
    names = [w["name"] for w in result["held_out_worlds"]]
    head = f"{'powder':10s} {'training':>9s} " + " ".join(f"{n:>15s}" for n in names) + f" {'held-out':>9s} {'gap':>7s}"
    lines = [head]
    for row in [*result["powders"], {"powder": "all", **result["all"]}]:
        lines.append(
            f"{row['powder']:10s} {row['training_world_mae_mg']:9.2f} "
            + " ".join(f"{row['held_out_mae_mg'][n]:15.2f}" for n in names)
            + f" {row['held_out_mean_mae_mg']:9.2f} {row['gap_mg']:+7.2f}"
        )
    return "\n".join(lines)
