"""Section 3.3's fill-vs-mass calibration (Fig. 4) and the choice of t_empty from it.

Each powder is scooped with θ from 20° to 60° in 5° steps, five trials each, and every trial's
(P_fill, mass) pair is kept. `collect_trials` runs on any `ScoopTrialSource`; `run_fill_calibration`
drives it on the simulated lab in parallel, and `write_calibration` turns the pairs into the CSV, the
scatter plot, the chosen threshold as a lab-file snippet, and a summary.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NotRequired, TypedDict

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.plots import DPI, pyplot
from powderbot.controller.research.experiments.rig import SimScoopRig
from powderbot.controller.research.experiments.runner import run_tasks, task_seed
from powderbot.controller.research.experiments.tables import Row, markdown_table, write_csv
from powderbot.controller.research.experiments.threshold import MIN_MASS_MG, ThresholdChoice, choose_t_empty
from powderbot.controller.research.experiments.trials import ScoopTrialSource, SimRigSource
from powderbot.drivers.clock import run_fast
from powderbot.drivers.lab.materials import Material

PITCHES_DEG = tuple(float(p) for p in range(20, 61, 5))  # Section 3.3
TRIALS = 5


class FillTrialRow(TypedDict):
    """One calibration scoop of fill_calibration.csv: the motion, P_fill and the mass ("" lumps: unknown)."""

    powder: str
    pitch_deg: float
    depth_mm: float
    length_mm: float
    trial: int
    p_fill: float
    mass_mg: float
    lumps: int | str
    seed: NotRequired[int]  # the simulated rig's


@dataclass(frozen=True)
class CalibrationResult:
    choice: ThresholdChoice
    rows: Sequence[Row]
    paths: list[Path]


async def collect_trials(
    source: ScoopTrialSource,
    powder: str,
    pitches: Sequence[float],
    trials: int,
    depth_mm: float,
    length_mm: float,
) -> list[FillTrialRow]:
    """The (P_fill, mass) pairs of one powder, as CSV rows; the same on the rig and on the robot."""
    rows: list[FillTrialRow] = []
    for pitch in pitches:
        for k in range(trials):
            m = await source.trial(pitch, depth_mm, length_mm)
            rows.append(
                {
                    "powder": powder,
                    "pitch_deg": pitch,
                    "depth_mm": depth_mm,
                    "length_mm": length_mm,
                    "trial": k + 1,
                    "p_fill": m.p_fill,
                    "mass_mg": m.mass_mg,
                    "lumps": "" if m.lumps is None else m.lumps,
                }
            )
    return rows


@dataclass(frozen=True)
class _PitchTask:
    lab: LabConfig
    material: Material
    pitch_deg: float
    trials: int
    seed: int


def _run_pitch(task: _PitchTask) -> list[FillTrialRow]:
    source = SimRigSource(SimScoopRig(task.lab, task.material, task.seed))
    scoop = task.lab.scoop
    rows = run_fast(
        collect_trials(source, task.material.name, [task.pitch_deg], task.trials, scoop.depth_init_mm, scoop.length_mm)
    )
    return [{**r, "seed": task.seed} for r in rows]


def run_fill_calibration(
    lab: LabConfig,
    materials: Sequence[Material],
    out_dir: Path,
    *,
    trials: int = TRIALS,
    seed: int = 0,
    workers: int = 1,
    progress: bool = False,
    resolution: float = 1.0,
    allow_infeasible: bool = False,
) -> CalibrationResult:
    """Fig. 4 on the simulated lab: one task per (powder, θ), each on its own seeded rig.

    `allow_infeasible`: report a fallback threshold when the powders' P_fill ranges do not overlap
    (`threshold.choose_t_empty`) instead of failing; `experiment all` uses it so the rest still runs.
    """
    if trials < 1:
        raise ValueError(f"trials must be at least 1, got {trials}")
    tasks = [
        _PitchTask(lab, m, p, trials, task_seed(seed, "fill", m.name, int(p))) for m in materials for p in PITCHES_DEG
    ]
    rows = [
        r
        for chunk in run_tasks(_run_pitch, tasks, workers=workers, desc="fill calibration", progress=progress)
        for r in chunk
    ]
    return write_calibration(rows, Path(out_dir), resolution=resolution, seed=seed, allow_infeasible=allow_infeasible)


def write_calibration(
    rows: Sequence[Row],
    out_dir: Path,
    *,
    resolution: float = 1.0,
    seed: int | None = None,
    min_mass_mg: float = MIN_MASS_MG,
    allow_infeasible: bool = False,
) -> CalibrationResult:
    samples: dict[str, list[tuple[float, float]]] = {}
    for r in rows:
        samples.setdefault(r["powder"], []).append((float(r["p_fill"]), float(r["mass_mg"])))
    choice = choose_t_empty(samples, min_mass_mg, resolution, allow_infeasible=allow_infeasible)
    paths = [
        write_csv(out_dir / "fill_calibration.csv", rows),
        plot_calibration(samples, choice, out_dir / "fill_calibration.png"),
        write_threshold_toml(choice, out_dir / "t_empty.toml"),
        _summary(samples, choice, out_dir / "fill_calibration.md", seed),
    ]
    return CalibrationResult(choice, rows, paths)


def write_threshold_toml(choice: ThresholdChoice, path: Path) -> Path:
    """A snippet to paste into the lab file's [scoop] table."""
    guaranteed = ", ".join(choice.guaranteed) or "none"
    low, high = choice.feasible_range
    if choice.infeasible:
        path.write_text(
            f"# From `powderbot calibrate fill`: Section 3.3's rule has no answer ({choice.infeasible}).\n"
            f"# Fallback by the >= {choice.min_mass_mg:g} mg criterion alone ({guaranteed}); some powder will\n"
            "# always or never read as empty at this value. Check before pasting it into the lab file.\n"
            "[scoop]\n"
            f"t_empty = {choice.t_empty:g}  # % fill\n"
        )
        return path
    path.write_text(
        "# From `powderbot calibrate fill` (Section 3.3's rule): the smallest P_fill that guarantees\n"
        f"# >= {choice.min_mass_mg:g} mg for the most powders ({guaranteed}) and lies inside every\n"
        f"# powder's observed P_fill range [{low:.2f}, {high:.2f}] %.\n"
        "[scoop]\n"
        f"t_empty = {choice.t_empty:g}  # % fill\n"
    )
    return path


