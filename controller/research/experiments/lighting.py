"""Section 3.3's lighting test (Fig. 5): does P_fill ≥ t_empty tell good scoops from failed ones
at 40, 130 and 700 lux?

Per illuminance: 15 successful scoops (≥ 20 mg) of every powder, drawn over the calibration's pitch
range; and 60 failures — 15 from an empty container, 15 failed scoops (< 20 mg) each in flour, sand
and pectin, made with steep pitches in a nearly empty container. Classes are set by the scooped mass,
as in the paper; the prediction is the fill estimate against t_empty.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypedDict

import numpy as np

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.plots import DPI, pyplot
from powderbot.controller.research.experiments import paper
from powderbot.controller.research.experiments.calibration import PITCHES_DEG
from powderbot.controller.research.experiments.rig import SimScoopRig
from powderbot.controller.research.experiments.runner import run_tasks, task_seed
from powderbot.controller.research.experiments.tables import Row, markdown_table, write_csv
from powderbot.controller.research.experiments.threshold import MIN_MASS_MG
from powderbot.controller.research.experiments.trials import SimRigSource
from powderbot.drivers.clock import run_fast
from powderbot.drivers.lab.materials import Material

PER_CLASS = 15  # Section 3.3
FAILED_SCOOP_POWDERS = ("flour", "SiO2", "pectin")  # "flour, sand or pectin": their colours span the set
FAILED_PITCHES_DEG = (45.0, 50.0, 55.0, 60.0)  # steep strokes shed the most
LOW_FILL_ABOVE_STROKE_MM = (0.3, 0.8, 1.5, 2.5)  # powder surface this far above the stroke's lowest point
MAX_DRAWS = 40  # per wanted scoop, before giving up on a class that the sim cannot produce


class Confusion(TypedDict):
    """`P_fill ≥ t_empty ⇒ success` against the mass: the four counts and the two per-class accuracies."""

    tp: int
    fn: int
    tn: int
    fp: int
    positive_accuracy: float
    negative_accuracy: float


class LightingAccuracy(TypedDict):
    """At one t_empty: per illuminance (by its `{lux:g}`), over all, and the negatives by source."""

    t_empty: float
    per_lux: dict[str, Confusion]
    overall: Confusion
    negatives_by_kind: dict[str, float]


class LightingResult(TypedDict):
    """lighting.json: the accuracies at the chosen and at the paper's t_empty, and the paper's."""

    seed: int
    chosen: LightingAccuracy
    at_paper_t_empty: LightingAccuracy
    paper: dict[str, float]


class LightingRow(TypedDict):
    """One scoop of lighting.csv: its illuminance and class, the motion, the fill estimate and the mass."""

    lux: float
    kind: str
    powder: str
    pitch_deg: float
    depth_mm: float
    fill_height_mm: float
    p_fill: float
    mass_mg: float
    seed: int


@dataclass(frozen=True)
class LightingTask:
    """One powder and class at every illuminance; its rigs are relit between levels, not rebuilt."""

    lab: LabConfig
    material: Material
    lux_levels: tuple[float, ...]
    kind: str  # "positive", "empty" or "failed"
    count: int
    seed: int


def _run_task(task: LightingTask) -> list[LightingRow]:
    return run_fast(_collect(task))


async def _collect(task: LightingTask) -> list[LightingRow]:
    """At each illuminance, draw scoops until `count` of them fall on the class's side of 20 mg."""
    rng = np.random.default_rng(task.seed)
    lab = task.lab
    rows: list[LightingRow] = []
    rigs: dict[float, SimRigSource] = {}
    for lux in task.lux_levels:
        kept, draws = 0, 0
        while kept < task.count:
            draws += 1
            if draws > MAX_DRAWS * task.count:
                raise RuntimeError(
                    f"lighting: {task.kind} scoops of {task.material.name} at {lux:g} lux: "
                    f"only {kept} of {task.count} in {draws - 1} draws"
                )
            if task.kind == "positive":
                fill, pitch = lab.sim.fill_height_mm, float(rng.choice(PITCHES_DEG))
            elif task.kind == "empty":
                fill, pitch = 0.0, lab.scoop.pitch_init_deg
            else:
                fill = _stroke_bottom_mm(lab) + float(rng.choice(LOW_FILL_ABOVE_STROKE_MM))
                pitch = float(rng.choice(FAILED_PITCHES_DEG))
            if fill not in rigs:
                rig = SimScoopRig(lab, task.material, task.seed + len(rigs), fill_height_mm=fill)
                rigs[fill] = SimRigSource(rig)
            rigs[fill].rig.sim.camera.lux = lux
            m = await rigs[fill].trial(pitch, lab.scoop.depth_init_mm, lab.scoop.length_mm)
            if (m.mass_mg >= MIN_MASS_MG) != (task.kind == "positive"):
                continue  # the mass decides the class (Section 3.3); this draw belongs to the other one
            kept += 1
            rows.append(
                {
                    "lux": lux,
                    "kind": task.kind,
                    "powder": task.material.name,
                    "pitch_deg": pitch,
                    "depth_mm": m.depth_mm,
                    "fill_height_mm": fill,
                    "p_fill": m.p_fill,
                    "mass_mg": m.mass_mg,
                    "seed": task.seed,
                }
            )
    return rows


