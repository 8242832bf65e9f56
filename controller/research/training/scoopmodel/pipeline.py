"""The commands behind `powderbot scoopmodel data|train|eval`, as functions returning JSON-ready dicts."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from powderbot.controller.research.training.scoopmodel import evaluate as ev
from powderbot.controller.research.training.scoopmodel.data import ScoopDataset, generate
from powderbot.controller.research.training.scoopmodel.train import TrainConfig, export_onnx, train
from powderbot.drivers.lab.materials import Material
from powderbot.models.scoopmodel.planner import ActionRanges
from powderbot.models.scoopmodel.runtime import ScoopModel

LEARNING_FRACTIONS = (0.05, 0.15, 0.4, 1.0)


def make_data(
    materials: Sequence[Material], per_material: int, seed: int, ranges: ActionRanges, out: Path
) -> dict[str, Any]:
    data = generate(materials, per_material, seed, ranges)
    data.save(out)
    return {"samples": len(data), "materials": data.names, "path": str(out), "mean_mass_mg": float(data.mass_mg.mean())}


def train_and_export(
    data_path: Path, model_path: Path, materials: dict[str, Material], config: TrainConfig
) -> dict[str, Any]:
    """Train on five sixths of the data, export ONNX, report the held-out sixth against the baseline."""
    data = ScoopDataset.load(data_path)
    tr, te = ev.split(data, config.seed)
    export_onnx(train(tr, config), model_path)
    report = ev.evaluate_model(ScoopModel(model_path), tr, te, materials)
    report["model"] = str(model_path)
    report["onnx_bytes"] = model_path.stat().st_size
    return report


def learning_curve(
    data_path: Path, work: Path, materials: dict[str, Material], config: TrainConfig
) -> list[dict[str, Any]]:
    """Test RMSE after training on growing shares of the training split (same test set throughout)."""
    data = ScoopDataset.load(data_path)
    tr, te = ev.split(data, config.seed)
    rows = []
    for f in LEARNING_FRACTIONS:
        idx = np.random.default_rng(config.seed + 1).permutation(len(tr))[: max(50, int(len(tr) * f))]
        sub = tr.subset(idx)
        path = export_onnx(train(sub, config), work / f"scoopmodel_{len(sub)}.onnx")
        r = ev.evaluate_model(ScoopModel(path), tr, te, materials)  # baseline payloads from the full train split
        rows.append(
            {k: r[k] for k in ("rmse_mg", "baseline_rmse_mg", "h_rmse_mm", "baseline_h_rmse_mm", "unchanged_h_rmse_mm")}
            | {"train_samples": len(sub)}
        )
    return rows


def evaluate_all(
    data_path: Path,
    model_path: Path,
    materials: dict[str, Material],
    trials: int,
    seed: int,
    ranges: ActionRanges,
    figures: Path | None,
    learning: list[dict[str, Any]] | None = None,
    trained: dict[str, Material] | None = None,
) -> dict[str, Any]:
    """RMSE vs baseline on the test split, then planned-scoop error per powder with CEM on the model and
    on the baseline. Goals are drawn between the 20th and 80th percentile of that powder's training scoops
    (all training scoops for a held-out powder). `trained`: the data's powders, for the RMSE part, when
    `materials` names held-out ones only (default: `materials`)."""
    data = ScoopDataset.load(data_path)
    tr, te = ev.split(data, seed)
    model = ScoopModel(model_path)
    report = ev.evaluate_model(model, tr, te, trained or materials)
    payload = ev.payloads_mg(tr)
    planned = []
    for name, material in materials.items():
        sel = tr.material == tr.names.index(name) if name in tr.names else None
        masses = tr.mass_mg[sel] if sel is not None and sel.any() else tr.mass_mg
        goal = (float(np.percentile(masses, 20)), float(np.percentile(masses, 80)))
        pay = payload.get(name, float(masses.max()))
        planned.append(
            ev.planned_scoop_errors(
                ev.onnx_predictor(model, material), "model", material, goal, trials, seed + 100, ranges
            )
        )
        planned.append(
            ev.planned_scoop_errors(
                ev.baseline_predictor(material, pay), "baseline", material, goal, trials, seed + 100, ranges
            )
        )
    report["planned_scoops"] = ev.planned_summary(planned)
    if learning is not None:
        report["learning_curve"] = learning
    if figures is not None:
        ev.plot_planned(planned, figures / "scoopmodel_planned.png")
        if learning:
            ev.plot_learning_curve(learning, figures / "scoopmodel_learning_curve.png")
    return report
