"""DEM scoop records against the reduced-order scoop model: the residual tables of docs/simulation.md.

One of the model's laws is fitted to these records (`physics.PITCH_SHEDDING_*`, every powder's
pitch grid relative to its own 20° load); the model's level is bounded by the spatula's geometry,
not fitted (the coarse DEM's level is a coarse-graining artefact; `powderbot sim dem resolution`).
The tables show what is left, per powder and setting and per powder and factor. The relative
trends (`relative_trends`) are what the tests compare, within bounds set by the DEM's own seed
scatter and resolution error, never by the residual.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from powderbot.controller.research.experiments.dem import CENTRE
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


def pitch_grid(rows: list[Residual], powder: str) -> list[Residual]:
    """The powder's pitch factor (D = 15, L = 25 mm), the one every seed of the sweep has covered."""
    return [r for r in rows if r.powder == powder and _on_factor(r, "pitch")]


def fit_pitch_shedding(rows: list[Residual]) -> tuple[float, float]:
    """(σ at AoR 0, drop per degree of AoR) of `physics.pitch_shedding_per_deg`: per powder, the DEM's
    least-squares loss per degree above 20° relative to its 20° intercept; then a line over AoR."""
    lib = builtin_library()
    aors, rel = [], []
    for powder in sorted({r.powder for r in rows}):
        grid = pitch_grid(rows, powder)
        if len({r.pitch_deg for r in grid}) < 2:
            continue
        xs, ys = [r.pitch_deg - physics.PITCH_SHEDDING_FROM_DEG for r in grid], [r.dem_mg for r in grid]
        slope = _slope(xs, ys)
        intercept = statistics.fmean(ys) - slope * statistics.fmean(xs)
        aors.append(lib.get(powder).angle_of_repose_deg)
        rel.append(-slope / intercept)
    drop = -_slope(aors, rel)
    return statistics.fmean(rel) + drop * statistics.fmean(aors), drop


FACTORS = ("pitch", "depth", "length")


@dataclass(frozen=True)
class FactorSummary:
    """One powder along one factor of the one-factor grid (the centre belongs to every factor)."""

    powder: str
    factor: str
    settings: int
    mean_residual_pct: float  # mean of (model − DEM) / DEM
    max_abs_residual_pct: float
    dem_slope: float  # least-squares mg per unit of the factor (° or mm); nan with fewer than 2 levels
    model_slope: float


def _level(r: Residual, factor: str) -> float:
    return {"pitch": r.pitch_deg, "depth": r.depth_mm, "length": r.length_mm}[factor]


def _on_factor(r: Residual, factor: str) -> bool:
    others = [(v, c) for f, v, c in zip(FACTORS, (r.pitch_deg, r.depth_mm, r.length_mm), CENTRE, strict=True)
              if f != factor]
    return all(abs(v - c) < 1e-9 for v, c in others)


def _slope(xs: list[float], ys: list[float]) -> float:
    if len(set(xs)) < 2:
        return float("nan")
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sum((x - mx) ** 2 for x in xs)


def by_factor(rows: list[Residual]) -> list[FactorSummary]:
    """Per powder and factor: the residual in % of the DEM mass and both slopes along the factor."""
    out = []
    for powder in sorted({r.powder for r in rows}):
        for factor in FACTORS:
            sel = [r for r in rows if r.powder == powder and _on_factor(r, factor)]
            if not sel:
                continue
            pct = [100.0 * r.residual_mg / r.dem_mg for r in sel]
            xs = [_level(r, factor) for r in sel]
            out.append(FactorSummary(powder, factor, len(sel), statistics.fmean(pct), max(abs(v) for v in pct),
                                     _slope(xs, [r.dem_mg for r in sel]), _slope(xs, [r.model_mg for r in sel])))
    return out


def _slope_text(v: float, factor: str) -> str:
    return "–" if math.isnan(v) else f"{v:+.2f} {'mg/°' if factor == 'pitch' else 'mg/mm'}"


def factor_markdown(rows: list[FactorSummary]) -> str:
    lines = [
        "| powder | factor | settings | mean (model − DEM)/DEM | max abs | DEM slope | model slope |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r.powder} | {r.factor} | {r.settings} | {r.mean_residual_pct:+.0f} % "
                     f"| {r.max_abs_residual_pct:.0f} % | {_slope_text(r.dem_slope, r.factor)} "
                     f"| {_slope_text(r.model_slope, r.factor)} |")
    return "\n".join(lines) + "\n"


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


EPISODE_VELOCITY = 0.25  # the DEM's tilt/shake speeds are the authors' default profile's (templates.DispenseSetup)


@dataclass(frozen=True)
class ReleaseResidual:
    """One powder's tilt/shake episodes: the share of the scooped load released, DEM against model."""

    powder: str
    episodes: int
    load_mg: float  # mean scooped mass the episodes started from
    final_pitch_deg: float
    dem_released_pct: float
    model_released_pct: float


