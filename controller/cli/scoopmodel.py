"""`powderbot scoopmodel data|train|eval`: the height-map scoop model (thesis Chapter 2, docs/scoopmodel.md).

`data` samples random strokes on the simulated bed; `train` (extra `train`: torch) fits the
two-branch net and exports ONNX; `eval` runs the ONNX model (onnxruntime only) against the
geometric baseline and plans scoops with CEM; `jobs` runs whole weighings with the planner in the
scoop loop and with Algorithm 2 alone. Heavy imports happen inside the run functions.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.controller.cli.arg_types import seed_int
from powderbot.controller.cli.common import integer, json_parent, lab_parent, materials_parent, number, seed_parent, use

if TYPE_CHECKING:  # heavy imports happen inside the run functions
    from powderbot.drivers.lab.materials import Material
    from powderbot.models.scoopmodel.planner import ActionRanges

DEFAULT_DATA = Path("out/scoopmodel/data.npz")
DEFAULT_MODEL = Path("out/scoopmodel/scoopmodel.onnx")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sm = subparsers.add_parser("scoopmodel", help="the height-map scoop model: data, train, eval (docs/scoopmodel.md)")
    sub = sm.add_subparsers(dest="scoopmodel_command", metavar="SCOOPMODEL_COMMAND", required=True)

    data = sub.add_parser("data", help="random strokes on simulated beds in many states (progress bar)")
    data.add_argument(
        "--per-material", type=integer(1, 1_000_000), default=600, help="samples per powder (default 600)"
    )
    use(data, seed_parent(16))
    data.add_argument("--out", type=Path, default=DEFAULT_DATA)
    _common(data)
    data.set_defaults(func=_run_data)

    train = sub.add_parser("train", help="train the CNN + dense net with torch and export ONNX")
    train.add_argument("--data", type=Path, default=DEFAULT_DATA)
    train.add_argument("--out", type=Path, default=DEFAULT_MODEL)
    train.add_argument("--epochs", type=integer(1, 100_000), default=60)
    use(train, seed_parent(0))
    train.add_argument("--learning-curve", type=Path, default=None, help="also train on subsets; write JSON here")
    _common(train)
    train.set_defaults(func=_run_train)

    ev = sub.add_parser("eval", help="RMSE vs the geometric baseline and planned-scoop error per powder")
    ev.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ev.add_argument(
        "--model", type=Path, default=None, help="ONNX model to judge (default: the shipped scoopmodel.onnx)"
    )
    ev.add_argument(
        "--trials", type=integer(1, 100_000), default=60, help="planned scoops per powder and predictor (default 60)"
    )
    use(ev, seed_parent(0))
    ev.add_argument("--learning-curve", type=Path, default=None, help="JSON written by train --learning-curve")
    ev.add_argument("--figures", type=Path, default=None, help="write scoopmodel_*.png here")
    _common(ev)
    ev.set_defaults(func=_run_eval)

    jobs = sub.add_parser("jobs", help="whole weighings: scoop attempts and robot time, CEM planner vs Algorithm 2")
    jobs.add_argument("--seeds", type=integer(1, 10_000), default=4, help="jobs per powder and method (default 4)")
    jobs.add_argument("--first-seed", type=seed_int, default=1, help="seeds first..first+N-1 (default 1)")
    jobs.add_argument("--target-mg", type=number(0, 100_000, lo_open=True), default=15.0)
    jobs.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    _common(jobs)
    jobs.set_defaults(func=_run_jobs)


def _common(p: argparse.ArgumentParser) -> None:
    use(p, lab_parent(help='lab file for the [scoop] ranges (default: the sim lab)'))
    use(p, materials_parent(help='TOML file with extra [[material]] tables'))
    p.add_argument("--only", nargs="*", default=None, help="powders to use (default: all in the library)")
    use(p, json_parent(help='print the result as JSON'))


def _setup(args: argparse.Namespace) -> tuple[ActionRanges, dict[str, Material]]:
    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.research.experiments.grid import SWEEPS
    from powderbot.drivers.lab.materials import library_with
    from powderbot.models.scoopmodel.planner import ActionRanges

    lab = load_lab(args.lab)
    s = lab.scoop
    lengths = SWEEPS["length_mm"]
    ranges = ActionRanges(
        pitch_deg=(s.pitch_min_deg, s.pitch_max_deg),
        depth_mm=(s.depth_min_mm, s.depth_max_mm),
        length_mm=(min(lengths), max(lengths)),
    )
    library = library_with(args.materials)
    names = args.only or [m.name for m in library.materials]
    return ranges, {library.get(n).name: library.get(n) for n in names}


def _need_file(path: Path | None, option: str, made_by: str) -> None:
    """A missing input is one line saying which command makes it, not a FileNotFoundError traceback."""
    from powderbot.drivers.errors import ConfigError

    if path is not None and not path.is_file():
        raise ConfigError(f"{option} {path}: no such file (made by `powderbot scoopmodel {made_by}`)")


def _print(result: object, as_json: bool) -> None:
    from powderbot.controller.service.store import json_safe

    text = json.dumps(json_safe(result), indent=2 if as_json else 1, allow_nan=False)  # JSON has no NaN
    print(text if as_json else text[:4000])


def _run_data(args: argparse.Namespace) -> int:
    from powderbot.controller.research.training.scoopmodel.pipeline import make_data

    ranges, materials = _setup(args)
    _print(make_data(list(materials.values()), args.per_material, args.seed, ranges, args.out), args.json)
    return 0


def _run_train(args: argparse.Namespace) -> int:
    import importlib.util

    _need_file(args.data, "--data", "data")  # the user's input first, whatever is installed
    if importlib.util.find_spec("torch") is None:
        print("powderbot: error: scoopmodel train needs the `train` extra (pip install '.[train]')", file=sys.stderr)
        return 2
    from powderbot.controller.research.training.scoopmodel.pipeline import learning_curve, train_and_export
    from powderbot.controller.research.training.scoopmodel.train import TrainConfig

    _, materials = _setup(args)
    config = TrainConfig(epochs=args.epochs, seed=args.seed)
    report = train_and_export(args.data, args.out, materials, config)
    if args.learning_curve is not None:
        curve = learning_curve(args.data, args.out.parent, materials, config)
        args.learning_curve.parent.mkdir(parents=True, exist_ok=True)
        args.learning_curve.write_text(json.dumps(curve, indent=2))
        report["learning_curve"] = curve
    _print(report, args.json)
    return 0


def _run_eval(args: argparse.Namespace) -> int:
    from powderbot.controller.research.training.scoopmodel.pipeline import evaluate_all

    _need_file(args.data, "--data", "data")
    _need_file(args.model, "--model", "train")
    if args.model is None:
        from powderbot.models.policy import shipped_model_path

        args.model = shipped_model_path("scoopmodel.onnx")
    _need_file(args.learning_curve, "--learning-curve", "train --learning-curve")
    from powderbot.drivers.lab.materials import library_with

    ranges, materials = _setup(args)
    curve = json.loads(args.learning_curve.read_text()) if args.learning_curve else None
    trained = {m.name: m for m in library_with(args.materials).materials}
    report = evaluate_all(
        args.data, args.model, materials, args.trials, args.seed, ranges, args.figures, curve, trained
    )
    report = {"model": str(args.model), **report}
    _print(report, args.json)
    return 0


def _run_jobs(args: argparse.Namespace) -> int:
    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.research.experiments.scoop_planner_jobs import run_jobs
    from powderbot.drivers.errors import ConfigError

    if args.seeds < 1:
        raise ConfigError(f"--seeds must be at least 1, got {args.seeds}")
    lab = load_lab(args.lab)
    _, materials = _setup(args)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    report = run_jobs(lab, list(materials.values()), seeds, args.target_mg, progress=not args.json)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))
    if args.json:
        _print(report, True)
    else:
        from powderbot.controller.research.experiments.scoop_planner_jobs import summary_markdown

        summary = report["summary"]
        assert isinstance(summary, list)  # run_jobs's per powder and method rows
        print(summary_markdown(summary), end="")
    return 0
