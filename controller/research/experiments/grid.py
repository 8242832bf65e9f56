"""Section 3.2's grid search (Fig. 3): scooped mass against θ, D and L, each varied alone.

Every level of a powder uses the same seed (common random numbers): trial k draws the same packing
and lumps wherever the parameter leaves their odds unchanged, so a level's difference from the next
is the parameter's effect, not the luck of five draws.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

import numpy as np

from powderbot.controller import motions
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.plots import DPI, clipped_sd, pyplot
from powderbot.controller.research.experiments.rig import SimScoopRig
from powderbot.controller.research.experiments.runner import run_tasks, task_seed
from powderbot.controller.research.experiments.tables import Row, markdown_table, mean_sd, write_csv
from powderbot.controller.research.experiments.threshold import MIN_MASS_MG
from powderbot.controller.research.experiments.trials import ScoopMeasurement, SimRigSource
from powderbot.drivers.clock import run_fast
from powderbot.drivers.lab.materials import Material

CENTRE = {"pitch_deg": 40.0, "depth_mm": 15.0, "length_mm": 25.0}  # Section 3.2
SWEEPS: dict[str, tuple[float, ...]] = {
    "pitch_deg": (20.0, 30.0, 40.0, 50.0, 60.0),
    "depth_mm": (13.0, 14.0, 15.0, 16.0, 17.0),
    "length_mm": (21.0, 23.0, 25.0, 27.0, 29.0),
}
LABELS = {"pitch_deg": "tool pitch θ (°)", "depth_mm": "depth D (mm)", "length_mm": "length L (mm)"}
WALL_MARGIN_MM = 0.5


@dataclass(frozen=True)
class GridTask:
    lab: LabConfig
    material: Material
    parameter: str
    pitch_deg: float
    depth_mm: float
    length_mm: float
    trials: int
    seed: int


def grid_levels() -> list[tuple[str, float, float, float]]:
    """(parameter varied, θ, D, L) for every level of the three one-at-a-time sweeps."""
    levels = []
    for parameter, values in SWEEPS.items():
        for value in values:
            point = dict(CENTRE, **{parameter: value})
            levels.append((parameter, point["pitch_deg"], point["depth_mm"], point["length_mm"]))
    return levels


def lab_for_length(lab: LabConfig, length_mm: float) -> LabConfig:
    """The lab with point A moved so the stroke is centred on the container axis, as the lab file
    does for L = 25 mm, and the container widened if the stroke plus blade would touch its wall."""
    loc = lab.locations
    start = loc.scoop_start.model_copy(update={"x_m": loc.scoop_station.x_m - length_mm / 2000.0})
    need = length_mm / 2.0 + motions.BLADE_WALL_HALF_LENGTH_M * 1000.0 + WALL_MARGIN_MM
    container = lab.container
    if container.inner_radius_mm < need:
        container = container.model_copy(update={"inner_radius_mm": need})
    return lab.model_copy(update={"locations": loc.model_copy(update={"scoop_start": start}), "container": container})


class GridRow(TypedDict):
    """One scoop of grid.csv: the sweep it belongs to, the motion and what it scooped."""

    powder: str
    parameter: str
    pitch_deg: float
    depth_mm: float
    length_mm: float
    trial: int
    mass_mg: float
    p_fill: float
    lumps: int | None
    seed: int


def _run_level(task: GridTask) -> list[GridRow]:
    rig = SimScoopRig(lab_for_length(task.lab, task.length_mm), task.material, task.seed)
    source = SimRigSource(rig)

    async def scoops() -> list[ScoopMeasurement]:
        return [await source.trial(task.pitch_deg, task.depth_mm, task.length_mm) for _ in range(task.trials)]

    return [
        {
            "powder": task.material.name,
            "parameter": task.parameter,
            "pitch_deg": m.pitch_deg,
            "depth_mm": m.depth_mm,
            "length_mm": m.length_mm,
            "trial": k + 1,
            "mass_mg": m.mass_mg,
            "p_fill": m.p_fill,
            "lumps": m.lumps,
            "seed": task.seed,
        }
        for k, m in enumerate(run_fast(scoops()))
    ]


def run_grid_search(
    lab: LabConfig,
    materials: Sequence[Material],
    out_dir: Path,
    trials: int = 5,
    seed: int = 0,
    *,
    workers: int = 1,
    progress: bool = False,
) -> list[Path]:
    """Fig. 3: writes grid.csv, grid.png and grid.md into `out_dir`; returns their paths."""
    if trials < 1:
        raise ValueError(f"trials must be at least 1, got {trials}")
    out_dir = Path(out_dir)
    tasks = [
        GridTask(lab, m, parameter, th, d, length, trials, task_seed(seed, "grid", m.name))
        for m in materials
        for parameter, th, d, length in grid_levels()
    ]
    rows = [
        row
        for level in run_tasks(_run_level, tasks, workers=workers, desc="grid search", progress=progress)
        for row in level
    ]
    widened = lab_for_length(lab, max(SWEEPS["length_mm"])).container.inner_radius_mm
    return [
        write_csv(out_dir / "grid.csv", rows),
        plot_grid(rows, out_dir / "grid.png"),
        _summary(rows, out_dir / "grid.md", trials, seed, lab.container.inner_radius_mm, widened),
    ]


def level_means(rows: Sequence[Row], parameter: str) -> dict[str, list[tuple[float, float, float]]]:
    """Per powder: (parameter value, mean mass, sd) along one sweep."""
    out: dict[str, list[tuple[float, float, float]]] = {}
    for powder in dict.fromkeys(r["powder"] for r in rows):
        for value in SWEEPS[parameter]:
            masses = [
                r["mass_mg"]
                for r in rows
                if r["powder"] == powder and r["parameter"] == parameter and r[parameter] == value
            ]
            out.setdefault(powder, []).append((value, *mean_sd(masses)))
    return out


def plot_grid(rows: Sequence[Row], path: Path) -> Path:
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), sharey=True)
    for ax, (parameter, tag) in zip(axes, (("pitch_deg", "a"), ("depth_mm", "b"), ("length_mm", "c")), strict=True):
        for powder, points in level_means(rows, parameter).items():
            x, mean, sd = (np.array(v) for v in zip(*points, strict=True))
            ax.errorbar(x, mean, yerr=clipped_sd(mean, sd), marker="o", capsize=3, label=powder)
        band = f"≥ {MIN_MASS_MG:g} mg: enough for the policy (§3.3)"
        ax.axhspan(MIN_MASS_MG, ax.get_ylim()[1], color="tab:green", alpha=0.08, label=band)
        line = f"{MIN_MASS_MG:g} mg: lower edge of the optimal load"
        ax.axhline(MIN_MASS_MG, color="tab:green", lw=1, ls="--", label=line)
        ax.set_xlabel(LABELS[parameter])
        ax.set_title(f"({tag}) scooped mass vs {LABELS[parameter].split(' (')[0]}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("scooped mass (mg)")
    axes[-1].legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _summary(rows: Sequence[Row], path: Path, trials: int, seed: int, radius: float, widened: float) -> Path:
    lines = [
        "# Grid search (Section 3.2, Fig. 3) — simulated lab\n",
        f"{trials} trials per level, seed {seed}; others held at θ = 40°, D = 15 mm, L = 25 mm. "
        "Mean ± sd of the scooped mass (mg).\n",
    ]
    if widened > radius:
        lines.append(
            f"Point A is moved per L so the stroke is centred on the container; the container's inner "
            f"radius is widened from {radius:g} mm to {widened:g} mm, because L = 29 mm plus the "
            f"{2000.0 * motions.BLADE_WALL_HALF_LENGTH_M:g} mm blade does not fit the lab file's container.\n"
        )
    for parameter in SWEEPS:
        means = level_means(rows, parameter)
        header = [
            "powder",
            *(f"{LABELS[parameter].split(' (')[0]} = {v:g}" for v in SWEEPS[parameter]),
            "range",
        ]
        body = [
            [
                p,
                *(f"{m:.1f} ± {s:.1f}" for _, m, s in pts),
                f"{max(m for _, m, _ in pts) - min(m for _, m, _ in pts):.1f}",
            ]
            for p, pts in means.items()
        ]
        lines.append(f"\n## {LABELS[parameter]}\n\n" + markdown_table(header, body))
    path.write_text("\n".join(lines))
    return path
