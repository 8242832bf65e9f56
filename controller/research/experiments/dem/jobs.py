"""Concrete DEM jobs (heap test, scoop + tilt/shake episode): their inputs, and what a record keeps.

Inputs are read, not hard-coded: powders from the material library (Table 1's angle of repose, and
a typical public bulk density: the paper does not give one), container and point A from the lab
file; the fallbacks below name their source.
"""

from __future__ import annotations

import hashlib
import importlib
import math
import random
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from powderbot.controller.research.experiments.dem import mesh, paths, runner, templates

# Fallback when the material library cannot be imported: paper Table 1 (angle of repose) and the
# typical bulk densities of shared/reference/powder-physics.md, as in the library itself.
_FALLBACK_POWDERS: dict[str, tuple[float, float]] = {
    "SiO2": (27.69, 1.60), "sugar": (30.93, 0.84), "NaCl": (35.8, 1.30), "semolina": (40.91, 0.68),
    "NaHCO3": (43.14, 0.78), "pectin": (46.35, 0.60), "flour": (51.21, 0.585),
}

V_MAX_M_S = 0.1  # peak TCP speed of the stroke (assumption: the paper gives no stroke duration)


def powders() -> dict[str, tuple[float, float]]:
    """name -> (angle of repose deg, bulk density g/cm³) from the material library."""
    for module in ("powderbot.drivers.lab.materials", "powderbot.controller.materials"):
        try:
            lib = importlib.import_module(module).builtin_library()
            return {m.name: (m.angle_of_repose_deg, m.bulk_density_g_per_cm3) for m in lib.materials}
        except (ImportError, AttributeError):
            continue
    return dict(_FALLBACK_POWDERS)


def lab_geometry() -> paths.ScoopGeometry:
    """Container, fill height and point A from the simulated lab file; dataclass defaults otherwise."""
    import powderbot.controller as ctl

    root = Path(ctl.__file__).parent
    for rel in ("lab/data/sim_lab.toml", "data/sim_lab.toml"):
        f = root / rel
        if f.exists():
            cfg = tomllib.loads(f.read_text())
            c, sim, loc = cfg["container"], cfg.get("sim", {}), cfg["locations"]
            fill = float(sim.get("fill_height_mm", 17.0))
            above = loc["scoop_start"]["z_m"] * 1000.0 - c["bottom_z_m"] * 1000.0 - fill
            return paths.ScoopGeometry(inner_radius_mm=c["inner_radius_mm"], depth_mm=c["depth_mm"],
                                       fill_height_mm=fill, start_above_surface_mm=round(above, 6),
                                       n_waypoints=int(cfg.get("scoop", {}).get("waypoints", 100)))
    return paths.ScoopGeometry()


@dataclass(frozen=True)
class ScoopSpec:
    powder: str
    pitch_deg: float
    depth_mm: float
    length_mm: float
    seed: int
    episode: bool = True  # follow the scoop with a tilt/shake episode on what it carried

    def key(self) -> str:
        return f"scoop|{self.powder}|p{self.pitch_deg:g}|d{self.depth_mm:g}|l{self.length_mm:g}|s{self.seed}"


def episode_actions(key: str, n: int = 10) -> list[templates.DispenseAction]:
    """Policy-like random actions (method-details.md): incline 1–3° forward, shake 0–15.4 mm
    (moves under 0.9 mm skipped), seeded by the run key so a rerun is identical."""
    rng = random.Random(int(hashlib.sha256(key.encode()).hexdigest()[:12], 16))
    acts = []
    for _ in range(n):
        shake = rng.uniform(0.0, 1000.0 / 65.0)
        acts.append(templates.DispenseAction(round(rng.uniform(1.0, 3.0), 3), round(shake, 3) if shake >= 0.9 else 0.0))
    return acts


def bed_setup(geom: paths.ScoopGeometry, half_width_mm: float | None = None) -> templates.BedSetup:
    """The container strip; a narrower `half_width_mm` is the resolution study's local bed (fewer spheres)."""
    bed = templates.BedSetup(inner_radius_m=geom.inner_radius_mm / 1000.0, fill_height_m=geom.fill_height_mm / 1000.0)
    if half_width_mm is None:
        return bed
    spoon_half = mesh.SpatulaDims().outer_width_mm / 2.0
    if not spoon_half < half_width_mm <= geom.inner_radius_mm:
        raise ValueError(f"bed half-width {half_width_mm} mm must lie between the spatula's half-width "
                         f"({spoon_half} mm) and the container radius ({geom.inner_radius_mm} mm)")
    from dataclasses import replace

    return replace(bed, half_width_m=half_width_mm / 1000.0)


