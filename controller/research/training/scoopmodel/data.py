"""Scoop data from the simulated bed: random strokes over the safe ranges on beds in many states.

Each episode builds a bed (fresh at a random fill, tilted below the angle of repose, cratered, or
aged by many earlier random strokes), then records consecutive random strokes on it: the local map
before, the action, the mass the spoon took (packing noise and lumps included) and the local map
after the bed settled. Consecutive strokes are themselves beds "after many scoops".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from powderbot.drivers.lab.heightgrid import ContainerGrid
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim.bed import Bed, eqn1_path_mm
from powderbot.models.scoopmodel.features import action_features, local_height_maps
from powderbot.models.scoopmodel.planner import ActionRanges, ScoopConstraints, _to_actions

BED_STATES = ("fresh", "tilted", "cratered", "aged")
FILL_RANGE_MM = (9.0, 24.0)  # the sim lab fills 17 mm; depletion and refills span this
STROKES_PER_EPISODE = 8


@dataclass
class ScoopDataset:
    maps: np.ndarray  # (N, 14, 48) mm relative to A
    after: np.ndarray  # (N, 14, 48)
    actions: np.ndarray  # (N, 6) container frame
    features: np.ndarray  # (N, 9)
    mass_mg: np.ndarray  # (N,)
    material: np.ndarray  # (N,) index into names
    state: np.ndarray  # (N,) index into BED_STATES
    names: list[str]

    def __len__(self) -> int:
        return len(self.mass_mg)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            maps=self.maps,
            after=self.after,
            actions=self.actions,
            features=self.features,
            mass_mg=self.mass_mg,
            material=self.material,
            state=self.state,
            names=np.array(self.names),
        )

    @staticmethod
    def load(path: Path) -> ScoopDataset:
        z = np.load(path)
        return ScoopDataset(
            z["maps"],
            z["after"],
            z["actions"],
            z["features"],
            z["mass_mg"],
            z["material"],
            z["state"],
            [str(n) for n in z["names"]],
        )

    def subset(self, idx: np.ndarray) -> ScoopDataset:
        return ScoopDataset(
            self.maps[idx],
            self.after[idx],
            self.actions[idx],
            self.features[idx],
            self.mass_mg[idx],
            self.material[idx],
            self.state[idx],
            self.names,
        )


def initial_bed(
    grid: ContainerGrid,
    material: Material,
    state: str,
    rng: np.random.Generator,
    ranges: ActionRanges,
    constraints: ScoopConstraints,
) -> Bed:
    """A bed in one of `BED_STATES`."""
    fill = float(rng.uniform(*FILL_RANGE_MM))
    aor = material.angle_of_repose_deg
    if state == "tilted":
        return Bed.tilted(grid, fill, float(rng.uniform(3.0, 0.8 * aor)), float(rng.uniform(0, 360)))
    bed = Bed.flat(grid, fill)
    if state == "cratered":
        for _ in range(int(rng.integers(1, 5))):
            r = float(rng.uniform(0, 14))
            a = float(rng.uniform(0, 2 * np.pi))
            bed.crater(r * np.cos(a), r * np.sin(a), float(rng.uniform(3, 9)), float(rng.uniform(2, 8)), aor)
    elif state == "aged":
        for _ in range(int(rng.integers(10, 40))):
            action = random_actions(bed, 1, rng, ranges, constraints)[0]
            bed.scoop(eqn1_path_mm(*action[[0, 1, 2, 4, 5]]), float(action[3]), material, rng)
    return bed


def random_actions(
    bed: Bed, n: int, rng: np.random.Generator, ranges: ActionRanges, constraints: ScoopConstraints
) -> np.ndarray:
    """n feasible actions drawn uniformly over the container and the ranges (rejection sampling)."""
    r = bed.grid.inner_radius_mm
    lo = np.array([-r, -r, ranges.clearance_mm[0], ranges.pitch_deg[0], ranges.depth_mm[0], ranges.length_mm[0]])
    hi = np.array([r, r, ranges.clearance_mm[1], ranges.pitch_deg[1], ranges.depth_mm[1], ranges.length_mm[1]])
    out: list[np.ndarray] = []
    valid = bed.mask
    while sum(len(o) for o in out) < n:
        cand = rng.uniform(lo, hi, size=(max(64, 8 * n), 6))
        actions = _to_actions(cand, bed.height_mm, valid, bed.grid)
        out.append(actions[constraints.feasible(actions)])
    return np.concatenate(out)[:n]


def generate(
    materials: Sequence[Material],
    samples_per_material: int,
    seed: int,
    ranges: ActionRanges,
    grid: ContainerGrid | None = None,
    progress: bool = True,
) -> ScoopDataset:
    """Thousands of (map, action, mass, map′) samples; one tqdm bar over all of them."""
    from tqdm import tqdm

    grid = grid or ContainerGrid()
    constraints = ScoopConstraints(grid)
    rng = np.random.default_rng(seed)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("maps", "after", "actions", "features", "mass", "mat", "st")}
    bar = tqdm(total=samples_per_material * len(materials), desc="scoop samples", unit="scoop", disable=not progress)
    for mi, material in enumerate(materials):
        done = 0
        episode = 0
        while done < samples_per_material:
            state_i = episode % len(BED_STATES)
            episode += 1
            bed = initial_bed(grid, material, BED_STATES[state_i], rng, ranges, constraints)
            for _ in range(min(STROKES_PER_EPISODE, samples_per_material - done)):
                action = random_actions(bed, 1, rng, ranges, constraints)
                before = local_height_maps(bed.height_mm, bed.mask, grid, action)
                result = bed.scoop(eqn1_path_mm(*action[0, [0, 1, 2, 4, 5]]), float(action[0, 3]), material, rng)
                after = local_height_maps(bed.height_mm, bed.mask, grid, action)
                rows["maps"].append(before[0])
                rows["after"].append(after[0])
                rows["actions"].append(action[0])
                rows["features"].append(action_features(action, material)[0])
                rows["mass"].append(np.array(result.load.mass_mg(material)))
                rows["mat"].append(np.array(mi))
                rows["st"].append(np.array(state_i))
                done += 1
                bar.update(1)
    bar.close()
    return ScoopDataset(
        np.stack(rows["maps"]).astype(np.float32),
        np.stack(rows["after"]).astype(np.float32),
        np.stack(rows["actions"]),
        np.stack(rows["features"]).astype(np.float32),
        np.array(rows["mass"], dtype=float),
        np.array(rows["mat"], dtype=int),
        np.array(rows["st"], dtype=int),
        [m.name for m in materials],
    )