def _stroke_bottom_mm(lab: LabConfig) -> float:
    """Height above the container floor of the central stroke's lowest point (point A minus D)."""
    a_z_m = lab.locations.scoop_start.z_m
    return (a_z_m - lab.scoop.depth_init_mm / 1000.0 - lab.container.bottom_z_m) * 1000.0


def lighting_tasks(
    lab: LabConfig,
    materials: Sequence[Material],
    seed: int,
    lux_levels: Sequence[float] = paper.LIGHTING_LUX,
    per_class: int = PER_CLASS,
) -> list[LightingTask]:
    by_name = {m.name: m for m in materials}
    failed = [by_name[n] for n in FAILED_SCOOP_POWDERS if n in by_name] or list(materials[:3])
    levels = tuple(float(x) for x in lux_levels)
    tasks = [LightingTask(lab, m, levels, "positive", per_class, task_seed(seed, "light+", m.name)) for m in materials]
    tasks.append(LightingTask(lab, failed[0], levels, "empty", per_class, task_seed(seed, "light0")))
    tasks += [LightingTask(lab, m, levels, "failed", per_class, task_seed(seed, "light-", m.name)) for m in failed]
    return tasks


def confusion(rows: Sequence[Row], t_empty: float) -> Confusion:
    """Counts and per-class accuracies of `P_fill ≥ t_empty ⇒ success` against the mass ground truth."""
    tp = sum(r["kind"] == "positive" and r["p_fill"] >= t_empty for r in rows)
    fn = sum(r["kind"] == "positive" and r["p_fill"] < t_empty for r in rows)
    tn = sum(r["kind"] != "positive" and r["p_fill"] < t_empty for r in rows)
    fp = sum(r["kind"] != "positive" and r["p_fill"] >= t_empty for r in rows)
    return {
        "tp": tp,
        "fn": fn,
        "tn": tn,
        "fp": fp,
        "positive_accuracy": tp / (tp + fn) if tp + fn else float("nan"),
        "negative_accuracy": tn / (tn + fp) if tn + fp else float("nan"),
    }


def accuracies(rows: Sequence[Row], t_empty: float) -> LightingAccuracy:
    """Per illuminance, overall, and per negative source (empty container vs failed scoops)."""
    levels = sorted({r["lux"] for r in rows})
    return {
        "t_empty": t_empty,
        "per_lux": {f"{lux:g}": confusion([r for r in rows if r["lux"] == lux], t_empty) for lux in levels},
        "overall": confusion(rows, t_empty),
        "negatives_by_kind": {
            kind: confusion([r for r in rows if r["kind"] in ("positive", kind)], t_empty)["negative_accuracy"]
            for kind in ("empty", "failed")
        },
    }