def model_release_mg(powder: str, load_mg: float, actions: list[dict[str, float]], seeds: int = 20) -> float:
    """Mean mass the reduced-order dispensing model releases for the DEM's own action sequence,
    starting from the DEM's scooped mass at the episode's start pitch (10°)."""
    material = builtin_library().get(powder)
    out = []
    for seed in range(seeds):
        model = physics.DispenseModel(material, physics.SpoonLoad(load_mg / material.density_mg_per_mm3), 10.0,
                                      np.random.default_rng(seed))
        v = EPISODE_VELOCITY
        out.append(sum(model.tilt_to(a["pitch_deg"], v) + model.shake(a["shake_mm"], v) for a in actions))
    return statistics.fmean(out)


def release_residuals(scoop_jsonl: Path) -> list[ReleaseResidual]:
    """Per powder, over every successful scoop run that carried a tilt/shake episode."""
    per: dict[str, list[tuple[float, float, float, float]]] = {}
    for line in scoop_jsonl.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        res = rec.get("result") or {}
        acts = res.get("actions") or []
        if not rec.get("ok") or not acts or not res.get("scooped_mg"):
            continue
        load = float(res["scooped_mg"])
        dem = sum(float(a["released_mg"]) for a in acts)
        model = model_release_mg(rec["powder"], load, acts)
        row = (load, 100.0 * dem / load, 100.0 * model / load, float(acts[-1]["pitch_deg"]))
        per.setdefault(rec["powder"], []).append(row)
    return [ReleaseResidual(p, len(v), statistics.fmean(x[0] for x in v), statistics.fmean(x[3] for x in v),
                            statistics.fmean(x[1] for x in v), statistics.fmean(x[2] for x in v))
            for p, v in sorted(per.items())]


def release_markdown(rows: list[ReleaseResidual]) -> str:
    lines = ["| powder | episodes | load mg | final pitch | DEM released | model released |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.powder} | {r.episodes} | {r.load_mg:.0f} | {r.final_pitch_deg:.0f}° "
                     f"| {r.dem_released_pct:.0f} % | {r.model_released_pct:.0f} % |")
    return "\n".join(lines) + "\n"


# --- the stated bounds: what the tests allow, and why (decided before the data) ----------------------
SEED_SCATTER_K = 3.0  # a model trend may sit 3 standard errors of the DEM's mean away (seed scatter)
TABLE1_TOLERANCE_DEG = 2.0  # a DEM powder is ground truth only if its heap angle is within ±2° of Table 1


@dataclass(frozen=True)
class TrendResidual:
    """One powder at one level of a factor, relative to its own grid centre (or 20° for pitch)."""

    powder: str
    factor: str
    level: float
    dem_ratio: float  # DEM mean at this level / DEM mean at the reference level
    dem_se: float  # standard error of that ratio from the DEM's seed scatter
    model_ratio: float
    allowed: float  # SEED_SCATTER_K · se + resolution error · ratio

    @property
    def ok(self) -> bool:
        return abs(self.model_ratio - self.dem_ratio) <= self.allowed


def pooled_relative_sd(rows: list[Residual], powder: str) -> float:
    """The powder's seed-to-seed scatter: root mean square of sd / mean over its settings with ≥ 2 seeds."""
    rel = [r.dem_sd_mg / r.dem_mg for r in rows if r.powder == powder and r.runs > 1 and r.dem_mg > 0]
    if not rel:
        raise ValueError(f"no setting of {powder!r} has two DEM seeds: its scatter is unknown")
    return math.sqrt(statistics.fmean(v * v for v in rel))


def resolution_error(resolution_jsonl: Path, coarse_mg: float) -> float:
    """|finest / coarse − 1| of the centre scoop: how far the 1× DEM's masses may be from resolved ones."""
    finest = finest_resolution_records(resolution_jsonl).get(CENTRE)
    if finest is None:
        raise ValueError(f"{resolution_jsonl}: no resolved centre scoop")
    return abs(finest[1] / coarse_mg - 1.0)


@dataclass(frozen=True)
class ResolvedRecord:
    """One setting's scoop at the finest radius scale run for it (`powderbot sim dem resolution`)."""

    setting: tuple[float, float, float]  # (θ °, D mm, L mm)
    scale: float
    bed_half_width_mm: float
    mg: float
    spheres: int  # spheres scooped into the bowl
    bed_bulk_g_cm3: float  # the DEM bed's own bulk density


