"""Measure the policy's error against spoon load, per powder, target and profile: the load-band table.

`powderbot policy bands` runs the shipped (or a named) policy through seeded dispensing episodes
at fixed loads and writes `models/flip_load_bands.json`, which the scoop loop aims by
(`models/load_bands.py`). Each episode draws its dispensing physics from the training's plausible
ranges (`worlds.DR_RANGES`), the same draws at every load: a band measured in the nominal world
alone aims at loads whose first shake overshoots as soon as the release is a little stronger.
The controller's load estimate is off by a log-normal factor (`LOAD_ESTIMATE_SD`), as the scoop's
predicted mass is. Numpy only (no torch).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from powderbot.controller.lab.config import VelocityConfig
from powderbot.controller.research.training.domain import lumps_within
from powderbot.controller.research.training.episode import DispenseEpisode
from powderbot.controller.research.training.evaluate import run_episode
from powderbot.controller.research.training.worlds import sample_world
from powderbot.drivers.lab.materials import Material, builtin_library
from powderbot.drivers.sim import physics
from powderbot.models.load_bands import PROFILES, LoadBands, sha256_of
from powderbot.models.policy import FlipPolicy

TARGETS_MG = (5.0, 10.0, 15.0, 20.0, 30.0, 50.0)
LOADS_MG = (20.0, 30.0, 40.0, 55.0, 70.0, 90.0, 110.0, 140.0, 180.0, 230.0)
LOAD_ESTIMATE_SD = 0.15  # the scoop's mass estimate from its fill (measured: docs/policy.md)
TYPICAL_STROKE = physics.StrokeGeometry(50.0, 8.0, physics.REFERENCE_CHORD_MM)  # for the lumps a load carries


def fixed_load(material: Material, mass_mg: float, rng: np.random.Generator) -> physics.SpoonLoad:
    """`mass_mg` on the spoon, with the lumps a typical aimed stroke catches (at most half the load)."""
    kept = lumps_within(physics.scoop(material, TYPICAL_STROKE, rng).lumps_mg, 0.5 * mass_mg)
    return physics.SpoonLoad((mass_mg - sum(kept)) / material.density_mg_per_mm3, kept)


def mean_abs_error(
    policy: FlipPolicy, material: Material, target_mg: float, load_mg: float, velocity: float, episodes: int, seed: int
) -> float:
    """Mean |final error| over `episodes` seeded episodes in plausible physics worlds (episode i meets
    the same world at every load and target: common random numbers)."""
    errors = []
    for i in range(episodes):
        world = sample_world(np.random.default_rng([seed, i, 7]), frozenset({"powder"}))
        rng = np.random.default_rng([seed, i, int(load_mg * 10), int(target_mg * 10)])
        load = fixed_load(material, load_mg, rng)
        estimate = load_mg * math.exp(rng.normal(0.0, LOAD_ESTIMATE_SD))
        ep = DispenseEpisode(material, load, target_mg, velocity, rng, params=world.dispense,
                             load_estimate_mg=estimate)  # fmt: skip
        run_episode(ep, lambda w, th, g: policy.act(w, th, g).raw, policy.reset)
        errors.append(abs(ep.error_mg))
    return float(np.mean(errors))


def measure(model: Path, episodes: int = 20, seed: int = 0, materials: list[Material] | None = None) -> dict[str, Any]:
    """The table as a JSON-ready dict (see `models/load_bands.py` for its use)."""
    from tqdm import tqdm

    policy = FlipPolicy.load(model)
    velocity = VelocityConfig()
    factors = {p: VelocityConfig.factor(getattr(velocity, p)).velocity for p in PROFILES}
    powders = {}
    chosen = materials or builtin_library().materials
    bar = tqdm(total=len(chosen) * len(PROFILES) * len(TARGETS_MG), desc="load bands", unit="curve")
    for m in chosen:
        tables = {}
        for profile in PROFILES:
            rows = []
            for t in TARGETS_MG:
                rows.append([round(mean_abs_error(policy, m, t, load, factors[profile], episodes, seed), 4)
                             for load in LOADS_MG])  # fmt: skip
                bar.update()
            tables[profile] = rows
        powders[m.name] = {
            "angle_of_repose_deg": m.angle_of_repose_deg,
            "bulk_density_g_per_cm3": m.bulk_density_g_per_cm3,
            "particle_size_um": m.particle_size_um,
            "error_mg": tables,
        }
    bar.close()
    return {
        "model_sha256": sha256_of(model),
        "model": model.name,
        "episodes": episodes,
        "seed": seed,
        "load_estimate_sd": LOAD_ESTIMATE_SD,
        "physics": "drawn per episode from worlds.DR_RANGES",
        "targets_mg": list(TARGETS_MG),
        "loads_mg": list(LOADS_MG),
        "powders": powders,
    }


def write(table: dict[str, Any], out: Path) -> LoadBands:
    out.write_text(json.dumps(table, indent=1) + "\n")
    return LoadBands(table, str(out))


def plot(bands: LoadBands, out: Path, target_mg: float = 15.0) -> None:
    """The error-against-load curves at one target, one panel per profile."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PROFILES), figsize=(10, 4), sharey=True)
    for ax, profile in zip(axes, PROFILES, strict=True):
        for c in bands.powders:
            ax.plot(bands.loads_mg, bands.curve(c, profile, target_mg), marker="o", label=c.name)
        ax.set_xscale("log")
        ax.set_title(f"{profile} profile, target {target_mg:g} mg")
        ax.set_xlabel("load on the spoon (mg)")
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean |error| (mg)")
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def text_table(bands: LoadBands, target_mg: float = 15.0) -> str:
    lines = [f"target {target_mg:g} mg: band per powder (loads {bands.loads_mg.min():g}–{bands.loads_mg.max():g} mg)"]
    for c in bands.powders:
        b = bands.band(c, target_mg)
        lines.append(
            f"  {c.name:9s} {b.lo_mg:6.0f}–{b.hi_mg:<6.0f} mg  {b.profile:4s}  expected {b.expected_error_mg:.2f} mg"
        )
    return "\n".join(lines)
