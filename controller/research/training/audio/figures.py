"""Figures of the audio evaluation for docs/audio.md (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from powderbot.controller.research.training.audio.dataset import AudioDataset
from powderbot.controller.research.training.audio.evaluate import Report
from powderbot.controller.research.training.audio.train import Fitted
from powderbot.models.audio import features as F


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def spectrograms(ds: AudioDataset, out: Path) -> Path:
    """One pour of ~20–60 mg and one dosing step of 1–3 mg per powder (dB, time × frequency)."""
    plt = _plt()
    names = ds.material_names
    fig, axes = plt.subplots(2, len(names), figsize=(2.3 * len(names), 5), sharey=True)
    for col, name in enumerate(names):
        m = ds.material == col
        for row, (kind, lo, hi) in enumerate((("pour", 20, 60), ("step", 1, 3))):
            idx = np.flatnonzero(m & (ds.kind == kind) & (ds.mass_mg > lo) & (ds.mass_mg < hi))
            ax = axes[row, col]
            if len(idx):
                db = ds.x[idx[0]] * F.DB_SCALE - F.DB_OFFSET
                ax.imshow(db.T, origin="lower", aspect="auto", vmin=-70, vmax=-30, cmap="magma",
                          extent=(0, db.shape[0] * F.FRAME_S, 0, F.MAX_FREQ_HZ / 1000))
                ax.set_title(f"{name} {kind}\n{ds.mass_mg[idx[0]]:.1f} mg", fontsize=8)
            ax.tick_params(labelsize=7)
    axes[0, 0].set_ylabel("kHz")
    axes[1, 0].set_ylabel("kHz")
    fig.supxlabel("s")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def rmse_per_powder(report: Report, out: Path) -> Path:
    plt = _plt()
    models = list(report.per_powder)
    powders = list(next(iter(report.per_powder.values())))
    fig, ax = plt.subplots(figsize=(10, 3.5))
    w = 0.8 / len(models)
    for i, model in enumerate(models):
        ax.bar(np.arange(len(powders)) + i * w, [report.per_powder[model][p] for p in powders], w, label=model)
    ax.set_xticks(np.arange(len(powders)) + 0.4 - w / 2, powders)
    ax.set_ylabel("RMSE (mg), non-empty test clips")
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def learning_curve(report: Report, out: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.2, 3.5))
    sizes = sorted(report.learning_curve, key=int)
    for model in next(iter(report.learning_curve.values())):
        ax.plot([int(s) for s in sizes], [report.learning_curve[s][model] for s in sizes], "o-", label=model)
    ax.set_xscale("log")
    ax.set_xticks([int(s) for s in sizes], [s for s in sizes])  # the sizes run, not log-minor clutter
    ax.minorticks_off()
    if "mean_of_training" in report.baseline_rmse_mg:
        ax.axhline(report.baseline_rmse_mg["mean_of_training"], color="grey", ls="--", lw=1,
                   label="training mean")
    ax.set_xlabel("training clips (all powders)")
    ax.set_ylabel("RMSE (mg)")
    ax.set_ylim(0, None)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def real_time(fitted: dict[str, Fitted], ds: AudioDataset, pours: np.ndarray, out: Path) -> Path:
    """Fig. 3.12: the spectrogram of a test pour above the GRU's and the SumGRU's running estimates."""
    plt = _plt()
    i = pours[int(np.argmax(ds.mass_mg[pours]))] if len(pours) else 0
    fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    t = (np.arange(ds.x.shape[1]) + 1) * F.FRAME_S
    axes[0].imshow((ds.x[i] * F.DB_SCALE - F.DB_OFFSET).T, origin="lower", aspect="auto", cmap="magma",
                   extent=(0, t[-1], 0, F.MAX_FREQ_HZ / 1000), vmin=-70, vmax=-30)
    axes[0].set_ylabel("kHz")
    axes[0].set_title(f"{ds.material_names[ds.material[i]]}: pour of {ds.mass_mg[i]:.1f} mg")
    axes[1].plot(t, ds.cum_mg[i], "k-", label="landed (simulator truth)")
    axes[1].axhline(ds.mass_mg[i], color="k", ls=":", lw=0.8)
    for name in ("gru", "lstm", "sumgru"):
        if name in fitted:
            axes[1].plot(t, fitted[name].series(ds.x[i : i + 1])[0], label=name)
    axes[1].set_xlabel("s")
    axes[1].set_ylabel("mg")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def pour_to_mass(trials: list[Any], out: Path) -> Path:
    """Fig. 3.11: commanded against poured mass, per powder."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4))
    for name in sorted({t.material for t in trials}):
        sel = [t for t in trials if t.material == name]
        ax.plot([t.target_mg for t in sel], [t.poured_mg for t in sel], "o", ms=3, label=name)
    top = max(max(t.target_mg for t in trials), max(t.poured_mg for t in trials))
    ax.plot([0, top], [0, top], "k:", lw=0.8)
    ax.set_xlabel("commanded (mg)")
    ax.set_ylabel("poured (mg)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