def resolved_records(resolution_jsonl: Path, powder: str = "SiO2") -> dict[tuple[float, float, float], ResolvedRecord]:
    """The finest successful record of `powder` per setting, with its bed and sphere count."""
    out: dict[tuple[float, float, float], ResolvedRecord] = {}
    for line in resolution_jsonl.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not rec.get("ok") or rec.get("kind", "scoop") != "scoop" or rec.get("powder", "SiO2") != powder:
            continue  # failed runs, heap tests (`--heap`) and other powders
        s, res = rec["settings"], rec["result"]
        key = (float(s["pitch_deg"]), float(s["depth_mm"]), float(s["length_mm"]))
        r = ResolvedRecord(key, float(s["radius_scale"]), float(s.get("bed_half_width_mm", 6.5)),
                           float(res["scooped_mg"]), int(res["scooped_spheres"]), float(res["bed_bulk_density_g_cm3"]))
        if key not in out or r.scale < out[key].scale:
            out[key] = r
    return out


def finest_resolution_records(resolution_jsonl: Path) -> dict[tuple[float, float, float], tuple[float, float, float]]:
    """(θ, D, L) -> (radius scale, scooped mg, bed bulk g/cm³) of SiO₂'s finest successful record per setting."""
    return {k: (r.scale, r.mg, r.bed_bulk_g_cm3) for k, r in resolved_records(resolution_jsonl).items()}


def coarse_bowl_spheres(scoop_jsonl: Path, powder: str = "SiO2") -> float:
    """Mean spheres scooped into the bowl by the 1× sweep's runs of `powder`: the count its scatter goes with."""
    counts = []
    for line in scoop_jsonl.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("ok") and rec.get("powder") == powder and "scooped_spheres" in rec.get("result", {}):
            counts.append(int(rec["result"]["scooped_spheres"]))
    if not counts:
        raise ValueError(f"{scoop_jsonl}: no scoop of {powder!r} with a sphere count")
    return statistics.fmean(counts)


def resolved_trends(
    resolved: dict[tuple[float, float, float], ResolvedRecord], coarse_relative_sd: float, coarse_spheres: float,
    powder: str = "SiO2",
) -> list[TrendResidual]:
    """Each resolved grid end relative to the resolved centre (same radius scale and bed), against the model.

    Bound, from the physics of the count and not from the residual: a scoop's seed-to-seed scatter is
    counting noise, so a record of n spheres scatters by the 1× sweep's relative sd × √(n_1× / n);
    the ratio of two records by the root sum of squares, and the model may sit SEED_SCATTER_K of it
    away. No resolution-error term: both records are at the finest scale run.
    """
    centre = resolved.get(CENTRE)
    if centre is None:
        raise ValueError("no resolved centre scoop")
    out = []
    for key, r in resolved.items():
        if key == CENTRE or (r.scale, r.bed_half_width_mm) != (centre.scale, centre.bed_half_width_mm):
            continue
        moved = [i for i in range(3) if key[i] != CENTRE[i]]
        if len(moved) != 1:
            continue  # not a one-factor end of the grid
        factor = FACTORS[moved[0]]
        ratio = r.mg / centre.mg
        sd_r = coarse_relative_sd * math.sqrt(coarse_spheres / r.spheres)
        sd_c = coarse_relative_sd * math.sqrt(coarse_spheres / centre.spheres)
        se = ratio * math.hypot(sd_r, sd_c)
        model = model_mass_mg(powder, *key) / model_mass_mg(powder, *CENTRE)
        out.append(TrendResidual(powder, factor, key[moved[0]], ratio, se, model, SEED_SCATTER_K * se))
    return sorted(out, key=lambda t: (FACTORS.index(t.factor), t.level))


def relative_trends(rows: list[Residual], resolution_err: float) -> list[TrendResidual]:
    """Pitch relative to 20°, depth relative to D 15 mm: DEM against model, with the allowed gap."""
    out = []
    for powder in sorted({r.powder for r in rows}):
        s_rel = pooled_relative_sd(rows, powder)
        for factor, ref in (("pitch", 20.0), ("depth", CENTRE[1])):
            sel = {_level(r, factor): r for r in rows if r.powder == powder and _on_factor(r, factor)}
            if ref not in sel:
                continue
            base = sel[ref]
            for level, r in sorted(sel.items()):
                if level == ref:
                    continue
                ratio = r.dem_mg / base.dem_mg
                se = ratio * s_rel * math.sqrt(1.0 / r.runs + 1.0 / base.runs)
                out.append(TrendResidual(powder, factor, level, ratio, se, r.model_mg / base.model_mg,
                                         SEED_SCATTER_K * se + resolution_err * ratio))
    return out


def trend_markdown(rows: list[TrendResidual]) -> str:
    lines = ["| powder | factor | level | DEM ratio | ± se | model ratio | allowed gap | within |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.powder} | {r.factor} | {r.level:g} | {r.dem_ratio:.2f} | {r.dem_se:.2f} "
                     f"| {r.model_ratio:.2f} | {r.allowed:.2f} | {'yes' if r.ok else 'no'} |")
    return "\n".join(lines) + "\n"
