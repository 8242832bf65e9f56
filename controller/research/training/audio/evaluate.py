"""Evaluation as the thesis did it (§3.4), on the simulated data set.

- `all_materials`: one model for all powders (70/15/15 per powder), RMSE per powder on the
  non-empty test clips (§3.4.2), split by clip kind and by mass level (where audio works);
- `leave_one_level_out`: five folds by mass percentile within each powder (§3.4.4);
- `leave_one_material_out`: train on the other powders, test on the held-out one (§3.4.3), and
  the held-out TOML powders on the all-powder model;
- `learning_curve`: RMSE over training-set size (§3.4.5);
- `real_time`: per-frame behaviour on test pours: SumGRU monotone, GRU overshoot (Fig. 3.12).

Empty clips are trained on and reported separately (the thesis filtered them from its test sets).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from powderbot.controller.research.training.audio.dataset import AudioDataset
from powderbot.controller.research.training.audio.train import MODELS, Fitted, TrainConfig, fit

EMPTY_MG = 0.05  # a clip is empty if less than this fell (below the balance's 0.1 mg readability)
MASS_LEVELS_MG = ((EMPTY_MG, 2.0), (2.0, 10.0), (10.0, 1e9))
CURVE_SIZES = (125, 500, 1000)  # training clips per learning-curve point (`--curve-size` overrides)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2))) if len(a) else float("nan")


def split(ds: AudioDataset, seed: int, shares: tuple[float, float] = (0.7, 0.15)) -> tuple[np.ndarray, ...]:
    """Per-powder random train/validation/test indices."""
    rng = np.random.default_rng(seed)
    parts: list[list[np.ndarray]] = [[], [], []]
    for m in np.unique(ds.material):
        idx = rng.permutation(np.flatnonzero(ds.material == m))
        a, b = int(shares[0] * len(idx)), int((shares[0] + shares[1]) * len(idx))
        for part, chunk in zip(parts, (idx[:a], idx[a:b], idx[b:]), strict=True):
            part.append(chunk)
    return tuple(np.concatenate(p) for p in parts)


def _fit(name: str, ds: AudioDataset, tr: np.ndarray, va: np.ndarray, cfg: TrainConfig) -> Fitted:
    return fit(name, ds.x[tr], ds.mass_mg[tr], ds.x[va], ds.mass_mg[va], cfg)


@dataclass
class Report:
    """Everything `powderbot audio eval --json` prints."""

    rmse_mg: dict[str, float] = field(default_factory=dict)
    per_powder: dict[str, dict[str, float]] = field(default_factory=dict)
    by_level: dict[str, dict[str, float]] = field(default_factory=dict)
    by_kind: dict[str, dict[str, float]] = field(default_factory=dict)
    empty_mean_estimate_mg: dict[str, float] = field(default_factory=dict)
    baseline_rmse_mg: dict[str, float] = field(default_factory=dict)
    leave_one_level_out: dict[str, float] = field(default_factory=dict)
    # per fold: its held-out mass range, clip count, each model's RMSE and the training-mean baseline
    leave_one_level_out_folds: list[dict[str, float]] = field(default_factory=list)
    leave_one_material_out: dict[str, dict[str, float]] = field(default_factory=dict)
    heldout_powders: dict[str, dict[str, float]] = field(default_factory=dict)
    learning_curve: dict[str, dict[str, float]] = field(default_factory=dict)
    real_time: dict[str, dict[str, float]] = field(default_factory=dict)
    train_seconds: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def all_materials(
    ds: AudioDataset, models: tuple[str, ...], cfg: TrainConfig, report: Report, log: Callable[[str], None]
) -> dict[str, Fitted]:
    tr, va, te = split(ds, cfg.seed)
    fitted: dict[str, Fitted] = {}
    y = ds.mass_mg[te]
    nonempty = y > EMPTY_MG
    # The trivial baseline: always say the training mean of non-empty clips.
    ytr = ds.mass_mg[tr]
    report.baseline_rmse_mg["mean_of_training"] = rmse(np.full(nonempty.sum(), ytr[ytr > EMPTY_MG].mean()), y[nonempty])
    for name in models:
        t0 = time.perf_counter()
        f = _fit(name, ds, tr, va, cfg)
        fitted[name] = f
        report.train_seconds[name] = round(time.perf_counter() - t0, 1)
        pred = f.final(ds.x[te])
        report.rmse_mg[name] = rmse(pred[nonempty], y[nonempty])
        report.empty_mean_estimate_mg[name] = float(np.mean(pred[~nonempty])) if (~nonempty).any() else float("nan")
        mats = ds.material[te]
        report.per_powder[name] = {
            powder: rmse(pred[nonempty & (mats == i)], y[nonempty & (mats == i)])
            for i, powder in enumerate(ds.material_names)
        }
        report.by_level[name] = {
            f"{lo:g}-{hi:g} mg" if hi < 1e8 else f">{lo:g} mg": rmse(
                pred[(y > lo) & (y <= hi)], y[(y > lo) & (y <= hi)]
            )
            for lo, hi in MASS_LEVELS_MG
        }
        kinds = ds.kind[te]
        report.by_kind[name] = {
            k: rmse(pred[nonempty & (kinds == k)], y[nonempty & (kinds == k)]) for k in ("pour", "step")
        }
        log(f"all materials: {name}: RMSE {report.rmse_mg[name]:.2f} mg ({report.train_seconds[name]:.0f} s)")
    return fitted


def leave_one_level_out(
    ds: AudioDataset,
    models: tuple[str, ...],
    cfg: TrainConfig,
    report: Report,
    log: Callable[[str], None],
    folds: int = 5,
) -> None:
    """Fold k holds each powder's non-empty clips between its (20k)th and (20k+20)th mass percentile."""
    fold = np.full(len(ds.mass_mg), -1)
    for m in np.unique(ds.material):
        idx = np.flatnonzero((ds.material == m) & (ds.mass_mg > EMPTY_MG))
        edges = np.percentile(ds.mass_mg[idx], np.linspace(0, 100, folds + 1))
        fold[idx] = np.clip(np.searchsorted(edges, ds.mass_mg[idx], side="right") - 1, 0, folds - 1)
    errs: dict[str, list[float]] = {n: [] for n in models}
    base: list[float] = []
    rng = np.random.default_rng(cfg.seed)
    for k in range(folds):
        rest = rng.permutation(np.flatnonzero(fold != k))
        va, tr, te = rest[: len(rest) // 7], rest[len(rest) // 7 :], np.flatnonzero(fold == k)
        y, ytr = ds.mass_mg[te], ds.mass_mg[tr]
        # what a model that learnt nothing of the held-out level says: the training mean (non-empty)
        base.append(rmse(np.full(len(te), ytr[ytr > EMPTY_MG].mean()), y))
        row = {"min_mg": float(y.min()), "max_mg": float(y.max()), "clips": float(len(te)),
               "mean_of_training": base[-1]}
        for name in models:
            f = _fit(name, ds, tr, va, cfg)
            errs[name].append(rmse(f.final(ds.x[te]), y))
            row[name] = errs[name][-1]
        report.leave_one_level_out_folds.append(row)
        log(f"leave-one-level-out fold {k} ({y.min():.2f}-{y.max():.2f} mg, baseline {base[-1]:.1f}): "
            + ", ".join(f"{n} {errs[n][-1]:.1f}" for n in models))
    report.leave_one_level_out = {n: float(np.mean(v)) for n, v in errs.items()}
    report.baseline_rmse_mg["lolo_mean_of_training"] = float(np.mean(base))


def leave_one_material_out(
    ds: AudioDataset,
    models: tuple[str, ...],
    cfg: TrainConfig,
    report: Report,
    log: Callable[[str], None],
    held_out: list[str],
) -> None:
    rng = np.random.default_rng(cfg.seed)
    for powder in held_out:
        m = ds.material_names.index(powder)
        rest = rng.permutation(np.flatnonzero(ds.material != m))
        va, tr = rest[: int(0.15 * len(rest))], rest[int(0.15 * len(rest)) :]
        te = np.flatnonzero((ds.material == m) & (ds.mass_mg > EMPTY_MG))
        report.leave_one_material_out[powder] = {}
        for name in models:
            f = _fit(name, ds, tr, va, cfg)
            report.leave_one_material_out[powder][name] = rmse(f.final(ds.x[te]), ds.mass_mg[te])
        log(
            f"leave-one-material-out {powder}: "
            + ", ".join(f"{n} {v:.1f}" for n, v in report.leave_one_material_out[powder].items())
        )


def heldout_powders(fitted: dict[str, Fitted], heldout: AudioDataset, report: Report) -> None:
    """TOML powders no model was trained on, on the all-powder models."""
    for i, powder in enumerate(heldout.material_names):
        sel = (heldout.material == i) & (heldout.mass_mg > EMPTY_MG)
        report.heldout_powders[powder] = {
            n: rmse(f.final(heldout.x[sel]), heldout.mass_mg[sel]) for n, f in fitted.items()
        }


def learning_curve(
    ds: AudioDataset,
    models: tuple[str, ...],
    cfg: TrainConfig,
    report: Report,
    log: Callable[[str], None],
    sizes: tuple[int, ...],
) -> None:
    tr, va, te = split(ds, cfg.seed)
    sel = ds.mass_mg[te] > EMPTY_MG
    rng = np.random.default_rng(cfg.seed + 1)
    order = rng.permutation(tr)
    for size in sizes:
        if size > len(order):  # said, not silently dropped: the caller asked for this point
            note = f"learning curve n={size} skipped: the training set has only {len(order)} clips"
            report.notes.append(note)
            log(note)
            continue
        report.learning_curve[str(size)] = {}
        for name in models:
            f = _fit(name, ds, order[:size], va, cfg)
            report.learning_curve[str(size)][name] = rmse(f.final(ds.x[te][sel]), ds.mass_mg[te][sel])
        log(
            f"learning curve n={size}: "
            + ", ".join(f"{n} {v:.1f}" for n, v in report.learning_curve[str(size)].items())
        )


def real_time(fitted: dict[str, Fitted], ds: AudioDataset, report: Report, seed: int) -> np.ndarray:
    """Per-frame behaviour on the test pours of over 10 mg; returns their indices for the figure."""
    _, _, te = split(ds, seed)
    pours: np.ndarray = te[(ds.kind[te] == "pour") & (ds.mass_mg[te] > 10.0)]
    for name in ("lstm", "gru", "sumfc", "sumgru"):
        if name not in fitted:
            continue
        s = fitted[name].series(ds.x[pours])
        y = ds.mass_mg[pours][:, None]
        drops = np.diff(s, axis=1) < -1e-4
        report.real_time[name] = {
            "share_of_frames_decreasing": float(drops.mean()),
            "mean_overshoot_mg": float(np.mean(np.maximum(s.max(axis=1) - y[:, 0], 0.0))),
            "share_of_pours_overshooting_1mg": float(np.mean(s.max(axis=1) > y[:, 0] + 1.0)),
            # how far behind the true cumulative mass the estimate runs, mid-pour (lag)
            "mean_abs_error_along_pour_mg": float(np.mean(np.abs(s - ds.cum_mg[pours]))),
        }
    return pours


def run_all(
    ds: AudioDataset,
    heldout: AudioDataset | None,
    cfg: TrainConfig,
    log: Callable[[str], None],
    *,
    models: tuple[str, ...] = MODELS,
    quick_cfg: TrainConfig | None = None,
    lomo: list[str] | None = None,
    sizes: tuple[int, ...] = CURVE_SIZES,
    protocols: tuple[str, ...] = ("all", "lolo", "lomo", "curve"),
) -> tuple[Report, dict[str, Fitted]]:
    report = Report()
    fitted = all_materials(ds, models, cfg, report, log)
    real_time(fitted, ds, report, cfg.seed)
    if heldout is not None:
        heldout_powders(fitted, heldout, report)
    side = quick_cfg or cfg
    if "lolo" in protocols:
        leave_one_level_out(ds, models, side, report, log)
    if "lomo" in protocols:
        leave_one_material_out(ds, models, side, report, log, lomo or list(ds.material_names))
    if "curve" in protocols:
        learning_curve(ds, models, side, report, log, sizes)
    return report, fitted