def run_lighting(
    lab: LabConfig,
    materials: Sequence[Material],
    out_dir: Path,
    *,
    t_empty: float | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: bool = False,
    per_class: int = PER_CLASS,
    lux_levels: Sequence[float] = paper.LIGHTING_LUX,
) -> tuple[LightingResult, list[Path]]:
    """Fig. 5 on the simulated lab: lighting.csv, lighting_confusion.png, lighting.json, lighting.md."""
    out_dir = Path(out_dir)
    t = lab.scoop.t_empty if t_empty is None else t_empty
    tasks = lighting_tasks(lab, materials, seed, lux_levels, per_class)
    rows = [
        r for chunk in run_tasks(_run_task, tasks, workers=workers, desc="lighting", progress=progress) for r in chunk
    ]
    result: LightingResult = {
        "seed": seed,
        "chosen": accuracies(rows, t),
        "at_paper_t_empty": accuracies(rows, paper.T_EMPTY),
        "paper": paper.LIGHTING_ACCURACY,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "lighting.json"
    json_path.write_text(json.dumps(result, indent=2))
    return result, [
        write_csv(out_dir / "lighting.csv", rows),
        plot_confusion(result["chosen"], out_dir / "lighting_confusion.png"),
        json_path,
        _summary(result, out_dir / "lighting.md"),
    ]


def plot_confusion(acc: LightingAccuracy, path: Path) -> Path:
    plt = pyplot()
    levels = list(acc["per_lux"])
    fig, axes = plt.subplots(1, len(levels), figsize=(4.2 * len(levels), 4))
    for ax, lux in zip(np.atleast_1d(axes), levels, strict=True):
        c = acc["per_lux"][lux]
        matrix = np.array([[c["tp"], c["fn"]], [c["fp"], c["tn"]]])
        ax.imshow(matrix, cmap="Blues")
        for (i, j), v in np.ndenumerate(matrix):
            ax.text(
                j,
                i,
                str(v),
                ha="center",
                va="center",
                fontsize=14,
                color="white" if v > matrix.max() / 2 else "black",
            )
        ax.set_xticks([0, 1], ["success", "failure"])
        ax.set_yticks([0, 1], ["success", "failure"])
        ax.set_xlabel("predicted (P_fill vs t_empty)")
        ax.set_ylabel("actual (mass vs 20 mg)")
        ax.set_title(f"{lux} lux")
    fig.suptitle(f"Empty/successful scoop detection, t_empty = {acc['t_empty']:g} % (Fig. 5)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _accuracy_rows(acc: LightingAccuracy) -> list[list[str | int]]:
    rows: list[list[str | int]] = [
        [
            f"{lux} lux",
            c["tp"],
            c["fn"],
            c["tn"],
            c["fp"],
            f"{100 * c['positive_accuracy']:.2f} %",
            f"{100 * c['negative_accuracy']:.2f} %",
        ]
        for lux, c in acc["per_lux"].items()
    ]
    o = acc["overall"]
    rows.append(
        [
            "all",
            o["tp"],
            o["fn"],
            o["tn"],
            o["fp"],
            f"{100 * o['positive_accuracy']:.2f} %",
            f"{100 * o['negative_accuracy']:.2f} %",
        ]
    )
    return rows


def lighting_markdown(result: LightingResult) -> str:
    header = ["illuminance", "TP", "FN", "TN", "FP", "successful scoops correct", "failed scoops correct"]
    text = ""
    sections: tuple[tuple[Literal["chosen", "at_paper_t_empty"], str], ...] = (
        ("chosen", "calibrated"),
        ("at_paper_t_empty", "paper's"),
    )
    for key, title in sections:
        acc = result[key]
        if key == "at_paper_t_empty" and acc["t_empty"] == result["chosen"]["t_empty"]:
            continue
        by_kind = acc["negatives_by_kind"]
        text += (
            f"\nWith the {title} t_empty = {acc['t_empty']:g} %:\n\n"
            + markdown_table(header, _accuracy_rows(acc))
            + f"\nNegatives correct by source: empty container {100 * by_kind['empty']:.1f} %, "
            f"failed scoops {100 * by_kind['failed']:.1f} %.\n"
        )
    p = result["paper"]
    return text + (
        f"\nPaper (all illuminances): successful scoops {100 * p['positive']:.2f} %, "
        f"failed scoops {100 * p['negative']:.0f} %.\n"
    )


def _summary(result: LightingResult, path: Path) -> Path:
    path.write_text(
        f"# Lighting robustness (Section 3.3, Fig. 5) — simulated lab\n\nSeed {result['seed']}.\n"
        + lighting_markdown(result)
    )
    return path