def plot_calibration(samples: dict[str, list[tuple[float, float]]], choice: ThresholdChoice, path: Path) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for powder, pairs in samples.items():
        ax.scatter([p for p, _ in pairs], [m for _, m in pairs], s=14, alpha=0.75, label=powder)
    ax.axhspan(choice.min_mass_mg, ax.get_ylim()[1], color="tab:green", alpha=0.08)
    ax.axhline(choice.min_mass_mg, color="tab:green", lw=1, ls="--")
    ax.axvline(choice.t_empty, color="red", lw=1.5, label=f"t_empty = {choice.t_empty:g} %")
    ax.set_xlabel("estimated fill P_fill (%)")
    ax.set_ylabel("scooped mass (mg)")
    ax.set_title("Fill estimate vs scooped mass, θ = 20°…60° (Fig. 4)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _summary(
    samples: dict[str, list[tuple[float, float]]], choice: ThresholdChoice, path: Path, seed: int | None
) -> Path:
    body = []
    for powder, pairs in samples.items():
        fills = [p for p, _ in pairs]
        accepted = [m for p, m in pairs if p >= choice.t_empty]
        short = sum(m < choice.min_mass_mg for m in accepted)
        body.append(
            [
                powder,
                len(pairs),
                f"{min(fills):.1f}–{max(fills):.1f}",
                f"{min(m for _, m in pairs):.1f}–{max(m for _, m in pairs):.1f}",
                f"{len(accepted)}",
                f"{short}",
                "yes" if powder in choice.guaranteed else "no",
            ]
        )
    text = (
        "# Fill calibration (Section 3.3, Fig. 4)\n\n"
        + (f"Seed {seed}. " if seed is not None else "")
        + (
            f"**Section 3.3's rule has no answer here: {choice.infeasible}.** Fallback, by the mass "
            f"criterion alone over all observed P_fill: **t_empty = {choice.t_empty:g} %** (paper: 16 %). "
            if choice.infeasible
            else f"Chosen **t_empty = {choice.t_empty:g} %** (paper: 16 %). Feasible range (inside every "
            f"powder's P_fill range): {choice.feasible_range[0]:.2f}–{choice.feasible_range[1]:.2f} %. "
        )
        + "Powders guaranteed "
        f"≥ {choice.min_mass_mg:g} mg: {', '.join(choice.guaranteed) or 'none'}; not: "
        f"{', '.join(choice.not_guaranteed) or 'none'}.\n\n"
        + markdown_table(
            [
                "powder",
                "trials",
                "P_fill range (%)",
                "mass range (mg)",
                "accepted",
                f"accepted < {choice.min_mass_mg:g} mg",
                "guaranteed",
            ],
            body,
        )
    )
    path.write_text(text)
    return path
