"""Section 3.4's end-to-end evaluation (Tables 2 and 3): whole weighing jobs on the simulated lab.

Each job runs the full procedure through `WeighingController` on its own event loop and world.
Seeds depend on (powder, target, run) but not on the method, so the four methods meet the same
containers and draws (a paired comparison); each of the 10 runs has a distinct seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

import numpy as np

from powderbot.controller.controller import DispensePolicy, WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.plots import DPI, clipped_sd, pyplot
from powderbot.controller.policies import load_policy
from powderbot.controller.research.experiments import paper
from powderbot.controller.research.experiments.runner import run_tasks, task_seed
from powderbot.controller.research.experiments.tables import Row, markdown_table, mean_sd, pm, write_csv
from powderbot.controller.results import JobRequest, JobResult
from powderbot.drivers.clock import LoopClock, run_fast
from powderbot.drivers.lab.materials import Material

TARGETS_MG = (15.0, 20.0)  # Tables 2 and 3
RUNS = 10

_policies: dict[str, DispensePolicy] = {}  # one loaded policy per worker process and spec


class JobRow(TypedDict):
    """One weighing job, a line of end_to_end.csv ("" where the job has no such value)."""

    powder: str
    mode: str
    target_mg: float
    run: int
    seed: int
    outcome: str
    final_mg: float
    error_mg: float
    abs_error_mg: float
    scoop_attempts: int
    final_pitch_deg: float | str
    final_depth_mm: float | str
    final_p_fill: float | str
    scooped_mg: float | str
    dispense_velocity: str
    dispense_steps: int
    robot_time_s: float


class SummaryCell(TypedDict):
    """One (target, mode, powder) cell of end_to_end_summary.csv, beside the paper's ("" where it has none)."""

    target_mg: float
    mode: str
    powder: str
    runs: int
    mae_mg: float
    sd_mg: float
    mean_signed_error_mg: float
    ok: int
    not_dispensed: int
    scoop_attempts: float
    robot_time_s: float
    paper_mae_mg: float | str
    paper_sd_mg: float | str


class MethodOverview(TypedDict):
    """One method over every job of both tables, beside the paper's overall mean ("" where it has none)."""

    mode: str
    jobs: int
    mae_mg: float
    sd_mg: float
    scoop_attempts: float
    robot_time_s: float
    ok: int
    paper_mae_mg: float | str


@dataclass(frozen=True)
class JobTask:
    lab: LabConfig
    material: Material
    mode: str
    target_mg: float
    run: int
    seed: int
    policy: str


def _policy(spec: str) -> DispensePolicy:
    if spec not in _policies:
        _policies[spec] = load_policy(spec)
    return _policies[spec]


async def _weigh(task: JobTask) -> tuple[JobResult, float | None]:
    from powderbot.controller.modes import Mode
    from powderbot.controller.scoop_planner import build_scoop_planner

    devices = build_devices(task.lab, task.material, LoopClock(), seed=task.seed)
    # As `powderbot weigh` does: the lab's planner plans the adaptive modes' strokes.
    planner = build_scoop_planner(task.lab, task.material, devices, task.seed) if Mode(task.mode).adaptive else None
    controller = WeighingController(
        task.lab, devices, _policy(task.policy), EventBus(None, log_events=False), scoop_planner=planner
    )
    request = JobRequest(material=task.material.name, target_mg=task.target_mg, mode=task.mode, seed=task.seed)
    try:
        result = await controller.run_job(request)
    finally:
        await devices.close()
    scoops = [e for e in devices.sim.world.events if e.kind == "scoop"] if devices.sim else []
    return result, float(scoops[-1].detail["mass_mg"]) if scoops else None


def run_job(task: JobTask) -> JobRow:
    """One weighing job as a CSV row (error 0 − target when nothing reached the vial)."""
    result, scooped = run_fast(_weigh(task))
    final = result.final_mg if result.final_mg is not None else 0.0
    error = final - task.target_mg
    last = result.scoop_attempts[-1] if result.scoop_attempts else None
    return {
        "powder": task.material.name,
        "mode": task.mode,
        "target_mg": task.target_mg,
        "run": task.run,
        "seed": task.seed,
        "outcome": result.outcome.value,
        "final_mg": final,
        "error_mg": error,
        "abs_error_mg": abs(error),
        "scoop_attempts": len(result.scoop_attempts),
        "final_pitch_deg": last.pitch_deg if last else "",
        "final_depth_mm": last.depth_mm if last else "",
        "final_p_fill": last.p_fill if last else "",
        "scooped_mg": "" if scooped is None else scooped,
        "dispense_velocity": result.dispense_velocity,
        "dispense_steps": len(result.dispense_steps),
        "robot_time_s": result.total_s,
    }


