"""The thesis's evaluation on the simulated bed: RMSE against the geometric baseline, a learning curve,
and the error of planned scoops (CEM on the model, executed on a fresh simulated bed)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from powderbot.controller.research.training.scoopmodel.data import BED_STATES, ScoopDataset, initial_bed
from powderbot.drivers.lab.heightgrid import ContainerGrid
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim.bed import eqn1_path_mm
from powderbot.models.scoopmodel.baseline import baseline_predict
from powderbot.models.scoopmodel.planner import ActionRanges, MassPredictor, ScoopConstraints, plan_scoop
from powderbot.models.scoopmodel.runtime import ScoopModel

TEST_FRACTION = 1.0 / 6.0  # the thesis held out a sixth for testing


def split(data: ScoopDataset, seed: int) -> tuple[ScoopDataset, ScoopDataset]:
    idx = np.random.default_rng(seed).permutation(len(data))
    n_test = int(len(idx) * TEST_FRACTION)
    return data.subset(idx[n_test:]), data.subset(idx[:n_test])


def payloads_mg(train: ScoopDataset) -> dict[str, float]:
    """The spatula's payload per powder as the thesis measured it: the largest scoop seen in training."""
    return {n: float(train.mass_mg[train.material == i].max()) for i, n in enumerate(train.names)}


def baseline_on(
    data: ScoopDataset, materials: dict[str, Material], payload: dict[str, float]
) -> tuple[np.ndarray, np.ndarray]:
    mass = np.zeros(len(data))
    after = np.zeros_like(data.after)
    for i, name in enumerate(data.names):
        sel = data.material == i
        if sel.any():
            m, a = baseline_predict(
                data.maps[sel], data.actions[sel], materials[name].density_mg_per_mm3, payload[name]
            )
            mass[sel], after[sel] = m, a
    return mass, after


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, dtype=float) - np.asarray(b, dtype=float)) ** 2)))


@dataclass
class PlannedScoops:
    material: str
    predictor: str
    trials: int
    mean_error_mg: float
    sd_error_mg: float
    mean_abs_error_mg: float
    unreachable: int
    goals_mg: list[float] = field(default_factory=list)
    errors_mg: list[float] = field(default_factory=list)


def planned_scoop_errors(
    predictor: MassPredictor,
    predictor_name: str,
    material: Material,
    goal_range_mg: tuple[float, float],
    trials: int,
    seed: int,
    ranges: ActionRanges,
    grid: ContainerGrid | None = None,
) -> PlannedScoops:
    """Plan a scoop for a random goal on a bed in a random state, execute it on the simulated bed, and
    record actual − goal; each trial gets a new bed."""
    grid = grid or ContainerGrid()
    constraints = ScoopConstraints(grid)
    rng = np.random.default_rng(seed)
    goals, errors, unreachable = [], [], 0
    for k in range(trials):
        bed = initial_bed(grid, material, BED_STATES[k % len(BED_STATES)], rng, ranges, constraints)
        goal = float(rng.uniform(*goal_range_mg))
        try:
            plan = plan_scoop(predictor, bed.height_mm, bed.mask, goal, constraints, rng, ranges=ranges)
        except ValueError:  # no feasible stroke at all on this bed: what should raise the depletion alert
            unreachable += 1
            continue
        unreachable += not plan.reachable
        a = plan.action
        result = bed.scoop(eqn1_path_mm(a.x_mm, a.y_mm, a.z_mm, a.depth_mm, a.length_mm), a.pitch_deg, material, rng)
        goals.append(goal)
        errors.append(result.load.mass_mg(material) - goal)
    e = np.array(errors)
    return PlannedScoops(
        material.name,
        predictor_name,
        trials,
        float(e.mean()),
        float(e.std(ddof=1)),
        float(np.abs(e).mean()),
        unreachable,
        goals,
        errors,
    )


def onnx_predictor(model: ScoopModel, material: Material) -> MassPredictor:
    from powderbot.models.scoopmodel.planner import model_predictor

    return model_predictor(model.predict, material)


def baseline_predictor(material: Material, payload_mg: float) -> MassPredictor:
    def predict(maps: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return baseline_predict(maps, actions, material.density_mg_per_mm3, payload_mg)[0]

    return predict


def evaluate_model(
    model: ScoopModel, train: ScoopDataset, test: ScoopDataset, materials: dict[str, Material]
) -> dict[str, object]:
    """RMSE of mass and H′ on the test set, model vs baseline (and vs 'nothing moves' for H′), per powder."""
    payload = payloads_mg(train)
    pm, ph = model.predict(test.maps, test.features)
    bm, bh = baseline_on(test, materials, payload)
    per: dict[str, dict[str, float]] = {}
    for i, name in enumerate(test.names):
        s = test.material == i
        per[name] = {
            "rmse_mg": rmse(pm[s], test.mass_mg[s]),
            "baseline_rmse_mg": rmse(bm[s], test.mass_mg[s]),
            "h_rmse_mm": rmse(ph[s], test.after[s]),
            "baseline_h_rmse_mm": rmse(bh[s], test.after[s]),
            "mean_mass_mg": float(test.mass_mg[s].mean()),
        }
    return {
        "test_samples": len(test),
        "train_samples": len(train),
        "rmse_mg": rmse(pm, test.mass_mg),
        "baseline_rmse_mg": rmse(bm, test.mass_mg),
        "h_rmse_mm": rmse(ph, test.after),
        "baseline_h_rmse_mm": rmse(bh, test.after),
        "unchanged_h_rmse_mm": rmse(test.maps, test.after),
        "per_material": per,
        "payload_mg": payload,
    }


def planned_summary(results: Sequence[PlannedScoops]) -> list[dict[str, object]]:
    return [{k: v for k, v in asdict(r).items() if k not in ("goals_mg", "errors_mg")} for r in results]


def plot_learning_curve(curve: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    n = [c["train_samples"] for c in curve]
    axes[0].plot(n, [c["rmse_mg"] for c in curve], "o-", label="model")
    axes[0].plot(n, [c["baseline_rmse_mg"] for c in curve], "s--", label="geometric baseline")
    axes[0].set(xlabel="training samples", ylabel="mass RMSE (mg)", xscale="log")
    axes[1].plot(n, [c["h_rmse_mm"] for c in curve], "o-", label="model")
    axes[1].plot(n, [c["baseline_h_rmse_mm"] for c in curve], "s--", label="geometric baseline")
    axes[1].plot(n, [c["unchanged_h_rmse_mm"] for c in curve], ":", label="surface unchanged")
    axes[1].set(xlabel="training samples", ylabel="H′ RMSE (mm)", xscale="log")
    for ax in axes:
        ax.minorticks_off()  # log-scale minor labels collide at these few sizes
        ax.set_xticks(n, [str(k) for k in n])
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_planned(results: Sequence[PlannedScoops], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({r.material for r in results}, key=[r.material for r in results].index)
    preds = sorted({r.predictor for r in results})
    fig, ax = plt.subplots(figsize=(8, 3.5))
    width = 0.8 / len(preds)
    for j, p in enumerate(preds):
        rs = {r.material: r for r in results if r.predictor == p}
        x = np.arange(len(names)) + j * width
        ax.bar(
            x,
            [rs[n].mean_error_mg for n in names],
            width,
            yerr=[rs[n].sd_error_mg for n in names],
            capsize=3,
            label=f"CEM on {p}",
        )
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(names)) + width * (len(preds) - 1) / 2, names)
    ax.set_ylabel("scooped − goal (mg), mean ± sd")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
