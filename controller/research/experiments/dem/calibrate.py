"""Per-powder DEM calibration on physical measurements only: the heap (lifted-tube) test against
Table 1's angle of repose, and the packing against the bulk density (a typical public value from
the material library, not a measurement of the paper). Never on Figs. 3–5 or Tables 2–3.

Knobs and why: sliding friction is held at a typical value for angular grains (0.8) and varied only
for the sensitivity; rolling friction (a proxy for grain shape) sets the angle of free-flowing
powders; cohesion energy density (SJKR) is added only where rolling friction alone cannot reach the
angle. The angle does not pin all three, so the report gives the chosen set and dθ per knob step.
Particle density follows from the bulk density and the packing of the scoop's own bed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from powderbot.controller.research.experiments.dem import jobs, runner, sweep, templates

MU_S = 0.8
MU_S_SENS = (0.5, 1.0)  # sensitivity in sliding friction, at MU_R_GRID[1]
MU_R_GRID = (0.1, 0.3, 0.6, 1.0)
MU_R_COHESIVE = 0.3  # rolling friction kept for the cohesive powders
CED_GRID = (12000.0, 15000.0, 18000.0, 21000.0, 24000.0)  # J/m³ at REF_DENSITY
# (a first pass found heaps of ~32° at 12000 and standing columns from 24000 on: the cohesive
# collapse is abrupt, so the grid resolves that transition)
# With E ∝ ρ_p and cohesion ∝ ρ_p every force scales with the particle density, so angle and packing
# do not depend on it: one grid at a reference density serves every powder, and the cohesion is
# carried as energy density per kg/m³ of particle density.
REF_DENSITY = 2000.0


def heap_jobs_for(powder: str, p: templates.DemParams, seeds: tuple[int, ...], tag: str) -> list[sweep.Job]:
    out = []
    for s in seeds:
        key = (f"heap|{tag}|{powder}|mus{p.friction:g}|mur{p.rolling_friction:g}|ced{p.cohesion_j_m3:g}"
               f"|rho{p.particle_density_kg_m3:.6g}|s{s}")

        def build(p: templates.DemParams = p, s: int = s) -> tuple[runner.JobFiles, sweep.Reducer]:
            return jobs.heap_job(p, s), jobs.reduce_heap

        out.append(sweep.Job(key, "heap", powder, s, p, {"stage": tag}, build))
    return out


def stage1_jobs() -> list[sweep.Job]:
    """Cohesionless grid in rolling friction at μ_s = 0.8, plus μ_s sensitivity at the middle μ_r."""
    js = []
    for mur in MU_R_GRID:
        js += heap_jobs_for("any", templates.DemParams(REF_DENSITY, friction=MU_S, rolling_friction=mur), (0,), "grid")
    for mus in MU_S_SENS:
        js += heap_jobs_for("any", templates.DemParams(REF_DENSITY, friction=mus, rolling_friction=MU_R_GRID[1]),
                            (0,), "grid")
    return js


def _ok(recs: list[sweep.Record], **match: object) -> list[sweep.Record]:
    return [r for r in recs if r.get("ok") and all(r["settings"].get(k) == v if k == "stage" else
                                                   r["dem"].get(k) == v for k, v in match.items())]


def _interp(xs: list[float], ys: list[float], target: float) -> float:
    """x where the (monotone-ised) curve reaches target, clipped to the grid."""
    order = np.argsort(xs)
    x, y = np.array(xs)[order], np.maximum.accumulate(np.array(ys)[order])
    if target <= y[0]:
        return float(x[0])
    if target >= y[-1]:
        return float(x[-1])
    return float(np.interp(target, y + np.arange(len(y)) * 1e-9, x))


def cohesionless_curve(recs: list[sweep.Record]) -> tuple[list[float], list[float], list[float]]:
    g = [r for r in _ok(recs, stage="grid", friction=MU_S) if r["dem"]["cohesion_j_m3"] == 0.0]
    g.sort(key=lambda r: r["dem"]["rolling_friction"])
    return ([r["dem"]["rolling_friction"] for r in g], [r["result"]["angle_deg"] for r in g],
            [r["result"]["packing_fraction"] for r in g])


def stage2_jobs() -> list[sweep.Job]:
    """Cohesion grid (at the cohesive powders' rolling friction), shared by all powders."""
    js = []
    for c in CED_GRID:
        p = templates.DemParams(REF_DENSITY, friction=MU_S, rolling_friction=MU_R_COHESIVE, cohesion_j_m3=c)
        js += heap_jobs_for("any", p, (0,), "cohesion")
    return js


def choose(recs: list[sweep.Record]) -> dict[str, dict[str, object]]:
    """Chosen (μ_s, μ_r, cohesion per density) per powder from the grids, with local sensitivities.

    Rule: rolling friction alone where the cohesionless curve reaches the angle, otherwise
    μ_r = MU_R_COHESIVE and the cohesion that reaches it.
    """
    mur, ang, _ = cohesionless_curve(recs)
    reach = max(ang)
    sens_mus = [r for r in _ok(recs, stage="grid", rolling_friction=MU_R_GRID[1]) if r["dem"]["cohesion_j_m3"] == 0]
    by_mus = sorted((r["dem"]["friction"], r["result"]["angle_deg"]) for r in sens_mus)
    dth_dmus = (by_mus[-1][1] - by_mus[0][1]) / (by_mus[-1][0] - by_mus[0][0]) if len(by_mus) > 1 else float("nan")
    dth_dmur = float(np.polyfit(mur, ang, 1)[0]) if len(mur) > 1 else float("nan")
    c = sorted(_ok(recs, stage="cohesion"), key=lambda r: r["dem"]["cohesion_j_m3"])
    lc = [math.log(r["dem"]["cohesion_j_m3"]) for r in c]
    ac = [r["result"]["angle_deg"] for r in c]
    dth_dlnc = round(float(np.polyfit(lc, ac, 1)[0]), 2) if len(c) > 1 else None
    out: dict[str, dict[str, object]] = {}
    for name, (aor, bulk) in jobs.powders().items():
        entry: dict[str, object] = {"target_angle_deg": aor, "target_bulk_density_g_cm3": bulk, "friction": MU_S,
                                    "dtheta_dfriction_deg_per_unit": round(dth_dmus, 2),
                                    "dtheta_drolling_deg_per_unit": round(dth_dmur, 2),
                                    "dtheta_dlncohesion_deg": dth_dlnc}
        if aor <= reach or len(c) < 2:
            entry.update(rolling_friction=round(_interp(mur, ang, aor), 3), cohesion_per_density=0.0,
                         knob="rolling_friction")
        else:
            entry.update(rolling_friction=MU_R_COHESIVE, knob="cohesion",
                         cohesion_per_density=round(math.exp(_interp(lc, ac, aor)) / REF_DENSITY, 4))
        out[name] = entry
    return out


def ref_params(entry: dict[str, object]) -> templates.DemParams:
    """The chosen set at the reference density (heap and bed tests are density-invariant)."""
    return templates.DemParams(REF_DENSITY, friction=float(entry["friction"]),  # type: ignore[arg-type]
                               rolling_friction=float(entry["rolling_friction"]),  # type: ignore[arg-type]
                               cohesion_j_m3=round(float(entry["cohesion_per_density"]) * REF_DENSITY, 1))  # type: ignore[arg-type]


def params_of(entry: dict[str, object]) -> templates.DemParams:
    """DemParams at the powder's particle density (cohesion scaled with it)."""
    rho = float(entry["particle_density_kg_m3"])  # type: ignore[arg-type]
    r = ref_params(entry)
    return templates.DemParams(rho, friction=r.friction, rolling_friction=r.rolling_friction,
                               cohesion_j_m3=round(float(entry["cohesion_per_density"]) * rho, 1))  # type: ignore[arg-type]


def bed_jobs(chosen: dict[str, dict[str, object]], seed: int = 0) -> list[sweep.Job]:
    geom = jobs.lab_geometry()
    js = []
    for name, entry in chosen.items():
        p = ref_params(entry)

        def build(p: templates.DemParams = p) -> tuple[runner.JobFiles, sweep.Reducer]:
            return jobs.bed_job(p, seed, geom), lambda d: jobs.reduce_bed(d, geom)

        key = f"bed|{name}|mur{p.rolling_friction:g}|ced{p.cohesion_j_m3:g}|s{seed}"
        js.append(sweep.Job(key, "bed", name, seed, p, {"stage": "bed"}, build))
    return js


def with_density(chosen: dict[str, dict[str, object]], recs: list[sweep.Record]) -> dict[str, dict[str, object]]:
    """ρ_p = ρ_bulk / φ_bed, φ_bed measured in the scoop's own bed with the chosen set."""
    for name, entry in chosen.items():
        p = ref_params(entry)
        b = [r for r in _ok(recs, stage="bed") if r["powder"] == name
             and math.isclose(r["dem"]["rolling_friction"], p.rolling_friction)
             and math.isclose(r["dem"]["cohesion_j_m3"], p.cohesion_j_m3)]
        phi = b[-1]["result"]["packing_fraction"] if b else 0.58
        entry["bed_packing_fraction"] = phi
        entry["particle_density_kg_m3"] = round(float(entry["target_bulk_density_g_cm3"]) * 1000.0 / phi, 1)  # type: ignore[arg-type]
    return chosen


VERIFY_SEEDS = (1,)  # a bed packing the grids did not use (more seeds when CPU allows)


def verify_jobs(chosen: dict[str, dict[str, object]], seeds: tuple[int, ...] = VERIFY_SEEDS) -> list[sweep.Job]:
    js = []
    for name, entry in chosen.items():
        js += heap_jobs_for(name, params_of(entry), seeds, "verify")
    return js


def summarise(chosen: dict[str, dict[str, object]], recs: list[sweep.Record]) -> dict[str, dict[str, object]]:
    """Add the verification runs' achieved angle (mean, sd over seeds) and the heap-tube bulk density."""
    for name, entry in chosen.items():
        p = params_of(entry)
        v = [r for r in _ok(recs, stage="verify") if r["powder"] == name
             and math.isclose(r["dem"]["particle_density_kg_m3"], p.particle_density_kg_m3)
             and math.isclose(r["dem"]["rolling_friction"], p.rolling_friction)
             and math.isclose(r["dem"]["cohesion_j_m3"], p.cohesion_j_m3)]
        if v:
            a = [r["result"]["angle_deg"] for r in v]
            b = [r["result"]["packing_fraction"] * p.particle_density_kg_m3 / 1000.0 for r in v]
            entry.update(achieved_angle_deg=round(float(np.mean(a)), 2),
                         achieved_angle_sd_deg=round(float(np.std(a)), 2),
                         tube_bulk_density_g_cm3=round(float(np.mean(b)), 3), verify_runs=len(v))
        entry["achieved_bed_bulk_density_g_cm3"] = round(
            float(entry["bed_packing_fraction"]) * p.particle_density_kg_m3 / 1000.0, 3)  # type: ignore[arg-type]
        entry["dem"] = p.to_dict()
    return chosen


def _current(path: Path, job_list: list[sweep.Job]) -> list[sweep.Record]:
    """Records of exactly these jobs (same key and input hash): stale runs never enter a choice."""
    want = {(j.key, j.sha256()) for j in job_list}
    return [r for r in sweep.read_records(path) if (r.get("key"), r.get("input_sha256")) in want]


def calibrate(
    data_dir: Path, workers: int = 2, timeout_s: float = 300.0, progress: bool = True
) -> dict[str, dict[str, object]]:
    """Run (or resume) the grids, the bed packing and the verification; write calibration.json."""
    heap = data_dir / "heap.jsonl"
    grid = stage1_jobs() + stage2_jobs()
    sweep.run_sweep(grid, heap, workers=workers, timeout_s=timeout_s, progress=progress)
    chosen = choose(_current(heap, grid))
    beds = bed_jobs(chosen)
    sweep.run_sweep(beds, heap, workers=workers, timeout_s=timeout_s, progress=progress)
    chosen = with_density(chosen, _current(heap, beds))
    out = data_dir / "calibration.json"
    out.write_text(json.dumps(summarise(chosen, []), indent=1, sort_keys=True) + "\n")  # usable before verify
    ver = verify_jobs(chosen)
    sweep.run_sweep(ver, heap, workers=workers, timeout_s=timeout_s, progress=progress)
    result = summarise(chosen, _current(heap, ver))
    out.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    return result


def load_calibration(data_dir: Path) -> dict[str, templates.DemParams]:
    data = json.loads((data_dir / "calibration.json").read_text())
    return {name: params_of(e) for name, e in data.items()}