def run_end_to_end(
    lab: LabConfig,
    materials: Sequence[Material],
    out_dir: Path,
    *,
    runs: int = RUNS,
    targets: Sequence[float] = TARGETS_MG,
    modes: Sequence[str] = paper.MODES,
    seed: int = 0,
    workers: int = 1,
    policy: str | None = None,
    progress: bool = False,
) -> tuple[list[JobRow], list[Path]]:
    """Tables 2–3: end_to_end.csv (one row per job), end_to_end_summary.csv, end_to_end.png, end_to_end.md."""
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    spec = policy or lab.dispense.policy_model
    tasks = [
        JobTask(lab, m, mode, float(t), k + 1, task_seed(seed, "e2e", m.name, int(t * 1000), k), spec)
        for t in targets
        for mode in modes
        for m in materials
        for k in range(runs)
    ]
    rows = run_tasks(run_job, tasks, workers=workers, desc="end-to-end jobs", progress=progress)
    out_dir = Path(out_dir)
    cells = summarise(rows)
    return rows, [
        write_csv(out_dir / "end_to_end.csv", rows),
        write_csv(out_dir / "end_to_end_summary.csv", cells),
        plot_end_to_end(cells, out_dir / "end_to_end.png"),
        _summary_md(rows, cells, out_dir / "end_to_end.md", seed, spec, runs),
    ]


def summarise(rows: Sequence[Row]) -> list[SummaryCell]:
    """One row per (target, mode, powder) with the simulated and the paper's mean ± sd."""
    cells: list[SummaryCell] = []
    keys = dict.fromkeys((r["target_mg"], r["mode"], r["powder"]) for r in rows)
    for target, mode, powder in keys:
        group = [r for r in rows if (r["target_mg"], r["mode"], r["powder"]) == (target, mode, powder)]
        mae, sd = mean_sd(r["abs_error_mg"] for r in group)
        ref = paper.paper_cell(target, mode, powder)
        cells.append(
            {
                "target_mg": target,
                "mode": mode,
                "powder": powder,
                "runs": len(group),
                "mae_mg": mae,
                "sd_mg": sd,
                "mean_signed_error_mg": float(np.mean([r["error_mg"] for r in group])),
                "ok": sum(r["outcome"] == "ok" for r in group),
                "not_dispensed": sum(r["dispense_steps"] == 0 for r in group),
                "scoop_attempts": float(np.mean([r["scoop_attempts"] for r in group])),
                "robot_time_s": float(np.mean([r["robot_time_s"] for r in group])),
                "paper_mae_mg": ref[0] if ref else "",
                "paper_sd_mg": ref[1] if ref else "",
            }
        )
    return cells


def method_overview(rows: Sequence[Row]) -> list[MethodOverview]:
    """Per method over every job of both tables: the paper's 'average error across all trials'."""
    out: list[MethodOverview] = []
    for mode in dict.fromkeys(r["mode"] for r in rows):
        group = [r for r in rows if r["mode"] == mode]
        mae, sd = mean_sd(r["abs_error_mg"] for r in group)
        out.append(
            {
                "mode": mode,
                "jobs": len(group),
                "mae_mg": mae,
                "sd_mg": sd,
                "scoop_attempts": float(np.mean([r["scoop_attempts"] for r in group])),
                "robot_time_s": float(np.mean([r["robot_time_s"] for r in group])),
                "ok": sum(r["outcome"] == "ok" for r in group),
                "paper_mae_mg": paper.OVERALL_MEAN_MG.get(mode, ""),
            }
        )
    return out


