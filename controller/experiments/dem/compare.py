"""DEM scoop records against the reduced-order scoop model: the residual table of docs/simulation.md.

The model is not fitted to these records (ADR 0010 says why); the table shows how far apart the two
are, per powder and setting, so the next refit starts from a measured gap.
"""

from __future__ import annotations

import csv
import math
import statistics
from dataclasses import dataclass
from pathlib import Path

from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import physics

SCOOP_START_ABOVE_SURFACE_MM = 3.0  # point A of eqn (1) sits 3 mm above the bed (as in the sim lab)


@dataclass(frozen=True)
class Residual:
    powder: str
    pitch_deg: float
    depth_mm: float
    length_mm: float
    runs: int
    dem_mg: float  # mean over the bed packings (seeds)
    dem_sd_mg: float
    model_mg: float  # the reduced-order model's mean scooped mass for the same stroke

    @property
    def residual_mg(self) -> float:
        return self.model_mg - self.dem_mg


def stroke_for(depth_mm: float, length_mm: float, pitch_deg: float) -> physics.StrokeGeometry:
    """The eqn (1) stroke relative to the surface: it dips D − 3 mm under it along a chord L·√(1 − 3/D)."""
    penetration = depth_mm - SCOOP_START_ABOVE_SURFACE_MM
    chord = length_mm * math.sqrt(max(0.0, 1.0 - SCOOP_START_ABOVE_SURFACE_MM / depth_mm))
    return physics.StrokeGeometry(pitch_deg, penetration, chord)


def model_mass_mg(powder: str, pitch_deg: float, depth_mm: float, length_mm: float) -> float:
    material = builtin_library().get(powder)
    volume = physics.expected_scoop_volume_mm3(material, stroke_for(depth_mm, length_mm, pitch_deg))
    return volume * physics.PACKING_MEAN * material.density_mg_per_mm3


def residuals(scoop_csv: Path) -> list[Residual]:
    """One row per (powder, θ, D, L) with at least one successful DEM run."""
    groups: dict[tuple[str, float, float, float], list[float]] = {}
    with scoop_csv.open() as fh:
        for row in csv.DictReader(fh):
            if row["ok"] != "True":
                continue
            key = (row["powder"], float(row["pitch_deg"]), float(row["depth_mm"]), float(row["length_mm"]))
            groups.setdefault(key, []).append(float(row["scooped_mg"]))
    out = []
    for (powder, pitch, depth, length), masses in sorted(groups.items()):
        sd = statistics.stdev(masses) if len(masses) > 1 else float("nan")
        out.append(
            Residual(powder, pitch, depth, length, len(masses), statistics.fmean(masses), sd,
                     model_mass_mg(powder, pitch, depth, length))
        )
    return out


def markdown(rows: list[Residual]) -> str:
    lines = [
        "| powder | θ (°) | D (mm) | L (mm) | DEM runs | DEM mg (mean ± sd) | model mg | model − DEM |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        sd = "" if math.isnan(r.dem_sd_mg) else f" ± {r.dem_sd_mg:.0f}"
        lines.append(
            f"| {r.powder} | {r.pitch_deg:g} | {r.depth_mm:g} | {r.length_mm:g} | {r.runs} | {r.dem_mg:.0f}{sd} "
            f"| {r.model_mg:.1f} | {r.residual_mg:+.0f} |"
        )
    return "\n".join(lines) + "\n"
