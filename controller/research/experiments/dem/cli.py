"""`powderbot sim dem sweep|calibrate`: the command-line face of the DEM pipeline.

`register_dem_commands(subparsers)` adds a `dem` command to an argparse subparsers object (the
main CLI wires it under `sim`); `main()` serves `launch.py` before that wiring exists.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from powderbot.controller.research.experiments.dem import CENTRE, DEPTHS_MM, LENGTHS_MM, PITCHES_DEG

if TYPE_CHECKING:  # imported where used: the DEM modules load numpy, which `--help` does not need
    from powderbot.controller.research.experiments.dem import jobs, paths, runner, sweep, templates


def _default_data() -> Path:
    """The DEM records kept beside the simulated lab (drivers/sim/dem_data), wherever the command runs."""
    import powderbot.drivers.sim as sim

    return Path(sim.__file__).resolve().parent / "dem_data"


DEFAULT_DATA = _default_data()


def _data_dir(text: str) -> Path:
    """An argparse type: an existing folder of DEM records."""
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: no such folder of DEM records")
    return path


def integer(lo: int, hi: int) -> Any:
    """An argparse type: an integer in [lo, hi] (research sits below the CLI, so not its `common`)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}], got {text}")
        return value

    return parse


def number(lo: float, hi: float, *, lo_open: bool = False) -> Any:
    """An argparse type: a finite number in [lo, hi], or (lo, hi] with `lo_open`."""
    import math

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value) or value > hi or (value <= lo if lo_open else value < lo):
            raise argparse.ArgumentTypeError(f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {text}")
        return value

    return parse


def _needs_liggghts() -> None:
    """Before any job: the LIGGGHTS binary the runs need, on PATH."""
    import shutil

    from powderbot.controller.research.experiments.dem.runner import LIGGGHTS
    from powderbot.drivers.errors import ConfigError

    if shutil.which(LIGGGHTS) is None:
        raise ConfigError(f"the DEM runs need LIGGGHTS: no {LIGGGHTS!r} on PATH (docs/dem.md says how to build it)")


def fig3_settings() -> list[tuple[float, float, float]]:
    """The one-factor grid of Section 3.2: pitch first, then depth, then length; centre once."""
    out: list[tuple[float, float, float]] = []
    for s in ([(p, CENTRE[1], CENTRE[2]) for p in PITCHES_DEG] + [(CENTRE[0], d, CENTRE[2]) for d in DEPTHS_MM]
              + [(CENTRE[0], CENTRE[1], L) for L in LENGTHS_MM]):
        if s not in out:
            out.append(s)
    return out


def scoop_jobs(data_dir: Path, seeds: tuple[int, ...], powders: list[str] | None = None) -> list[sweep.Job]:
    """Jobs ordered so that partial data is useful: factor by factor (pitch, depth, length), each
    with all its seeds (the pitch trend needs them), setting by setting, all powders."""
    from powderbot.controller.research.experiments.dem import calibrate, jobs

    cal = calibrate.load_calibration(data_dir)
    names = [n for n in cal if powders is None or n in powders]
    geom = jobs.lab_geometry()
    out: list[sweep.Job] = []
    settings = fig3_settings()
    groups = [settings[:5], settings[5:9], settings[9:]]  # pitch; depth (centre done); length
    for group in groups:
        for seed in seeds:
            for pitch, depth, length in group:
                for name in names:
                    out.append(_scoop_job(jobs.ScoopSpec(name, pitch, depth, length, seed), cal[name], geom))
    return out


def export_csv(data_dir: Path) -> Path:
    """scoop.csv: one row per scoop run (the JSONL keeps the episodes and the full DEM parameters)."""
    import csv

    from powderbot.controller.research.experiments.dem import sweep

    out = data_dir / "scoop.csv"
    cols = ["powder", "seed", "pitch_deg", "depth_mm", "length_mm", "ok", "scooped_mg", "scooped_spheres",
            "carried_mg", "released_total_mg", "bed_bulk_density_g_cm3", "n_particles", "wall_s", "input_sha256"]
    with out.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in sweep.read_records(data_dir / "scoop.jsonl"):
            res: dict[str, Any] = r.get("result") or {}
            s: dict[str, Any] = r["settings"]
            acts = res.get("actions") or []
            released = round(sum(a["released_mg"] for a in acts), 3) if acts else ""
            w.writerow([r["powder"], r["seed"], s["pitch_deg"], s["depth_mm"], s["length_mm"], r["ok"],
                        res.get("scooped_mg", ""), res.get("scooped_spheres", ""), res.get("carried_mg", ""),
                        released, res.get("bed_bulk_density_g_cm3", ""),
                        res.get("n_particles", ""), r["wall_s"], r["input_sha256"]])
    return out


def _scoop_job(spec: jobs.ScoopSpec, p: templates.DemParams, geom: paths.ScoopGeometry,
               bed_half_width_mm: float | None = None) -> sweep.Job:
    from powderbot.controller.research.experiments.dem import jobs, sweep

    def build() -> tuple[runner.JobFiles, sweep.Reducer]:
        files, meta = jobs.build_scoop(spec, p, geom, bed_half_width_mm)
        return files, lambda d: jobs.reduce_scoop(d, meta)

    settings = {"pitch_deg": spec.pitch_deg, "depth_mm": spec.depth_mm, "length_mm": spec.length_mm,
                "v_max_m_s": jobs.V_MAX_M_S,
                "episode_actions": [a.__dict__ for a in jobs.episode_actions(spec.key())] if spec.episode else []}
    return sweep.Job(spec.key(), "scoop", spec.powder, spec.seed, p, settings, build)


RESOLUTION_SCALES = (0.7, 0.5)  # sphere radius relative to the calibrated 0.7–0.9 mm


def resolution_jobs(data_dir: Path, scales: tuple[float, ...], powders: list[str], seed: int = 0,
                    settings: tuple[tuple[float, float, float], ...] = (CENTRE,),
                    bed_half_width_mm: float | None = None) -> list[sweep.Job]:
    """One-factor grid settings (θ, D, L; the centre by default) with every sphere radius scaled, no episode.

    Why: at the calibrated size a 5.5 mm-wide bowl holds three spheres across, so the scooped mass
    may be an artefact of the coarse-graining. Rerunning one setting with finer spheres shows whether
    the DEM's level converges, and so which of its numbers the reduced-order model may adopt. The
    friction knobs are kept (rolling friction sets the heap angle nearly independent of size); SJKR
    cohesion does not transfer across sizes, so only cohesionless powders are meaningful here. The
    grid's ends (θ 20°/60°, D 13/17 mm) show whether the model's pitch and depth trends survive too.
    `bed_half_width_mm` narrows the strip to a local bed around the 6 mm spatula (0.35× and finer
    spheres on the sweep's 6.5 mm half-width cost hours); its key gets `|w<mm>`.
    """
    from powderbot.controller.research.experiments.dem import jobs

    cal = _calibrated(data_dir, powders)
    geom = jobs.lab_geometry()
    out: list[sweep.Job] = []
    for name in powders:
        for setting in settings:
            for scale in scales:
                p = _with_radii_scaled(cal[name], scale)
                spec = jobs.ScoopSpec(name, *setting, seed, episode=False)
                job = _scoop_job(spec, p, geom, bed_half_width_mm)
                job.key = f"{spec.key()}|r{scale:g}" + ("" if bed_half_width_mm is None else f"|w{bed_half_width_mm:g}")
                job.settings["radius_scale"] = scale
                if bed_half_width_mm is not None:
                    job.settings["bed_half_width_mm"] = bed_half_width_mm
                out.append(job)
    return out


def heap_resolution_jobs(
    data_dir: Path, scales: tuple[float, ...], powders: list[str], seed: int = 0
) -> list[sweep.Job]:
    """The lifted-tube heap test of each powder's calibrated parameters with every sphere radius scaled.

    Why: the resolved scoops are ground truth only if the powder still stands at its Table 1 angle
    at the finer size. For a cohesionless powder rolling friction sets the angle nearly independent
    of size; this run checks that instead of assuming it (SJKR cohesion does not transfer, so a
    cohesive powder's angle here says how far it moved, not what it should be). Key `heap|r<scale>|…`.
    """
    from powderbot.controller.research.experiments.dem import calibrate

    cal = _calibrated(data_dir, powders)
    out: list[sweep.Job] = []
    for name in powders:
        for scale in scales:
            for job in calibrate.heap_jobs_for(name, _with_radii_scaled(cal[name], scale), (seed,), f"r{scale:g}"):
                job.settings["radius_scale"] = scale
                out.append(job)
    return out


def _calibrated(data_dir: Path, powders: list[str]) -> dict[str, templates.DemParams]:
    """The calibrated DEM parameters of every powder asked for; one clear error for an uncalibrated one."""
    from powderbot.controller.research.experiments.dem import calibrate

    cal = calibrate.load_calibration(data_dir)
    for name in powders:
        if name not in cal:
            raise SystemExit(f"powderbot sim dem resolution: no calibration for powder {name!r} "
                             f"(calibrated: {', '.join(sorted(cal))})")
    return cal


def _with_radii_scaled(p: templates.DemParams, scale: float) -> templates.DemParams:
    """The same powder with every sphere radius × `scale` (friction, cohesion and density kept)."""
    from dataclasses import replace

    return replace(p, radii_mm=tuple(round(r * scale, 6) for r in p.radii_mm))


def parse_setting(text: str) -> tuple[float, float, float]:
    """'θ,D,L' (degrees, mm, mm) as given to `--at`; one clear error otherwise."""
    parts = text.split(",")
    try:
        pitch, depth, length = (float(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected PITCH,DEPTH,LENGTH (e.g. 40,15,25), got {text!r}") from None
    if not (0.0 < pitch < 90.0 and 3.0 < depth <= 40.0 and 0.0 < length <= 60.0):
        raise argparse.ArgumentTypeError(f"setting {text!r} outside 0 < θ < 90°, 3 < D ≤ 40 mm, 0 < L ≤ 60 mm")
    return pitch, depth, length


def _cmd_resolution(args: argparse.Namespace) -> int:
    from powderbot.controller.research.experiments.dem import sweep

    _needs_liggghts()
    data = Path(args.data)
    scales, powders = tuple(args.scale or RESOLUTION_SCALES), args.powder or ["SiO2"]
    if args.heap:
        jobs_ = heap_resolution_jobs(data, scales, powders)
    else:
        jobs_ = resolution_jobs(data, scales, powders, settings=tuple(args.at or [CENTRE]),
                                bed_half_width_mm=args.bed_half_width)
    for rec in sweep.run_sweep(jobs_, data / "resolution.jsonl", workers=args.workers, timeout_s=args.timeout):
        res: dict[str, Any] = rec.get("result") or {}  # type: ignore[assignment]
        if args.heap:
            print(f"{rec['key']}: ok={rec['ok']} heap angle {res.get('angle_deg')}° from {res.get('n_particles')} "
                  f"spheres, packing {res.get('packing_fraction')}, {rec['wall_s']} s {rec.get('error') or ''}")
            continue
        print(f"{rec['key']}: ok={rec['ok']} scooped {res.get('scooped_mg')} mg in {res.get('scooped_spheres')} "
              f"spheres, bed {res.get('bed_bulk_density_g_cm3')} g/cm³, {rec['wall_s']} s {rec.get('error') or ''}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from powderbot.controller.research.experiments.dem import calibrate

    _needs_liggghts()
    result = calibrate.calibrate(Path(args.data), workers=args.workers or 2, timeout_s=args.timeout)
    for name, e in result.items():
        dem = e["dem"]
        assert isinstance(dem, dict), "summarise() records the chosen DEM parameters as a dict"
        print(f"{name:10s} angle {e['target_angle_deg']:5.1f}° -> {e.get('achieved_angle_deg', float('nan')):5.1f}°; "
              f"bulk {e['target_bulk_density_g_cm3']} -> {e.get('achieved_bed_bulk_density_g_cm3')} g/cm³; "
              f"mu_r {e['rolling_friction']}, cohesion {dem['cohesion_j_m3']} J/m³")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from powderbot.controller.research.experiments.dem import sweep

    if args.ray is None:  # a Ray cluster runs LIGGGHTS on its own workers
        _needs_liggghts()
    data = Path(args.data)
    seeds = tuple(range(args.seeds))
    job_list = scoop_jobs(data, seeds, args.powder or None)
    committer = None
    if args.commit_every > 0:
        repo = Path(args.repo).resolve()
        committer = sweep.GitCommitter(repo, [str(data)], args.commit_every,
                                       "DEM sweep: scoop/tilt-shake records as they arrive")

    def on_record(rec: dict[str, object]) -> None:
        if committer is not None:
            export_csv(data)
            committer.maybe()

    if args.ray is not None:
        from powderbot.controller.research.experiments.dem import ray_sweep

        ray_sweep.run_sweep_ray(job_list, data / "scoop.jsonl", address=args.ray or None,
                                num_cpus=None if args.ray else args.workers, timeout_s=args.timeout,
                                max_retries=args.retries, on_record=on_record)
    else:
        sweep.run_sweep(job_list, data / "scoop.jsonl", workers=args.workers or sweep.MAX_WORKERS,
                        timeout_s=args.timeout, on_record=on_record)
    export_csv(data)
    if committer:
        committer.maybe(force=True)
    return 0


def _whole_number(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be at least {least}, got {value}")
    return value


def _positive_int(text: str) -> int:
    return _whole_number(text, 1)


def _non_negative_int(text: str) -> int:
    return _whole_number(text, 0)


def register_dem_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `dem calibrate` and `dem sweep` (resumable; skips runs already in the data files)."""
    dem = subparsers.add_parser("dem", help="offline LIGGGHTS DEM: calibration and scoop/tilt-shake sweep")
    sub = dem.add_subparsers(dest="dem_command", required=True)
    workers, seconds = integer(1, 2), number(0, 86_400, lo_open=True)
    for name, fn, helptext in (("calibrate", _cmd_calibrate, "heap-test calibration per powder"),
                               ("sweep", _cmd_sweep, "Fig. 3 one-factor scoop grid + tilt/shake episodes")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--data", type=_data_dir, default=DEFAULT_DATA, help="folder of the JSONL records")
        p.add_argument("--workers", type=_positive_int, default=None,
                       help="concurrent liggghts ranks (default and most 2; with --ray, default all cores)")
        p.add_argument("--timeout", type=seconds, default=600.0, help="seconds per run")
        p.set_defaults(func=fn)
        if name == "sweep":
            p.add_argument("--seeds", type=integer(1, 100), default=2, help="bed packings per setting")
            p.add_argument("--powder", action="append", help="only these powders (repeatable)")
            p.add_argument("--commit-every", type=number(0, 86_400), default=0.0,
                           help="git-commit the data folder every N seconds (0 = never)")
            p.add_argument("--repo", type=_data_dir, default=Path("."), help="repository to commit in")
            p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                           help="run on Ray: alone, a local Ray with --workers CPUs; with an address "
                                "('auto', 'ray://host:10001'), that cluster (needs the 'ray' extra)")
            p.add_argument("--retries", type=_non_negative_int, default=2,
                           help="with --ray: times a run whose worker died is retried (default 2)")
    res = sub.add_parser("resolution", help="a grid setting with finer spheres: does the mass converge?")
    res.add_argument("--data", type=_data_dir, default=DEFAULT_DATA, help="folder of the JSONL records")
    res.add_argument("--workers", type=workers, default=1, help="concurrent liggghts ranks (at most 2)")
    res.add_argument("--timeout", type=seconds, default=5400.0, help="seconds per run")
    res.add_argument("--scale", type=number(0, 1, lo_open=True), action="append",
        help="radius scale (repeatable; default 0.7, 0.5)")
    res.add_argument("--powder", action="append", help="powders (repeatable; default SiO2, the cohesionless one)")
    res.add_argument("--at", type=parse_setting, action="append", metavar="PITCH,DEPTH,LENGTH",
                     help="grid setting in °, mm, mm (repeatable; default the centre 40,15,25)")
    res.add_argument("--bed-half-width", type=number(3, 23, lo_open=True), default=None, metavar="MM",
                     help="a local bed: the strip's half-width around the 6 mm spatula (default the sweep's 6.5)")
    res.add_argument("--heap", action="store_true",
                     help="run the lifted-tube heap test at each scale instead of a scoop (the angle at that size)")
    res.set_defaults(func=_cmd_resolution)
    compare = sub.add_parser("compare", help="DEM scoop records against the reduced-order model (markdown)")
    compare.add_argument("--data", type=_data_dir, default=DEFAULT_DATA, help="folder of the records")
    compare.set_defaults(func=_cmd_compare)


def _cmd_compare(args: argparse.Namespace) -> int:
    from powderbot.controller.research.experiments.dem import compare

    for name in ("scoop.csv", "scoop.jsonl"):
        if not (Path(args.data) / name).is_file():
            from powderbot.drivers.errors import ConfigError

            raise ConfigError(f"{args.data}: no {name} (run `powderbot sim dem sweep` first)")
    data = Path(args.data)
    rows = compare.residuals(data / "scoop.csv")
    print(compare.factor_markdown(compare.by_factor(rows)))
    centre = [r for r in rows if r.powder == "SiO2" and (r.pitch_deg, r.depth_mm, r.length_mm) == CENTRE]
    if centre and (data / "resolution.jsonl").exists():
        err = compare.resolution_error(data / "resolution.jsonl", centre[0].dem_mg)
        print(f"Relative trends (resolution error {100.0 * err:.1f} %, "
              f"{compare.SEED_SCATTER_K:g} seed standard errors):\n")
        print(compare.trend_markdown(compare.relative_trends(rows, err)))
        resolved = compare.resolved_records(data / "resolution.jsonl")
        trends = compare.resolved_trends(resolved, compare.pooled_relative_sd(rows, "SiO2"),
                                         compare.coarse_bowl_spheres(data / "scoop.jsonl"))
        centre_r = resolved[CENTRE]
        print(f"Against the resolved DEM (SiO2, radius scale {centre_r.scale:g}, bed half-width "
              f"{centre_r.bed_half_width_mm:g} mm; each grid end relative to the centre's "
              f"{centre_r.mg:.0f} mg; the allowed gap is {compare.SEED_SCATTER_K:g} standard errors of "
              "counting noise):\n")
        print(compare.trend_markdown(trends))
    print(compare.markdown(rows))
    print(compare.release_markdown(compare.release_residuals(Path(args.data) / "scoop.jsonl")), end="")
    return 0


def _stop_on_signal() -> None:
    """SIGTERM/SIGINT: kill our own LIGGGHTS ranks before exiting (worker threads cannot)."""
    import os
    import signal

    from powderbot.controller.research.experiments.dem import runner

    def handler(signum: int, frame: object) -> None:
        runner.stop_all()
        os._exit(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def main(argv: list[str] | None = None) -> int:
    _stop_on_signal()
    parser = argparse.ArgumentParser(prog="powderbot-dem")
    register_dem_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["dem", *(argv if argv is not None else __import__("sys").argv[1:])])
    return int(args.func(args))
