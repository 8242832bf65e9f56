"""A job's balance trace: mass against dispensing time, from its stored events, and its PNG plot.

Time is robot time spent dispensing: the tare reading is t = 0 and each `dispense_step` adds its
own `duration_s`. That axis does not depend on the daemon's simulation speedup (wall time would).
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from typing import Any

from powderbot.controller.plots import DPI, pyplot


def mass_trace(events: Iterable[dict[str, Any]]) -> list[tuple[float, float]]:
    """(t_s, mass_mg) points of a job's events, in order: tare readings at the current t, then steps."""
    points: list[tuple[float, float]] = []
    t = 0.0
    for event in events:
        data = event.get("data") or {}
        if event.get("kind") == "scale_reading" and isinstance(data.get("mass_mg"), int | float):
            points.append((t, float(data["mass_mg"])))
        elif event.get("kind") == "dispense_step" and isinstance(data.get("reading_mg"), int | float):
            t += float(data.get("duration_s") or 0.0)
            points.append((t, float(data["reading_mg"])))
    return points


def plot_png(job: dict[str, Any], events: Iterable[dict[str, Any]]) -> bytes:
    """The job's mass against time as PNG bytes (matplotlib Agg), with its target and tolerance band."""
    plt = pyplot()
    request = job.get("request") or {}
    result = job.get("result") or {}
    target = float(request.get("target_mg") or result.get("target_mg") or 0.0)
    tolerance = result.get("tolerance_mg") or request.get("tolerance_mg")
    points = mass_trace(events)
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    try:
        if tolerance:
            ax.axhspan(target - tolerance, target + tolerance, color="tab:green", alpha=0.15,
                       label=f"target ± {tolerance:g} mg")
        ax.axhline(target, color="tab:green", lw=1, ls="--", label=f"target {target:g} mg")
        if points:
            ts, ms = zip(*points, strict=True)
            ax.plot(ts, ms, "o-", ms=3, lw=1.2, color="tab:blue", label="balance reading")
        else:
            ax.text(0.5, 0.5, "no balance readings yet", transform=ax.transAxes, ha="center", va="center")
        outcome = job.get("outcome") or job.get("status", "")
        ax.set_title(f"job {job.get('id', '?')}: {request.get('material', '?')} → {outcome}", fontsize=10)
        ax.set_xlabel("dispensing time (robot s)")
        ax.set_ylabel("mass on the balance (mg)")
        ax.set_ylim(bottom=min(0.0, *(m for _, m in points)) if points else 0.0)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        fig.tight_layout()
        out = io.BytesIO()
        fig.savefig(out, format="png", dpi=DPI)
        return out.getvalue()
    finally:
        plt.close(fig)
