"""A job's balance trace: mass against dispensing time, from its stored events, and its PNG plot.

Time is robot time spent dispensing: the tare reading is t = 0 and each `dispense_step` adds its
own `duration_s`. That axis does not depend on the daemon's simulation speedup (wall time would).
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from powderbot.controller.plots import DPI, pyplot


def mass_trace(events: Iterable[Mapping[str, Any]]) -> list[tuple[float, float]]:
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


@dataclass
class VialTrace:
    """One vial's readings: a batch re-tares for each vial, so each has its own trace and target."""

    vial: int
    target_mg: float
    tolerance_mg: float | None
    points: list[tuple[float, float]] = field(default_factory=list)


def vial_traces(
    events: Iterable[Mapping[str, Any]], target_mg: float, tolerance_mg: float | None
) -> list[VialTrace]:
    """The job's traces, one per `job_started` (one per vial of a batch), on one running time axis.

    Events before any `job_started` (older records) belong to a single trace with the job's target.
    """
    traces: list[VialTrace] = []
    t = 0.0
    for event in events:
        data = event.get("data") or {}
        kind = event.get("kind")
        if kind == "job_started":
            target = data.get("target_mg")
            traces.append(VialTrace(
                int(data.get("vial") or 0),
                float(target) if isinstance(target, int | float) else target_mg,
                data.get("tolerance_mg") if isinstance(data.get("tolerance_mg"), int | float) else tolerance_mg,
            ))
            continue
        if kind not in ("scale_reading", "dispense_step"):
            continue
        if not traces:
            traces.append(VialTrace(0, target_mg, tolerance_mg))
        if kind == "scale_reading" and isinstance(data.get("mass_mg"), int | float):
            traces[-1].points.append((t, float(data["mass_mg"])))
        elif kind == "dispense_step" and isinstance(data.get("reading_mg"), int | float):
            t += float(data.get("duration_s") or 0.0)
            traces[-1].points.append((t, float(data["reading_mg"])))
    return traces


# What an empty plot says, by the job's status: a job that never weighed anything says why.
NO_READINGS = {
    "queued": "queued: no balance readings yet",
    "running": "running: no balance readings yet",
    "cancelled": "cancelled before it started: nothing was weighed",
}


def plot_png(job: Mapping[str, Any], events: Iterable[Mapping[str, Any]]) -> bytes:
    """The job's mass against time as PNG bytes (matplotlib Agg): per vial, its trace, target and band."""
    plt = pyplot()
    request = job.get("request") or {}
    result = job.get("result") or {}
    target = float(request.get("target_mg") or result.get("target_mg") or 0.0)
    tolerance = result.get("tolerance_mg") or request.get("tolerance_mg")
    traces = vial_traces(events, target, tolerance)
    points = [p for trace in traces for p in trace.points]
    status = str(job.get("status") or "")
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    try:
        if len(traces) <= 1:
            band = traces[0].tolerance_mg if traces else tolerance
            goal = traces[0].target_mg if traces else target
            if band:
                ax.axhspan(goal - band, goal + band, color="tab:green", alpha=0.15, label=f"target ± {band:g} mg")
            ax.axhline(goal, color="tab:green", lw=1, ls="--", label=f"target {goal:g} mg")
            if points:
                ts, ms = zip(*points, strict=True)
                ax.plot(ts, ms, "o-", ms=3, lw=1.2, color="tab:blue", label="balance reading")
        else:
            _plot_vials(ax, traces)
        if not points:
            message = NO_READINGS.get(status, f"{status or 'ended'} before anything was weighed: no balance readings")
            ax.text(0.5, 0.5, message, transform=ax.transAxes, ha="center", va="center")
        outcome = job.get("outcome") or status
        vials = f", {len(traces)} vials" if len(traces) > 1 else ""
        ax.set_title(f"job {job.get('id', '?')}: {request.get('material', '?')}{vials} → {outcome}", fontsize=10)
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


def _plot_vials(ax: Any, traces: list[VialTrace]) -> None:
    """A batch: each vial's trace in its own colour, with its own target and band over its own span."""
    colours = ["tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:red"]
    for i, trace in enumerate(traces):
        colour = colours[i % len(colours)]
        if not trace.points:
            continue
        ts, ms = zip(*trace.points, strict=True)
        start, end = ts[0], max(ts[-1], ts[0] + 1e-6)
        if trace.tolerance_mg:
            ax.fill_between([start, end], trace.target_mg - trace.tolerance_mg, trace.target_mg + trace.tolerance_mg,
                            color=colour, alpha=0.12)
        ax.hlines(trace.target_mg, start, end, colors=colour, lw=1, ls="--")
        ax.plot(ts, ms, "o-", ms=3, lw=1.2, color=colour,
                label=f"vial {trace.vial + 1}: target {trace.target_mg:g} mg")
