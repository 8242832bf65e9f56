"""`powderbot calibrate …` and `powderbot experiment …`: the paper's experiments on the simulated lab.

`calibrate fill` also runs on a real lab (one powder at a time, through the device drivers);
everything else is a simulation study and refuses a lab file with real devices.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, ParamSpec, TypeVar

from powderbot.controller.cli.common import from_schema, integer, lab_parent, materials_parent, number, seed_parent, use
from powderbot.drivers.errors import ConfigError

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    from powderbot.controller.lab.config import LabConfig
    from powderbot.controller.research.experiments.calibration import FillTrialRow
    from powderbot.drivers.lab.materials import Material


EXPERIMENTS = ("grid-search", "fill-calibration", "lighting", "end-to-end", "session", "robustness", "all")
P = ParamSpec("P")
R = TypeVar("R")
ROBUSTNESS_ONLY = ("json", "worlds", "fills")  # options no other experiment reads


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from powderbot.controller.research.experiments import default_workers

    cal = subparsers.add_parser("calibrate", help="calibrate the fill thresholds (Section 3.3)")
    cal_sub = cal.add_subparsers(dest="calibrate_command", metavar="WHAT", required=True)
    fill = cal_sub.add_parser("fill", help="P_fill vs scooped mass over θ = 20…60°, choose t_empty (Fig. 4)")
    _common(fill, default_workers(), "out/calibrate")
    fill.add_argument("--powders", nargs="+", default=None, help="powder names or aliases (default: all)")
    fill.add_argument("--trials", type=integer(1, 10_000), default=5, help="trials per pitch (default 5)")
    fill.add_argument(
        "--resolution", type=number(0, 50, lo_open=True), default=1.0, help="t_empty search step, %% fill (default 1)"
    )
    fill.set_defaults(func=_run_calibrate_fill)
    light = cal_sub.add_parser("lighting", help="scoop detection at 40/130/700 lux, confusion matrices (Fig. 5)")
    _common(light, default_workers(), "out/calibrate")
    light.add_argument(
        "--t-empty", type=from_schema("ScoopConfig", "t_empty"), default=None,
        help="threshold, %% fill (default: lab file)",
    )
    light.set_defaults(func=_run_calibrate_lighting)

    exp = subparsers.add_parser("experiment", help="reproduce the paper's experiments on the simulated lab")
    exp.add_argument(
        "which", choices=EXPERIMENTS, help="which experiment ('all': every one but robustness, plus docs/results.md)"
    )
    _common(exp, default_workers(), "out/experiments")
    exp.add_argument(
        "--runs", type=integer(1, 10_000), default=10,
        help="end-to-end and robustness runs per cell (default 10)",
    )
    exp.add_argument(
        "--trials", type=integer(1, 10_000), default=5,
        help="grid/calibration trials per level (default 5)",
    )
    exp.add_argument("--policy", default=None, help="dispensing policy spec (default: the lab file's)")
    exp.add_argument("--jobs",
        type=integer(1, 100_000),
        default=20,
        help="session: jobs in turn on one persistent lab, powders round-robin (default 20); the paper-table "
        "experiments give every job a fresh, full world instead",
    )
    exp.add_argument("--powders", nargs="+", default=None, help="powder names or aliases (default: all)")
    exp.add_argument(
        "--target-mg",
        type=number(0, 100_000, lo_open=True),
        nargs="+",
        default=[15.0, 20.0],
        help="session: targets in turn; robustness: the targets of the grid (default 15 20)",
    )
    exp.add_argument(
        "--mode", default="adaptive-dual", help="session and robustness: weighing mode (default adaptive-dual)"
    )
    exp.add_argument(
        "--container-g",
        type=from_schema("SimConfig", "container_mass_g"),
        default=None,
        help="session: grams in each container at the start (default: full), to reach depletion in fewer jobs",
    )
    exp.add_argument(
        "--refill", action="store_true", help="session: the operator refills a container after a depleted job"
    )
    exp.add_argument(
        "--worlds",
        default=None,
        help="robustness: all (default) or a comma-separated list of nominal, light-loads, heavy-loads, "
        "strong-release, weak-release",
    )
    exp.add_argument(
        "--fills",
        default=None,
        help="robustness: container fills at the start, full or a percentage of full (default full,30)",
    )
    exp.add_argument("--json", action="store_true", default=None, help="robustness: print the result as JSON")
    exp.add_argument(
        "--results",
        type=Path,
        default=None,
        metavar="FILE",
        help="report written by 'all' (default: docs/results.md of the source checkout powderbot runs from, "
        "wherever the command is run; an installed package has none, so give FILE)",
    )
    exp.set_defaults(func=_run_experiment)


def _common(p: argparse.ArgumentParser, workers: int, out: str) -> None:
    p.add_argument("--out", type=Path, default=Path(out), help=f"output folder (default {out})")
    use(p, seed_parent(0))
    p.add_argument("--workers", type=integer(1, 256), default=workers, help=f"worker processes (default {workers})")
    use(p, lab_parent(help='lab file (default: the simulated lab)'))
    use(p, materials_parent(help='TOML file with extra [[material]] tables'))
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _setup(args: argparse.Namespace, *, simulated_only: bool = True) -> tuple[LabConfig, list[Material]]:
    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.research.experiments.runner import quiet_logging
    from powderbot.drivers.lab.materials import library_with

    quiet_logging()
    lab = load_lab(args.lab)
    if simulated_only and not lab.is_simulated:
        raise ConfigError(f"{lab.source}: this experiment runs on the simulated lab only (all [devices] 'sim')")
    library = library_with(args.materials)
    names = getattr(args, "powders", None)
    materials = [library.get(n) for n in names] if names else list(library.materials)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: cannot make the folder: {exc.strerror or exc}") from None
    return lab, materials


def _run_calibrate_fill(args: argparse.Namespace) -> int:
    from powderbot.controller.research.experiments import calibration

    lab, materials = _setup(args, simulated_only=False)
    if lab.is_simulated:
        result = calibration.run_fill_calibration(
            lab,
            materials,
            args.out,
            trials=args.trials,
            seed=args.seed,
            workers=args.workers,
            progress=not args.quiet,
            resolution=args.resolution,
        )
    else:
        result = calibration.write_calibration(
            _calibrate_on_hardware(lab, materials, args), args.out, resolution=args.resolution
        )
    _print_paths(result.paths)
    print(f"t_empty = {result.choice.t_empty:g} % (guaranteed >= 20 mg: {', '.join(result.choice.guaranteed)})")
    return 0


def _calibrate_on_hardware(lab: LabConfig, materials: list[Material], args: argparse.Namespace) -> list[FillTrialRow]:
    """The same trials on the robot: the operator puts each powder's container in its holder."""
    import asyncio

    from powderbot.controller.lab.devices import build_devices
    from powderbot.controller.research.experiments.calibration import PITCHES_DEG, collect_trials
    from powderbot.controller.research.experiments.trials import DeviceScoopSource
    from powderbot.drivers.clock import real_clock

    rows: list[FillTrialRow] = []
    for material in materials:
        input(f"Put the {material.name} container in its holder and the spatula in its holder; press Enter ")

        async def one(material: Material = material) -> list[FillTrialRow]:
            devices = build_devices(lab, material, real_clock())
            source = DeviceScoopSource(lab, devices)
            try:
                await source.prepare()
                found = await collect_trials(
                    source,
                    material.name,
                    PITCHES_DEG,
                    args.trials,
                    lab.scoop.depth_init_mm,
                    lab.scoop.length_mm,
                )
                await source.finish()
                return found
            finally:
                await devices.close()

        rows += asyncio.run(one())
    return rows