def build_scoop(spec: ScoopSpec, p: templates.DemParams, geom: paths.ScoopGeometry,
                bed_half_width_mm: float | None = None) -> tuple[runner.JobFiles, dict[str, object]]:
    """Input text + spatula STL, and what the reducer needs to know (poses, schedule)."""
    bed = bed_setup(geom, bed_half_width_mm)
    pose0, stroke, lift, _ = paths.scoop_segments(geom, spec.pitch_deg, spec.depth_mm, spec.length_mm, V_MAX_M_S)
    # The spatula is clear of the bed after the first lift step at any pitch (lowest point > 20 mm).
    actions = episode_actions(spec.key()) if spec.episode else None
    text, lift_pose, schedule = templates.scoop_input(p, spec.seed, bed, pose0, stroke, lift, clear_bed_after=2,
                                                      actions=actions)
    stl = mesh.to_ascii_stl(mesh.transform(mesh.spatula_triangles(), pose0.pitch_deg, pose0.position()))
    meta = {"lift_pose": lift_pose, "schedule": schedule, "bed": bed, "dt_s": p.dt_s,
            "actions": [a.__dict__ for a in actions] if actions else []}
    return runner.JobFiles(text, {"spoon.stl": stl}), meta


def in_bowl(atoms: dict[str, np.ndarray], tcp: tuple[float, float, float]) -> np.ndarray:
    """Spheres whose centre is over the bowl's outline, above its cavity floor (the lift pose is level).
    Spheres stuck to the outside of the bowl lie outside the outline or below the floor, so they
    are not counted (dem.md: 'scooped' = what is inside the bowl after the lift)."""
    d = mesh.SpatulaDims()
    a, b = d.outer_length_mm / 2000.0, d.outer_width_mm / 2000.0
    fx = ((atoms["x"] - tcp[0]) / a) ** 2 + ((atoms["y"] - tcp[1]) / b) ** 2
    dz = atoms["z"] - tcp[2] - d.outer_depth_mm / 1000.0  # height above the rim (the TCP is the bowl's bottom)
    inside: np.ndarray = (fx <= 1.0) & (dz > -d.cavity_depth_mm / 1000.0) & (dz < 0.015)  # numpy types `&` Any
    return inside


def reduce_scoop(workdir: Path, meta: dict[str, object]) -> dict[str, object]:
    """Bed bulk density, scooped mass and the episode's released mass per action and over time."""
    bed: templates.BedSetup = meta["bed"]  # type: ignore[assignment]
    pose = meta["lift_pose"]
    tcp = (pose.x_m, pose.y_m, pose.z_m)  # type: ignore[attr-defined]
    b = runner.last_frame(workdir / "bed.dump")
    below = b["z"] < bed.fill_height_m
    bulk = float(b["mass"][below].sum() / (bed.strip_area_m2() * bed.fill_height_m)) / 1000.0  # g/cm³
    lift = runner.last_frame(workdir / "lift.dump")
    m = in_bowl(lift, tcp)
    out: dict[str, object] = {
        "n_particles": int(len(b["x"])), "bed_bulk_density_g_cm3": round(bulk, 4),
        "scooped_mg": round(float(lift["mass"][m].sum()) * 1e6, 3), "scooped_spheres": int(m.sum()),
        "lift_tcp_m": [round(v, 6) for v in tcp],
    }
    disp = workdir / "dispense.dump"
    if disp.exists():
        out.update(_reduce_episode(runner.read_dump_frames(disp), tcp, meta))
    return out


def _reduce_episode(frames: list[tuple[int, dict[str, np.ndarray]]], tcp: tuple[float, float, float],
                    meta: dict[str, object]) -> dict[str, object]:
    """On-spoon mass = spheres less than 12 mm below the TCP; released = its drop per action."""
    dt = float(meta["dt_s"])  # type: ignore[arg-type]
    sched: list[dict[str, float]] = meta["schedule"]  # type: ignore[assignment]
    steps = np.array([f[0] for f in frames])
    on = np.array([float(f[1]["mass"][f[1]["z"] > tcp[2] - 0.012].sum()) * 1e6 if len(f[1].get("z", [])) else 0.0
                   for f in frames])

    def at(step: float) -> float:
        i = int(np.searchsorted(steps, step, side="right")) - 1
        return float(on[max(0, i)])

    per_action = []
    for s in sched[1:]:
        per_action.append({"pitch_deg": round(s["pitch_deg"], 3), "shake_mm": s["shake_mm"],
                           "released_mg": round(at(s["start_step"]) - at(s["end_step"]), 3)})
    drops = -np.diff(on)
    events = [[round(float((steps[i + 1] - sched[0]["start_step"]) * dt), 3), round(float(d), 3)]
              for i, d in enumerate(drops) if abs(d) > 1e-6]
    return {"carried_mg": round(at(sched[0]["start_step"]), 3), "actions": per_action,
            "release_events_s_mg": events}


