"""`powderbot sim …`: explore a powder in the simulated lab (scoops, pours, a Fig. 3-style grid)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from powderbot.controller.cli.common import (
    from_schema,
    integer,
    json_parent,
    lab_parent,
    materials_parent,
    number,
    seed_parent,
    use,
)
from powderbot.controller.research.experiments.dem.cli import register_dem_commands
from powderbot.drivers.errors import ConfigError


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sim = subparsers.add_parser("sim", help="explore a powder in the simulated lab")
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)
    register_dem_commands(sim_sub)  # `sim dem calibrate|sweep`: the offline particle simulation

    scoop = sim_sub.add_parser("scoop", help="run N simulated scoops and print masses and fill fractions")
    _common(scoop)
    scoop.add_argument(
        "--pitch-deg", type=from_schema("ScoopConfig", "pitch_init_deg"), default=40.0, help="tool pitch θ (default 40)"
    )
    scoop.add_argument(
        "--depth-mm", type=from_schema("ScoopConfig", "depth_init_mm"), default=15.0,
        help="parabola depth D (default 15)",
    )
    scoop.add_argument(
        "--length-mm", type=from_schema("ScoopConfig", "length_mm"), default=25.0, help="stroke length L (default 25)"
    )
    scoop.add_argument("--trials", type=integer(1, 100_000), default=5, help="number of scoops (default 5)")
    scoop.add_argument(
        "--lux", type=from_schema("SimCameraSettings", "lux"), default=None,
        help="illuminance (default: the lab's camera)",
    )
    scoop.set_defaults(func=_run_scoop)

    pour = sim_sub.add_parser(
        "pour", help="scoop once, then apply incline/shake actions over the vial and print the masses"
    )
    _common(pour)
    pour.add_argument(
        "--pitch-deg", type=from_schema("ScoopConfig", "pitch_init_deg"), default=40.0,
        help="scoop pitch θ (default 40)",
    )
    pour.add_argument("--depth-mm", type=from_schema("ScoopConfig", "depth_init_mm"), default=15.0)
    pour.add_argument(
        "--start-pitch-deg", type=from_schema("DispenseConfig", "pitch_start_deg"), default=10.0,
        help="dispensing start pitch (default 10)",
    )
    pour.add_argument(
        "--actions",
        required=True,
        help="semicolon-separated incline_deg,shake_mm pairs, e.g. '3,2;3,5;0,8'",
    )
    pour.add_argument(
        "--velocity", type=number(0, 1, lo_open=True), default=0.25, help="dynamics factor velocity (default 0.25)"
    )
    pour.set_defaults(func=_run_pour)

    grid = sim_sub.add_parser("grid", help="scooped mass against θ, D and L per powder (Fig. 3), CSV + PNG")
    grid.add_argument("--out", type=Path, default=Path("out/grid"), help="output folder (default out/grid)")
    grid.add_argument("--trials", type=integer(1, 100_000), default=5)
    use(grid, seed_parent(0))
    use(grid, lab_parent())
    use(grid, materials_parent())
    grid.add_argument("--quiet", action="store_true", help="no progress bar (it goes to stderr)")
    grid.set_defaults(func=_run_grid)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--material", required=True, help="powder name or alias (e.g. flour, NaCl, sand)")
    use(p, materials_parent(help='TOML file with extra [[material]] tables'))
    use(p, lab_parent(help='lab file (default: the simulated lab)'))
    use(p, seed_parent(0))
    use(p, json_parent(help='print one JSON object'))


def _run_scoop(args: argparse.Namespace) -> int:
    import numpy as np

    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.research.experiments.rig import ScoopTrial, SimScoopRig
    from powderbot.drivers.clock import run_fast
    from powderbot.drivers.lab.materials import library_with

    if args.trials < 1:
        raise ConfigError(f"--trials must be at least 1, got {args.trials}")
    lab = load_lab(args.lab)
    material = library_with(args.materials).get(args.material)
    rig = SimScoopRig(lab, material, args.seed, lux=args.lux)

    async def run() -> list[ScoopTrial]:
        return [await rig.scoop(args.pitch_deg, args.depth_mm, args.length_mm) for _ in range(args.trials)]

    trials = run_fast(run())
    masses = [round(t.mass_mg, 3) for t in trials]
    fills = [round(t.p_fill, 2) for t in trials]
    result = {
        "material": material.name,
        "pitch_deg": args.pitch_deg,
        "depth_mm": args.depth_mm,
        "length_mm": args.length_mm,
        "masses_mg": masses,
        "fill_percent": fills,
        "lumps": [t.lumps for t in trials],
        "mean_mg": round(float(np.mean(masses)), 3),
        "std_mg": round(float(np.std(masses)), 3),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{material.name}: θ={args.pitch_deg}° D={args.depth_mm} mm L={args.length_mm} mm")
        for i, t in enumerate(trials, 1):
            print(f"  scoop {i}: {t.mass_mg:7.2f} mg   P_fill {t.p_fill:5.1f} %   lumps {t.lumps}")
        print(f"  mean {result['mean_mg']:.2f} ± {result['std_mg']:.2f} mg")
    return 0


def _parse_actions(text: str) -> list[tuple[float, float]]:
    actions = []
    for i, item in enumerate(filter(None, (s.strip() for s in text.split(";")))):
        try:
            incline, shake = (float(v) for v in item.split(","))
        except ValueError:
            raise ConfigError(f"--actions item {i + 1} {item!r}: expected 'incline_deg,shake_mm'") from None
        actions.append((incline, shake))
    if not actions:
        raise ConfigError("--actions: give at least one 'incline_deg,shake_mm' pair")
    return actions


def _run_pour(args: argparse.Namespace) -> int:
    import numpy as np

    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.research.experiments.rig import SimScoopRig
    from powderbot.drivers.clock import run_fast
    from powderbot.drivers.lab.materials import library_with
    from powderbot.drivers.sim.physics import DispenseModel

    lab = load_lab(args.lab)
    material = library_with(args.materials).get(args.material)
    actions = _parse_actions(args.actions)
    rig = SimScoopRig(lab, material, args.seed)
    trial = run_fast(rig.scoop(args.pitch_deg, args.depth_mm, lab.scoop.length_mm))
    world = rig.sim.world
    model = DispenseModel(material, world.spoon, args.start_pitch_deg, world.dispense_rng)
    pitch, poured, steps = args.start_pitch_deg, 0.0, []
    for incline, shake in actions:
        pitch = float(np.clip(pitch + incline, lab.dispense.pitch_min_deg, lab.dispense.pitch_max_deg))
        out = model.tilt_to(pitch, args.velocity) + model.shake(shake, args.velocity)
        poured += out
        steps.append(
            {
                "pitch_deg": pitch,
                "shake_mm": shake,
                "released_mg": round(out, 3),
                "poured_mg": round(poured, 3),
            }
        )
    result = {
        "material": material.name,
        "scooped_mg": round(trial.mass_mg, 3),
        "steps": steps,
        "poured_mg": round(poured, 3),
        "masses_mg": [s["poured_mg"] for s in steps],
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{material.name}: scooped {trial.mass_mg:.2f} mg at θ={args.pitch_deg}°")
        for i, s in enumerate(steps, 1):
            print(
                f"  step {i}: pitch {s['pitch_deg']:5.1f}°  shake {s['shake_mm']:4.1f} mm  "
                f"-> {s['released_mg']:6.2f} mg (total {s['poured_mg']:.2f} mg)"
            )
    return 0


def _run_grid(args: argparse.Namespace) -> int:
    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.research.experiments.grid import run_grid_search
    from powderbot.drivers.lab.materials import library_with

    lab = load_lab(args.lab)
    library = library_with(args.materials)
    paths = run_grid_search(
        lab, library.materials, args.out, trials=args.trials, seed=args.seed, progress=not args.quiet
    )
    for p in paths:
        print(p)
    return 0