def _run_calibrate_lighting(args: argparse.Namespace) -> int:
    from powderbot.controller.research.experiments import lighting

    lab, materials = _setup(args)
    result, paths = lighting.run_lighting(
        lab,
        materials,
        args.out,
        t_empty=args.t_empty,
        seed=args.seed,
        workers=args.workers,
        progress=not args.quiet,
    )
    _print_paths(paths)
    print(lighting.lighting_markdown(result))
    return 0


def results_file(given: Path | None) -> Path:
    """Where `experiment all` writes its report: `--results`, else the checkout's docs/results.md."""
    if given is not None:
        return given
    import powderbot.controller as controller

    root = Path(controller.__file__).resolve().parents[1]  # controller/ sits at the checkout's top
    if (root / "pyproject.toml").is_file() and (root / "docs").is_dir():
        return root / "docs" / "results.md"
    raise ConfigError("experiment all: no source checkout to write docs/results.md into: give --results FILE")


def _run_experiment(args: argparse.Namespace) -> int:
    from powderbot.controller.research.experiments import calibration, end_to_end, grid, lighting, report

    if args.which == "robustness":
        return _run_robustness(args)
    given = [f"--{name}" for name in ROBUSTNESS_ONLY if getattr(args, name) is not None]
    if given:
        raise ConfigError(f"{', '.join(given)}: for 'experiment robustness' only, not {args.which}")
    if args.which == "all":
        args.results = results_file(args.results)  # before hours of work, not after
    lab, materials = _setup(args)
    progress, common = not args.quiet, {"seed": args.seed, "workers": args.workers}
    wall: dict[str, float] = {}
    started = time.perf_counter()

    def timed(name: str, fn: Callable[P, R], *a: P.args, **kw: P.kwargs) -> R:
        """A thin stopwatch: run `fn` and note its wall time under `name`."""
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        wall[name] = time.perf_counter() - t0
        return out

    which = args.which
    if which in ("session", "all"):
        _check_session_options(args)
    if which == "session":
        return _run_session(args, lab, materials)
    grid_paths = cal = light = jobs = None
    if which in ("grid-search", "all"):
        grid_paths = timed(
            "grid-search",
            grid.run_grid_search,
            lab,
            materials,
            args.out / "grid",
            args.trials,
            args.seed,
            workers=args.workers,
            progress=progress,
        )
        _print_paths(grid_paths)
    if which in ("fill-calibration", "all"):
        cal = timed(
            "fill-calibration",
            calibration.run_fill_calibration,
            lab,
            materials,
            args.out / "calibration",
            trials=args.trials,
            progress=progress,
            allow_infeasible=which == "all",  # the rest of the report still runs, and says so
            **common,
        )
        _print_paths(cal.paths)
    if which in ("lighting", "all"):
        t_empty = cal.choice.t_empty if cal is not None else None
        light, paths = timed(
            "lighting",
            lighting.run_lighting,
            lab,
            materials,
            args.out / "lighting",
            t_empty=t_empty,
            progress=progress,
            **common,
        )
        _print_paths(paths)
    if which in ("end-to-end", "all"):
        jobs, paths = timed(
            "end-to-end",
            end_to_end.run_end_to_end,
            lab,
            materials,
            args.out / "end_to_end",
            runs=args.runs,
            policy=args.policy,
            progress=progress,
            **common,
        )
        _print_paths(paths)
    session_md = None
    if which == "all":  # a lab session on one persistent lab, beside the paper's fresh-world tables
        session_paths = timed("session", _session, args, lab, materials)
        _print_paths(session_paths)
        session_md = session_paths[1]
    wall["total"] = time.perf_counter() - started
    if which == "all":
        assert grid_paths is not None and cal is not None and light is not None and jobs is not None
        _gather_figures(args.out)
        results = report.AllResults(
            out_dir=args.out,
            seed=args.seed,
            workers=args.workers,
            runs=args.runs,
            policy=args.policy or lab.dispense.policy_model,
            grid_md=grid_paths[2],
            calibration=cal,
            lighting=light,
            jobs=jobs,
            wall_s=wall,
            session_md=session_md,
        )
        print(report.write_results(results, args.results))
    print("wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in wall.items()), file=sys.stderr)
    return 0


def _run_robustness(args: argparse.Namespace) -> int:
    """The Tables 2–3 grid on every world × fill: a table (or `--json`) on stdout, the jobs' CSV in --out."""
    import json

    from powderbot.controller.research.experiments import robustness
    from powderbot.controller.research.experiments.tables import write_csv
    from powderbot.controller.service.store import json_safe

    try:
        worlds = robustness.parse_worlds(args.worlds or "all")
    except ValueError as exc:
        raise ConfigError(f"--worlds: {exc}") from None
    try:
        fills = robustness.parse_fills(args.fills or "full,30")
    except ValueError as exc:
        raise ConfigError(f"--fills: {exc}") from None
    if args.runs < 1:
        raise ConfigError(f"--runs must be ≥ 1, got {args.runs}")
    if args.workers < 1:
        raise ConfigError(f"--workers must be ≥ 1, got {args.workers}")
    _check_targets_and_mode(args)
    lab, materials = _setup(args)
    tasks = robustness.build_tasks(
        lab,
        materials,
        worlds,
        fills,
        targets=args.target_mg,
        runs=args.runs,
        seed=args.seed,
        mode=args.mode,
        policy=args.policy,
        lab_dir=None if args.lab is None else args.lab.resolve().parent,
    )
    started = time.perf_counter()
    rows = robustness.run_robustness(tasks, workers=args.workers, progress=not args.quiet)
    wall = time.perf_counter() - started
    cells = robustness.summarise(rows)
    csv_path = write_csv(args.out / "robustness" / "robustness.csv", rows)
    if args.json:
        report = robustness.report_json(cells, tasks, seed=args.seed, runs=args.runs, planner=lab.scoop.planner)
        print(json.dumps(json_safe(report), allow_nan=False))
    else:
        print(
            f"{len(rows)} weighings ({args.mode}, planner {lab.scoop.planner}, policy {tasks[0].policy}), "
            f"seed {args.seed}, {args.runs} run(s) per powder and target"
        )
        print(robustness.table_markdown(cells), end="")
    print(f"{csv_path}\nwall time: {wall:.0f} s ({wall / len(rows):.1f} s per weighing)", file=sys.stderr)
    return 0


def _check_targets_and_mode(args: argparse.Namespace) -> None:
    """--target-mg and --mode, checked before any job runs (one line, exit 2)."""
    from powderbot.controller.modes import Mode

    if any(t <= 0 for t in args.target_mg):
        raise ConfigError(f"--target-mg must be > 0, got {' '.join(f'{t:g}' for t in args.target_mg)}")
    modes = [m.value for m in Mode]
    if args.mode not in modes:
        raise ConfigError(f"--mode {args.mode!r}: expected one of {', '.join(modes)}")


def _run_session(args: argparse.Namespace, lab: LabConfig, materials: list[Material]) -> int:
    """One persistent simulated lab (`SimStock`) for the run: containers deplete, seeds recorded per job."""
    _check_session_options(args)
    paths = _session(args, lab, materials)
    _print_paths(paths)
    print(paths[1].read_text())
    return 0


def _session(args: argparse.Namespace, lab: LabConfig, materials: list[Material]) -> list[Path]:
    """`session.run_session` with the command line's options; returns the files it wrote."""
    from powderbot.controller.research.experiments import session

    _, paths = session.run_session(
        lab,
        materials,
        args.out / "session",
        jobs=args.jobs,
        targets=args.target_mg,
        mode=args.mode,
        seed=args.seed,
        policy=args.policy,
        container_g=args.container_g,
        refill=args.refill,
    )
    return paths


def _check_session_options(args: argparse.Namespace) -> None:
    """The session's options, checked before any job runs (one line, exit 2)."""
    if args.jobs < 1:
        raise ConfigError(f"--jobs must be ≥ 1, got {args.jobs}")
    if args.container_g is not None and args.container_g <= 0:
        raise ConfigError(f"--container-g must be > 0, got {args.container_g:g}")
    _check_targets_and_mode(args)


def _gather_figures(out: Path) -> None:
    """Put every experiment's figure and summary at the top of the output folder for the report."""
    import shutil

    for sub in ("grid", "calibration", "lighting", "end_to_end"):
        for f in (out / sub).glob("*"):
            if f.suffix in (".png", ".md"):
                shutil.copyfile(f, out / f.name)


def _print_paths(paths: list[Path]) -> None:
    for p in paths:
        print(p)