HEAP = templates.HeapSetup()


def heap_job(p: templates.DemParams, seed: int, setup: templates.HeapSetup = HEAP) -> runner.JobFiles:
    tube = mesh.tube_triangles(setup.tube_radius_m, 0.0005, setup.fill_height_m + 0.012)
    return runner.JobFiles(templates.heap_input(p, seed, setup), {"tube.stl": mesh.to_ascii_stl(tube, "tube")})


def reduce_heap(workdir: Path, setup: templates.HeapSetup = HEAP) -> dict[str, object]:
    filled = runner.last_frame(workdir / "filled.dump")
    heap = runner.last_frame(workdir / "heap.dump")
    phi = runner.packing_fraction(filled, setup.tube_radius_m, 0.6 * setup.fill_height_m)
    height_mm = float((heap["z"] + heap["radius"]).max()) * 1e3
    out: dict[str, object] = {"packing_fraction": round(phi, 4), "n_particles": int(len(filled["x"])),
                              "heap_height_mm": round(height_mm, 2)}
    if height_mm > 0.8 * setup.fill_height_m * 1e3:
        # The column did not collapse (a cohesive column stands): the angle is 90° at the least.
        out.update(angle_deg=90.0, standing_column=True)
    else:
        out.update(angle_deg=round(runner.heap_angle_deg(heap), 3), standing_column=False)
    return out


def density_for(bulk_g_cm3: float, packing: float) -> float:
    """Particle density (kg/m³) that gives the target bulk density at the measured packing."""
    return bulk_g_cm3 * 1000.0 / packing


def stroke_duration_s(spec: ScoopSpec, geom: paths.ScoopGeometry) -> float:
    _, stroke, lift, _ = paths.scoop_segments(geom, spec.pitch_deg, spec.depth_mm, spec.length_mm, V_MAX_M_S)
    return math.fsum(s.duration_s for s in stroke + lift)


def bed_job(p: templates.DemParams, seed: int, geom: paths.ScoopGeometry) -> runner.JobFiles:
    """The scoop's bed alone: its packing sets the particle density for the library's bulk density."""
    bed = bed_setup(geom)
    return runner.JobFiles(templates.header(p, bed.domain) + templates.bed_input(p, seed, bed))


def reduce_bed(workdir: Path, geom: paths.ScoopGeometry) -> dict[str, object]:
    bed = bed_setup(geom)
    b = runner.last_frame(workdir / "bed.dump")
    below = b["z"] < bed.fill_height_m
    solid = float((4.0 / 3.0 * np.pi * b["radius"][below] ** 3).sum())
    return {"packing_fraction": round(solid / (bed.strip_area_m2() * bed.fill_height_m), 4),
            "n_particles": int(len(b["x"]))}


POUR = templates.PourSetup()


def pour_job(p: templates.DemParams, seed: int, setup: templates.PourSetup = POUR) -> runner.JobFiles:
    disk = mesh.disk_triangles(setup.base_radius_m, setup.base_z_m)
    return runner.JobFiles(templates.pour_input(p, seed, setup), {"base.stl": mesh.to_ascii_stl(disk, "base")})


def reduce_pour(workdir: Path, setup: templates.PourSetup = POUR) -> dict[str, object]:
    """Cone on the fixed base: flank angle (sector median) of the spheres above the base, and
    the fixed-base angle atan(h / R) from the cone's height."""
    a = runner.last_frame(workdir / "pour.dump")
    on = (a["z"] > setup.base_z_m) & (np.hypot(a["x"], a["y"]) < setup.base_radius_m + 0.001)
    cone = {k: v[on] for k, v in a.items()}
    cone["z"] = cone["z"] - setup.base_z_m
    r = np.hypot(cone["x"], cone["y"])
    top = cone["z"] + cone["radius"]
    h = float(np.median(np.sort(top[r < 0.003])[-3:])) if (r < 0.003).sum() >= 3 else float(top.max())
    out: dict[str, object] = {"n_on_base": int(on.sum()), "cone_height_mm": round(h * 1e3, 2),
                              "fixed_base_angle_deg": round(math.degrees(math.atan(h / setup.base_radius_m)), 3)}
    try:
        out["angle_deg"] = round(runner.heap_angle_deg(cone), 3)
    except ValueError:
        out["angle_deg"] = out["fixed_base_angle_deg"]
    return out