def plot_end_to_end(cells: Sequence[Row], path: Path) -> Path:
    plt = pyplot()
    targets = sorted({c["target_mg"] for c in cells})
    modes = list(dict.fromkeys(c["mode"] for c in cells))
    powders = list(dict.fromkeys(c["powder"] for c in cells))
    fig, axes = plt.subplots(len(targets), 1, figsize=(12, 4.2 * len(targets)), squeeze=False)
    width = 0.8 / len(modes)
    for ax, target in zip(axes[:, 0], targets, strict=True):
        for i, mode in enumerate(modes):
            got = {c["powder"]: c for c in cells if c["target_mg"] == target and c["mode"] == mode}
            x = np.arange(len(powders)) + (i - (len(modes) - 1) / 2) * width
            maes = [got[p]["mae_mg"] for p in powders]
            ax.bar(
                x,
                maes,
                width,
                yerr=clipped_sd(maes, [got[p]["sd_mg"] for p in powders]),
                capsize=2,
                label=f"{mode} (sim)",
                alpha=0.85,
            )
            refs = [got[p]["paper_mae_mg"] for p in powders]
            ax.scatter(
                x,
                [r if r != "" else np.nan for r in refs],
                marker="_",
                s=200,
                color="black",
                label="paper" if i == 0 else None,
                zorder=3,
            )
        ax.set_xticks(np.arange(len(powders)), powders)
        ax.set_ylabel("|error| (mg)")
        ax.set_title(
            f"target {target:g} mg: mean absolute error ± sd, lower bar clipped at 0 mg "
            "(bars: sim, black ticks: paper)"
        )
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8, ncol=5)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def tables_markdown(rows: Sequence[Row]) -> str:
    """Tables 2 and 3, each method's simulated row above the paper's, then the per-method overview."""
    cells = summarise(rows)
    powders = list(dict.fromkeys(r["powder"] for r in rows))
    text = ""
    for target in sorted({c["target_mg"] for c in cells}):
        body = []
        for mode in dict.fromkeys(c["mode"] for c in cells):
            got = {c["powder"]: c for c in cells if c["target_mg"] == target and c["mode"] == mode}
            body.append(
                [
                    f"{paper.MODE_LABELS.get(mode, mode)} — **sim**",
                    *(pm(got[p]["mae_mg"], got[p]["sd_mg"]) for p in powders),
                ]
            )
            body.append(
                [
                    "  paper",
                    *(pm(*ref) if (ref := paper.paper_cell(target, mode, p)) else "—" for p in powders),
                ]
            )
        table = "Table 2" if target == 15.0 else "Table 3" if target == 20.0 else "Target"
        text += f"\n### {table}: {target:g} mg target, mean absolute error ± sd (mg)\n\n"
        text += markdown_table(["method", *powders], body)
    overview = method_overview(rows)
    text += "\n### Per method, all powders and both targets\n\n" + markdown_table(
        [
            "method",
            "jobs",
            "sim |error| (mg)",
            "paper mean (mg)",
            "within tolerance",
            "scoop attempts / job",
            "robot time / job (s)",
        ],
        [
            [
                paper.MODE_LABELS.get(o["mode"], o["mode"]),
                o["jobs"],
                pm(o["mae_mg"], o["sd_mg"]),
                o["paper_mae_mg"],
                f"{o['ok']}/{o['jobs']}",
                f"{o['scoop_attempts']:.2f}",
                f"{o['robot_time_s']:.0f}",
            ]
            for o in overview
        ],
    )
    return text


def _summary_md(rows: Sequence[Row], cells: Sequence[Row], path: Path, seed: int, spec: str, runs: int) -> Path:
    attempts = markdown_table(
        ["target", "method", *dict.fromkeys(c["powder"] for c in cells)],
        [
            [
                f"{t:g} mg",
                m,
                *(
                    f"{c['scoop_attempts']:.1f} / {c['robot_time_s']:.0f} s / {c['mean_signed_error_mg']:+.1f}"
                    for c in cells
                    if c["target_mg"] == t and c["mode"] == m
                ),
            ]
            for t, m in dict.fromkeys((c["target_mg"], c["mode"]) for c in cells)
        ],
    )
    path.write_text(
        "# End-to-end weighing (Section 3.4, Tables 2–3) — simulated lab\n\n"
        f"{runs} runs per cell, seed {seed}, "
        f"policy `{spec}`. Standard deviations are sample sd (n − 1).\n"
        + tables_markdown(rows)
        + "\n### Scoop attempts / robot time / mean signed error per weighing\n\n"
        + attempts
    )
    return path
