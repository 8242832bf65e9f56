"""docs/results.md: every simulated table next to the paper's, written by `powderbot experiment all`."""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from powderbot.controller.research.experiments import paper
from powderbot.controller.research.experiments.calibration import CalibrationResult
from powderbot.controller.research.experiments.end_to_end import JobRow, method_overview, tables_markdown
from powderbot.controller.research.experiments.lighting import LightingResult, lighting_markdown
from powderbot.controller.research.experiments.robustness import ROBUSTNESS_NOTE
from powderbot.controller.research.experiments.tables import Row, markdown_table

FIGURES = ("grid.png", "fill_calibration.png", "lighting_confusion.png", "end_to_end.png")


@dataclass(frozen=True)
class AllResults:
    out_dir: Path
    seed: int
    workers: int
    runs: int
    policy: str
    grid_md: Path
    calibration: CalibrationResult
    lighting: LightingResult
    jobs: list[JobRow]
    wall_s: dict[str, float]
    session_md: Path | None = None  # `experiment session`'s summary, when the run included one


# Which runs share one persistent simulated lab (SimStock) and which give every job a fresh world.
STOCK_NOTE = """Every paper-table run below (grid search, fill calibration, lighting, end-to-end) gives each trial
or job a fresh world with a full container, seeded by the task (`runner.task_seed`), so the four
methods of Tables 2–3 meet the same containers and draws (a paired comparison) and the tables stay
comparable from one regeneration to the next. A lab session (`powderbot experiment session`, below
when included; the daemon and `powderbot soak` likewise) runs its jobs on one persistent simulated lab
(`SimStock`): the containers deplete across jobs, every job draws the next seed of the run's stream,
and each job's seed and starting container mass are recorded (session.csv) so that it can be replayed.
"""


def session_section(session_md: Path) -> str:
    """The session's summary under the report's own heading."""
    body = session_md.read_text().split("\n", 1)[1]
    return f"## A lab session on one persistent lab\n{body}\n"


def _checks(results: AllResults) -> list[list[str]]:
    """The paper's qualitative claims, each answered by the simulated numbers."""
    overview = {o["mode"]: o["mae_mg"] for o in method_overview(results.jobs)}
    order = sorted(overview, key=lambda mode: overview[mode])
    cohesive = [r for r in results.jobs if r["powder"] in ("pectin", "flour")]

    def mae(mode: str, rows: Sequence[Row]) -> float:
        errors = [r["abs_error_mg"] for r in rows if r["mode"] == mode]
        return sum(errors) / len(errors) if errors else float("nan")

    adaptive_c = min(mae("adaptive-dual", cohesive), mae("adaptive-high", cohesive))
    fixed_c = min(mae("fixed-high", cohesive), mae("fixed-low", cohesive))
    acc = results.lighting["chosen"]["overall"]
    return [
        [
            "adaptive-dual has the lowest overall error",
            "yes (1.93 mg)",
            f"{'yes' if order and order[0] == 'adaptive-dual' else 'no'} (order: {', '.join(order)})",
        ],
        [
            "adaptive beats fixed on cohesive powders (pectin, flour)",
            "yes",
            f"{'yes' if adaptive_c < fixed_c else 'no'} "
            f"(best adaptive {adaptive_c:.2f} mg vs best fixed {fixed_c:.2f} mg)",
        ],
        [
            "t_empty from the Section 3.3 rule",
            f"{paper.T_EMPTY:g} %",
            f"{results.calibration.choice.t_empty:g} %"
            + (" (fallback: the rule has no answer, see below)" if results.calibration.choice.infeasible else ""),
        ],
        [
            "successful scoops detected (all lux)",
            f"{100 * paper.LIGHTING_ACCURACY['positive']:.2f} %",
            f"{100 * acc['positive_accuracy']:.2f} %",
        ],
        [
            "failed scoops detected (all lux)",
            f"{100 * paper.LIGHTING_ACCURACY['negative']:.0f} %",
            f"{100 * acc['negative_accuracy']:.2f} %",
        ],
    ]


def write_results(results: AllResults, path: Path) -> Path:
    """The Markdown report; the figures are copied beside it into `<stem>/`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    figure_dir = path.parent / path.stem
    figure_dir.mkdir(exist_ok=True)
    links = {}
    for name in FIGURES:
        source = results.out_dir / name
        if source.exists():
            shutil.copyfile(source, figure_dir / name)
            links[name] = os.path.relpath(figure_dir / name, path.parent)
    grid = results.grid_md.read_text().split("\n", 1)[1].replace("\n## ", "\n### ")  # under our heading
    calibration = (results.out_dir / "fill_calibration.md").read_text().split("\n", 1)[1]
    session = session_section(results.session_md) if results.session_md is not None else ""
    walls = markdown_table(["step", "wall time (s)"], [[k, f"{v:.0f}"] for k, v in results.wall_s.items()])
    text = f"""# Simulated reproduction of the paper's experiments

Generated by `powderbot experiment all --runs {results.runs} --seed {results.seed}
--workers {results.workers}` on the simulated lab (`controller/lab/data/sim_lab.toml`); dispensing policy
`{results.policy}`. Paper numbers are copied from the paper (Sections 3.2–3.4, Tables 2–3) into
`controller/research/experiments/paper.py`.
Raw CSV, per-experiment summaries and figures: `{results.out_dir}`.

## Fresh worlds and a persistent lab

{STOCK_NOTE}
## Paper's claims against the simulation

{markdown_table(["claim", "paper", "simulation"], _checks(results))}
## Grid search (Section 3.2, Fig. 3)

![grid]({links.get("grid.png", "")})
{grid}
## Fill calibration and t_empty (Section 3.3, Fig. 4)

![calibration]({links.get("fill_calibration.png", "")})
{calibration}
## Lighting (Section 3.3, Fig. 5)

![lighting]({links.get("lighting_confusion.png", "")})
{lighting_markdown(results.lighting)}
## End-to-end weighing (Section 3.4, Tables 2 and 3)

{results.runs} runs per cell; every job is a whole weighing through `WeighingController` with its own seed
(shared by the four methods). Vision thresholds: the lab file's t_empty / t_clumps (paper: 16 / 28 %).

![end-to-end]({links.get("end_to_end.png", "")})
{tables_markdown(results.jobs)}
{session}{ROBUSTNESS_NOTE}
## Wall time ({results.workers} worker processes)

{walls}"""
    path.write_text(text)
    return path
