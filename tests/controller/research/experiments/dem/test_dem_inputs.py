"""The DEM pipeline without running a DEM: inputs as text, the spatula mesh, the stroke, the sweep's
skip/resume logic (fake runner) and the calibration choice. One opt-in smoke run needs LIGGGHTS
and POWDERBOT_RUN_DEM=1 (a few hundred spheres, seconds); CI never runs a sweep.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import powderbot.controller.research.experiments as _experiments
from tests import REPO

# An editable install built as a link tree may predate some of these modules; find them in the source.
_DEM = REPO / "controller" / "research" / "experiments" / "dem"
if str(_DEM.parent) not in _experiments.__path__:
    _experiments.__path__.append(str(_DEM.parent))
import powderbot.controller.research.experiments.dem as _dem  # noqa: E402

if str(_DEM) not in _dem.__path__:
    _dem.__path__.append(str(_DEM))

from powderbot.controller.motions import scoop_path  # noqa: E402
from powderbot.controller.research.experiments.dem import calibrate, cli, jobs, mesh, paths, runner, sweep, templates  # noqa: E402

P = templates.DemParams(particle_density_kg_m3=2500.0, friction=0.8, rolling_friction=0.3)
PC = templates.DemParams(particle_density_kg_m3=1000.0, rolling_friction=0.3, cohesion_j_m3=9000.0)
GEOM = paths.ScoopGeometry()


# ---------------------------------------------------------------- parameters and text


def test_timestep_is_within_a_quarter_of_the_rayleigh_time() -> None:
    for p in (P, PC):
        assert 0 < p.dt_s <= 0.25 * p.rayleigh_time_s()
        assert math.isclose(p.youngs_pa / p.particle_density_kg_m3, p.stiffness_per_density)


def test_contact_model_keyword_order_and_cohesion_only_when_asked() -> None:
    plain, coh = templates.header(P, templates.BedSetup().domain), templates.header(PC, templates.BedSetup().domain)
    assert "pair_style gran model hertz tangential history rolling_friction epsd2" in plain
    assert "cohesion" not in plain
    assert "pair_style gran model hertz tangential history cohesion sjkr rolling_friction epsd2" in coh
    assert "cohesionEnergyDensity" in coh
    assert f"timestep {P.dt_s:.6g}" in plain
    assert "soft_particles yes" in plain


def test_heap_tube_is_not_adhesive_but_the_powder_is() -> None:
    text = templates.heap_input(PC, 0)
    line = next(x for x in text.splitlines() if "cohesionEnergyDensity" in x)
    vals = [float(v) for v in line.split()[7:]]
    assert vals[0] == 9000.0 and vals[1] == 0.0  # powder–powder, powder–tube
    assert "move/mesh mesh tube linear 0.0 0.0" in text
    assert text.count("insert/pack") == 2


def test_seeds_change_the_bed_and_nothing_else() -> None:
    a, b = templates.heap_input(P, 0), templates.heap_input(P, 1)
    assert a != b

    def strip(t: str) -> str:
        return re.sub(r"\b\d{8,9}\b", "SEED", t)

    assert strip(a) == strip(b)


def _integrate_tcp(text: str, p: templates.DemParams) -> tuple[float, float, float]:
    """Sum v·n·dt over the translation runs of a generated input (rotations keep the TCP fixed)."""
    v = {"vx": 0.0, "vy": 0.0, "vz": 0.0}
    pos = [0.0, 0.0, 0.0]
    moving = False
    for line in text.splitlines():
        m = re.match(r"variable (v[xyz]) equal (\S+)$", line)
        if m:
            try:
                v[m.group(1)] = float(m.group(2))
            except ValueError:  # a shake: zero net displacement over a whole period
                v[m.group(1)] = 0.0
            continue
        if line.startswith("fix mv "):
            moving = True
        m = re.match(r"run (\d+)", line)
        if m and moving:
            n = int(m.group(1))
            for i, k in enumerate(("vx", "vy", "vz")):
                pos[i] += v[k] * n * p.dt_s
    return (pos[0], pos[1], pos[2])


def test_scoop_input_moves_the_spatula_exactly_along_eqn1_and_the_lift() -> None:
    pose0, stroke, lift, final = paths.scoop_segments(GEOM, 40.0, 15.0, 25.0, jobs.V_MAX_M_S)
    text, lift_pose, _ = templates.scoop_input(P, 0, jobs.bed_setup(GEOM), pose0, stroke, lift, clear_bed_after=2)
    d = _integrate_tcp(text, P)
    assert d == pytest.approx((final.x_m - pose0.x_m, 0.0, final.z_m - pose0.z_m), abs=1e-9)
    assert (lift_pose.x_m, lift_pose.z_m, lift_pose.pitch_deg) == pytest.approx((final.x_m, final.z_m, 0.0))
    assert "fix mv all move/mesh mesh spoon linear/variable v_vx v_vy v_vz" in text
    assert text.count("fix rot all move/mesh mesh spoon rotate") == 5  # the lift levels the blade in 5 steps
    assert "delete_atoms region bedzone" in text and "dump d_lift" in text


def test_stroke_comes_from_the_controllers_eqn1() -> None:
    a = GEOM.start_pose(30.0, 25.0)
    wps = scoop_path(a, 30.0, 15.0, 25.0, GEOM.n_waypoints)
    segs = paths.segments_from_waypoints(wps, a, 0.1)
    dx = sum(s.delta_m[0] for s in segs)
    zs = np.cumsum([s.delta_m[2] for s in segs]) + a.z_m
    assert dx == pytest.approx(0.025)
    assert zs.min() == pytest.approx(a.z_m - 0.015, abs=2e-5)  # z = A_z − 4D·t(1−t), deepest at t = ½
    assert a.z_m == pytest.approx((GEOM.fill_height_mm + GEOM.start_above_surface_mm) / 1000.0)
    assert a.x_m == pytest.approx(-0.0125)  # stroke centred on the container axis


def test_episode_input_tilts_shakes_and_records() -> None:
    pose0, stroke, lift, _ = paths.scoop_segments(GEOM, 40.0, 15.0, 25.0, jobs.V_MAX_M_S)
    acts = [templates.DispenseAction(2.0, 5.0), templates.DispenseAction(3.0, 0.0)]
    text, _, sched = templates.scoop_input(P, 0, jobs.bed_setup(GEOM), pose0, stroke, lift, 2, actions=acts)
    assert "delete_atoms group strays" in text and "dump ddisp" in text
    assert [s["pitch_deg"] for s in sched] == pytest.approx([10.0, 12.0, 15.0])
    assert sched[1]["end_step"] > sched[1]["start_step"]
    assert text.count("*sin(") == 2  # one shake: vx and vz along the tilted tool axis


def test_episode_actions_are_policy_like_and_reproducible() -> None:
    a, b = jobs.episode_actions("k"), jobs.episode_actions("k")
    assert a == b and len(a) == 10
    assert all(1.0 <= x.dpitch_deg <= 3.0 and (x.shake_mm == 0.0 or 0.9 <= x.shake_mm <= 1000 / 65) for x in a)


def test_powders_and_lab_geometry_are_read_not_invented() -> None:
    pw = jobs.powders()
    assert len(pw) == 7 and pw["flour"][0] == pytest.approx(51.21) and pw["SiO2"][0] == pytest.approx(27.69)
    g = jobs.lab_geometry()
    assert (g.inner_radius_mm, g.fill_height_mm, g.start_above_surface_mm) == pytest.approx((23.0, 17.0, 3.0))


def test_fig3_grid_is_the_papers_one_factor_grid() -> None:
    s = cli.fig3_settings()
    assert len(s) == 13 and s[0] == (20.0, 15.0, 25.0)
    assert {x[0] for x in s} == {20.0, 30.0, 40.0, 50.0, 60.0}
    assert {x[1] for x in s} == {13.0, 14.0, 15.0, 16.0, 17.0}
    assert {x[2] for x in s} == {21.0, 23.0, 25.0, 27.0, 29.0}


def test_resolution_jobs_scale_every_radius_and_only_the_radius() -> None:
    data = Path(_dem.__file__).resolve().parents[4] / "drivers" / "sim" / "dem_data"
    base = calibrate.load_calibration(data)["SiO2"]
    jobs_ = cli.resolution_jobs(data, (0.7, 0.5), ["SiO2"])
    assert [j.key for j in jobs_] == ["scoop|SiO2|p40|d15|l25|s0|r0.7", "scoop|SiO2|p40|d15|l25|s0|r0.5"]
    for job, scale in zip(jobs_, (0.7, 0.5), strict=True):
        assert job.params.radii_mm == pytest.approx([r * scale for r in base.radii_mm])
        assert job.params.rolling_friction == base.rolling_friction and job.params.cohesion_j_m3 == base.cohesion_j_m3
        assert job.settings["radius_scale"] == scale and job.settings["episode_actions"] == []
    assert jobs_[0].sha256() != jobs_[1].sha256()
    with pytest.raises(SystemExit, match="no calibration for powder 'talc'"):
        cli.resolution_jobs(data, (0.5,), ["talc"])


def test_resolution_jobs_run_the_chosen_grid_settings() -> None:
    data = Path(_dem.__file__).resolve().parents[4] / "drivers" / "sim" / "dem_data"
    jobs_ = cli.resolution_jobs(data, (0.35,), ["SiO2"], settings=((20.0, 15.0, 25.0), (40.0, 13.0, 25.0)))
    assert [j.key for j in jobs_] == ["scoop|SiO2|p20|d15|l25|s0|r0.35", "scoop|SiO2|p40|d13|l25|s0|r0.35"]
    assert [(j.settings["pitch_deg"], j.settings["depth_mm"]) for j in jobs_] == [(20.0, 15.0), (40.0, 13.0)]
    assert cli.parse_setting("60,15,25") == (60.0, 15.0, 25.0)
    for bad in ("40,15", "40,x,25", "95,15,25"):
        with pytest.raises(argparse.ArgumentTypeError):
            cli.parse_setting(bad)


def test_heap_resolution_jobs_run_the_calibrated_heap_test_with_scaled_spheres(tmp_path: Path) -> None:
    data = Path(_dem.__file__).resolve().parents[4] / "drivers" / "sim" / "dem_data"
    base = calibrate.load_calibration(data)["SiO2"]
    jobs_ = cli.heap_resolution_jobs(data, (0.5, 0.35), ["SiO2"])
    assert [j.key.split("|")[:3] for j in jobs_] == [["heap", "r0.5", "SiO2"], ["heap", "r0.35", "SiO2"]]
    for job, scale in zip(jobs_, (0.5, 0.35), strict=True):
        assert job.kind == "heap" and job.settings["radius_scale"] == scale
        assert job.params.radii_mm == pytest.approx([r * scale for r in base.radii_mm])
        assert job.params.rolling_friction == base.rolling_friction and job.params.dt_s < base.dt_s
    with pytest.raises(SystemExit, match="no calibration for powder 'talc'"):
        cli.heap_resolution_jobs(data, (0.5,), ["talc"])
    # The resolution file holds both kinds; the scoop comparisons read the scoops only.
    from powderbot.controller.research.experiments.dem import compare

    scoop = {"ok": True, "kind": "scoop", "powder": "SiO2", "result": {"scooped_mg": 190.0, "scooped_spheres": 600,
             "bed_bulk_density_g_cm3": 1.7}, "settings": {"pitch_deg": 40.0, "depth_mm": 15.0, "length_mm": 25.0,
             "radius_scale": 0.35}}
    heap = {"ok": True, "kind": "heap", "powder": "SiO2", "result": {"angle_deg": 28.0},
            "settings": {"radius_scale": 0.35}}
    path = tmp_path / "resolution.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in (scoop, heap)) + "\n")
    assert list(compare.resolved_records(path)) == [(40.0, 15.0, 25.0)]


def test_the_dem_spatula_is_the_sim_labs_spatula() -> None:
    from powderbot.drivers.sim import physics, spatula

    d = mesh.SpatulaDims()
    assert (d.outer_length_mm, d.outer_width_mm) == (physics.BLADE_LENGTH_MM, physics.BLADE_WIDTH_MM)
    assert d.cavity_volume_mm3() == pytest.approx(spatula.cavity_volume_mm3(), rel=0.05)


# ---------------------------------------------------------------- mesh


def test_spatula_is_watertight_with_the_measured_dimensions() -> None:
    d = mesh.SpatulaDims()
    tris = mesh.spatula_triangles(d)
    assert mesh.open_edges(tris) == 0
    bowl = np.array([p for t in tris for p in t if p[0] > -d.outer_length_mm / 2 + 1e-9])
    assert bowl[:, 0].max() == pytest.approx(d.outer_length_mm / 2)
    assert bowl[:, 1].max() - bowl[:, 1].min() == pytest.approx(d.outer_width_mm)
    assert bowl[:, 2].min() == pytest.approx(0.0)  # the TCP is the bowl's lowest point
    assert max(p[2] for t in mesh._rim(d) for p in t) == 0.0  # rim built at 0, then raised by outer_depth
    assert d.cavity_volume_mm3() == pytest.approx(66.0, rel=0.05)  # dem.md: about 66 mm³


def test_stl_round_trip_and_pose() -> None:
    tris = mesh.transform(mesh.spatula_triangles(), 90.0, (0.0, 0.0, 0.02))
    back = mesh.parse_ascii_stl(mesh.to_ascii_stl(tris))
    assert len(back) == len(tris) and mesh.open_edges(back, 12) == 0
    pts = np.array([p for t in back for p in t])
    # at 90° tip-down pitch the tip (tool +x) points to −z
    assert pts[:, 2].min() == pytest.approx(0.02 - 0.00575, abs=1e-6)


# ---------------------------------------------------------------- reduction


Coords = Sequence[float] | np.ndarray


def _atoms(x: Coords, y: Coords, z: Coords, r: float = 0.0008) -> dict[str, np.ndarray]:
    n = len(x)
    return {"x": np.asarray(x, float), "y": np.asarray(y, float), "z": np.asarray(z, float),
            "radius": np.full(n, r), "mass": np.full(n, 1e-6)}


def test_heap_angle_of_a_synthetic_cone() -> None:
    rng = np.random.default_rng(0)
    pts = []
    for _ in range(20000):
        rr, ph = 0.02 * math.sqrt(rng.random()), 2 * math.pi * rng.random()
        top = max(0.0, (0.02 - rr) * math.tan(math.radians(35.0)))
        pts.append((rr * math.cos(ph), rr * math.sin(ph), rng.random() * top))
    x, y, z = np.array(pts).T
    atoms = _atoms(x, y, z - 0.0008)
    assert runner.heap_angle_deg(atoms) == pytest.approx(35.0, abs=1.5)


def test_scooped_counts_only_what_is_inside_the_bowl() -> None:
    tcp = (0.01, 0.0, 0.06)  # bowl bottom; the rim is 3 mm higher
    atoms = _atoms([0.01, 0.012, 0.01, 0.01 - 0.02], [0.0, 0.001, 0.0035, 0.0], [0.0625, 0.065, 0.0625, 0.0635])
    below = _atoms([0.01], [0.0], [0.06 - 0.0009])  # stuck under the bowl
    assert jobs.in_bowl(atoms, tcp).tolist() == [True, True, False, False]
    assert not jobs.in_bowl(below, tcp).any()


def test_dump_parser_reads_every_frame(tmp_path: Path) -> None:
    f = tmp_path / "a.dump"
    frame = "ITEM: TIMESTEP\n{s}\nITEM: NUMBER OF ATOMS\n2\nITEM: BOX BOUNDS ff ff ff\n0 1\n0 1\n0 1\n" \
            "ITEM: ATOMS id x y z radius mass \n1 0 0 {s} 0.1 1\n2 0 0 0 0.1 1\n"
    f.write_text(frame.format(s=1) + frame.format(s=2))
    frames = runner.read_dump_frames(f)
    assert [s for s, _ in frames] == [1, 2] and frames[1][1]["z"][0] == 2.0


# ---------------------------------------------------------------- sweep


def _fake_jobs(n: int, rho: float = 2000.0) -> list[sweep.Job]:
    out = []
    for i in range(n):
        p = templates.DemParams(rho)

        def build(
            i: int = i, p: templates.DemParams = p
        ) -> tuple[runner.JobFiles, Callable[[Path], dict[str, Any]]]:
            return runner.JobFiles(f"# job {i} {p.particle_density_kg_m3}\n"), lambda d: {}

        out.append(sweep.Job(f"fake|{i}", "fake", "sand", 0, p, {"i": i}, build))
    return out


def test_sweep_skips_done_runs_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "runs.jsonl"
    calls: list[str] = []

    def fake(job: sweep.Job, timeout_s: float) -> dict[str, object]:
        calls.append(job.key)
        return {"ok": True, "wall_s": 0.0, "result": {"v": job.settings["i"]}}

    sweep.run_sweep(_fake_jobs(3), out, run=fake, version="test", progress=False)
    assert sorted(calls) == ["fake|0", "fake|1", "fake|2"]
    with out.open("a") as fh:
        fh.write('{"key": "torn')  # an interrupted write must not stop a resume
    calls.clear()
    sweep.run_sweep(_fake_jobs(4), out, run=fake, version="test", progress=False)
    assert calls == ["fake|3"]
    calls.clear()
    sweep.run_sweep(_fake_jobs(2, rho=2100.0), out, run=fake, version="test", progress=False)
    assert sorted(calls) == ["fake|0", "fake|1"]  # new inputs, new hash: rerun
    recs = sweep.read_records(out)
    assert len(recs) == 6
    r: dict[str, Any] = recs[0]  # a JSON record
    assert r["liggghts_version"] == "test" and len(r["input_sha256"]) == 64 and r["dem"]["dt_s"] > 0


def test_sweep_never_runs_more_than_two_at_once(tmp_path: Path) -> None:
    import threading
    import time

    live, peak, lock = [0], [0], threading.Lock()

    def fake(job: sweep.Job, timeout_s: float) -> dict[str, object]:
        with lock:
            live[0] += 1
            peak[0] = max(peak[0], live[0])
        time.sleep(0.02)
        with lock:
            live[0] -= 1
        return {"ok": True, "wall_s": 0.02, "result": {}}

    sweep.run_sweep(_fake_jobs(6), tmp_path / "r.jsonl", run=fake, workers=8, version="t", progress=False)
    assert peak[0] == 2


def test_calibration_choice_from_grids() -> None:
    def rec(stage: str, mus: float, mur: float, ced: float, ang: float, phi: float = 0.55) -> dict[str, Any]:
        return {"ok": True, "powder": "any", "settings": {"stage": stage}, "result": {"angle_deg": ang,
                "packing_fraction": phi}, "dem": {"friction": mus, "rolling_friction": mur, "cohesion_j_m3": ced}}

    recs = [rec("grid", 0.8, 0.1, 0.0, 24.0), rec("grid", 0.8, 0.3, 0.0, 28.0), rec("grid", 0.8, 0.6, 0.0, 31.0),
            rec("grid", 0.8, 1.0, 0.0, 33.0), rec("grid", 0.5, 0.3, 0.0, 25.0), rec("grid", 1.0, 0.3, 0.0, 30.0),
            rec("cohesion", 0.8, 0.3, 6000.0, 32.0), rec("cohesion", 0.8, 0.3, 12000.0, 38.0),
            rec("cohesion", 0.8, 0.3, 24000.0, 46.0), rec("cohesion", 0.8, 0.3, 48000.0, 55.0)]
    chosen: dict[str, dict[str, Any]] = calibrate.choose(recs)
    assert chosen["SiO2"]["knob"] == "rolling_friction" and chosen["SiO2"]["cohesion_per_density"] == 0.0
    assert 0.3 < chosen["sugar"]["rolling_friction"] < 0.6
    assert chosen["flour"]["knob"] == "cohesion"
    assert 12000.0 < chosen["flour"]["cohesion_per_density"] * calibrate.REF_DENSITY < 48000.0
    assert chosen["SiO2"]["dtheta_dfriction_deg_per_unit"] == pytest.approx(10.0)
    json.dumps(chosen)


# ---------------------------------------------------------------- opt-in smoke run


@pytest.mark.skipif(shutil.which("liggghts") is None or os.environ.get("POWDERBOT_RUN_DEM") != "1",
                    reason="needs liggghts and POWDERBOT_RUN_DEM=1")
def test_smoke_small_heap_runs_in_liggghts(tmp_path: Path) -> None:
    setup = templates.HeapSetup(tube_radius_m=0.005, fill_height_m=0.012, lift_m=0.015, settle_s=0.1, rest_s=0.2)
    p = templates.DemParams(2000.0, rolling_friction=0.3)
    res, reduced = runner.with_job_dir(jobs.heap_job(p, 0, setup), 120, lambda d: jobs.reduce_heap(d, setup))
    out: dict[str, Any] = reduced  # a JSON record
    assert res.ok, res.error
    assert 100 < out["n_particles"] < 1000
    assert 0.3 < out["packing_fraction"] < 0.7
    assert runner.liggghts_version().startswith("LIGGGHTS")


def test_scoop_csv_export(tmp_path: Path) -> None:
    rec = {"key": "scoop|SiO2|p40|d15|l25|s0", "powder": "SiO2", "seed": 0, "ok": True, "wall_s": 40.0,
           "input_sha256": "0" * 64, "settings": {"pitch_deg": 40.0, "depth_mm": 15.0, "length_mm": 25.0},
           "result": {"scooped_mg": 50.0, "scooped_spheres": 9, "carried_mg": 50.0, "n_particles": 2800,
                      "bed_bulk_density_g_cm3": 1.6, "actions": [{"released_mg": 5.0}, {"released_mg": 2.5}]}}
    (tmp_path / "scoop.jsonl").write_text(json.dumps(rec) + "\n")
    rows = (cli.export_csv(tmp_path)).read_text().splitlines()
    assert rows[0].startswith("powder,seed,pitch_deg")
    assert rows[1].startswith("SiO2,0,40.0,15.0,25.0,True,50.0,9,50.0,7.5")


def test_failed_runs_are_retried_on_resume(tmp_path: Path) -> None:
    out, calls = tmp_path / "r.jsonl", []

    def flaky(job: sweep.Job, timeout_s: float) -> dict[str, object]:
        calls.append(job.key)
        return {"ok": len(calls) > 1, "error": "" if len(calls) > 1 else "timeout", "wall_s": 0.0, "result": {}}

    sweep.run_sweep(_fake_jobs(1), out, run=flaky, version="t", progress=False)
    sweep.run_sweep(_fake_jobs(1), out, run=flaky, version="t", progress=False)
    sweep.run_sweep(_fake_jobs(1), out, run=flaky, version="t", progress=False)
    assert calls == ["fake|0", "fake|0"]
    assert [r["ok"] for r in sweep.read_records(out)] == [False, True]


def test_pour_input_streams_onto_a_fixed_rough_base() -> None:
    text = templates.pour_input(PC, 0)
    assert "insert/rate/region" in text and "nparticles 1400" in text
    assert "fix base all mesh/surface file base.stl type 3" in text
    files = jobs.pour_job(PC, 0).files
    disk = mesh.parse_ascii_stl(files["base.stl"])
    assert all(abs(p[2] - templates.PourSetup().base_z_m) < 1e-12 for t in disk for p in t)
