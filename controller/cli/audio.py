"""`powderbot audio dataset|train|eval|pour`: estimate poured mass from a contact microphone.

`dataset` simulates the clips (runtime dependencies only); `train` and `eval` need the `train`
extra (torch, onnx); `pour` runs an exported ONNX estimator in the simulated lab (Fig. 3.11).
See docs/audio.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from powderbot.controller.cli.arg_types import positive_int
from powderbot.controller.cli.common import integer, json_parent, materials_parent, number, seed_parent, use

DEFAULT_DATA = Path("runs/audio/dataset.npz")
DEFAULT_HELDOUT = Path("runs/audio/heldout.npz")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    audio = subparsers.add_parser("audio", help="audio (contact microphone) estimate of poured mass")
    sub = audio.add_subparsers(dest="audio_command", metavar="AUDIO_COMMAND", required=True)

    ds = sub.add_parser("dataset", help="simulate pours and dosing steps heard by the simulated microphone")
    ds.add_argument("--clips-per-powder", type=integer(1, 1_000_000), default=400)
    use(ds, seed_parent(0))
    use(ds, materials_parent(help='TOML with extra [[material]] tables'))
    ds.add_argument("--out", type=Path, default=DEFAULT_DATA)
    ds.add_argument(
        "--heldout-out",
        type=Path,
        default=DEFAULT_HELDOUT,
        help="clips of the held-out TOML powders (controller/research/training/audio/heldout_powders.toml)",
    )
    ds.add_argument(
        "--heldout-clips-per-powder",
        type=integer(1, 1_000_000),
        default=None,
        help="clips of each held-out powder (default: half --clips-per-powder, at least 50)",
    )
    ds.set_defaults(func=_run_dataset)

    tr = sub.add_parser("train", help="train estimators on 70%% of each powder and export them for the runtime")
    tr.add_argument("--data", type=Path, default=DEFAULT_DATA)
    tr.add_argument("--model", action="append", default=None, help="ridge, sum_ridge, cnn, lstm, gru, sumfc, sumgru")
    tr.add_argument("--out-dir", type=Path, default=Path("runs/audio/models"))
    tr.add_argument("--epochs", type=integer(1, 100_000), default=60)
    tr.add_argument("--lr", type=number(0, 10, lo_open=True), default=3e-3)
    tr.add_argument(
        "--max-seconds", type=number(0, 1e6, lo_open=True), default=300.0, help="wall-clock cap per network"
    )
    use(tr, seed_parent(0))
    use(tr, json_parent())
    tr.set_defaults(func=_run_train)

    ev = sub.add_parser("eval", help="the thesis's evaluation: per powder, level-out, material-out, learning curve")
    ev.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ev.add_argument("--heldout", type=Path, default=DEFAULT_HELDOUT)
    ev.add_argument("--model", action="append", default=None)
    ev.add_argument(
        "--protocol",
        action="append",
        choices=("lolo", "lomo", "curve"),
        default=None,
        help="side protocols besides the all-powder one (default: all three)",
    )
    ev.add_argument("--lomo", action="append", default=None, help="powders to hold out (default: every powder)")
    ev.add_argument(
        "--curve-size",
        action="append",
        type=positive_int,
        default=None,
        help="training clips per learning-curve point (repeatable; default: 125, 500, 1000)",
    )
    ev.add_argument("--epochs", type=integer(1, 100_000), default=60, help="epochs of the main models")
    ev.add_argument(
        "--max-seconds", type=number(0, 1e6, lo_open=True), default=300.0, help="wall-clock cap per main network"
    )
    ev.add_argument(
        "--side-epochs", type=integer(1, 100_000), default=15, help="epochs in the cross-validation protocols"
    )
    ev.add_argument(
        "--side-seconds", type=number(0, 1e6, lo_open=True), default=60.0,
        help="wall-clock cap per side-protocol network",
    )
    use(ev, seed_parent(0))
    ev.add_argument("--out-dir", type=Path, default=Path("runs/audio/eval"))
    ev.add_argument("--figures", type=Path, default=None, help="write audio_*.png here (docs/results)")
    use(ev, json_parent(help='print the report (one rmse_mg per model) as JSON'))
    ev.set_defaults(func=_run_eval)

    po = sub.add_parser("pour", help="pour to commanded masses, stopping on the audio estimate (Fig. 3.11)")
    po.add_argument("--model", type=Path, default=None, help="a step ONNX (default: the shipped SumGRU)")
    po.add_argument("--material", action="append", default=None)
    po.add_argument("--trials", type=integer(1, 100_000), default=30)
    po.add_argument("--min-target-mg", type=number(0, 1000, lo_open=True), default=1.0)
    po.add_argument("--max-target-mg", type=number(0, 1000, lo_open=True), default=40.0)
    use(po, seed_parent(0))
    po.add_argument("--figure", type=Path, default=None)
    use(po, json_parent())
    po.set_defaults(func=_run_pour)


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _run_dataset(args: argparse.Namespace) -> int:
    from powderbot.controller.research.training.audio import dataset
    from powderbot.drivers.lab.materials import library_with, load_materials_file

    library = library_with(args.materials)
    dataset.generate([library.get(n) for n in library.names()], args.clips_per_powder, args.seed, args.out)
    heldout_toml = Path(dataset.__file__).with_name("heldout_powders.toml")
    heldout = args.heldout_clips_per_powder or max(50, args.clips_per_powder // 2)
    dataset.generate(load_materials_file(heldout_toml), heldout, args.seed + 1, args.heldout_out)
    print(f"wrote {args.out} and {args.heldout_out}")
    return 0


def _need_dataset(path: Path) -> None:
    """A missing dataset is one line saying how to make it, not a FileNotFoundError traceback."""
    from powderbot.drivers.errors import ConfigError

    if not path.is_file():
        raise ConfigError(f"--data {path}: no such file (made by `powderbot audio dataset`)")


def _run_train(args: argparse.Namespace) -> int:
    from powderbot.controller.research.training.audio.dataset import AudioDataset
    from powderbot.controller.research.training.audio.evaluate import EMPTY_MG, rmse, split
    from powderbot.controller.research.training.audio.train import MODELS, TrainConfig, export, fit

    _need_dataset(args.data)
    ds = AudioDataset.load(args.data)
    tr, va, te = split(ds, args.seed)
    out: dict[str, dict[str, object]] = {}
    for name in args.model or MODELS:
        f = fit(
            name,
            ds.x[tr],
            ds.mass_mg[tr],
            ds.x[va],
            ds.mass_mg[va],
            TrainConfig(max_epochs=args.epochs, lr=args.lr, max_seconds=args.max_seconds, seed=args.seed),
        )
        path = export(f, args.out_dir, ds.material_names)
        sel = ds.mass_mg[te] > EMPTY_MG
        err = rmse(f.final(ds.x[te][sel]), ds.mass_mg[te][sel])
        out[name] = {"rmse_mg": err, "path": str(path), "epochs": f.epochs, "seconds": round(f.seconds, 1)}
        _log(f"{name}: test RMSE {err:.2f} mg -> {path}")
    if args.json:
        print(json.dumps({"rmse_mg": {k: v["rmse_mg"] for k, v in out.items()}, "models": out}, indent=2))
    return 0


def _run_eval(args: argparse.Namespace) -> int:
    from powderbot.controller.research.training.audio import evaluate, figures
    from powderbot.controller.research.training.audio.dataset import AudioDataset
    from powderbot.controller.research.training.audio.train import MODELS, TrainConfig, export

    _need_dataset(args.data)
    ds = AudioDataset.load(args.data)
    heldout = AudioDataset.load(args.heldout) if args.heldout.exists() else None
    report, fitted = evaluate.run_all(
        ds,
        heldout,
        TrainConfig(max_epochs=args.epochs, max_seconds=args.max_seconds, seed=args.seed),
        _log,
        models=tuple(args.model or MODELS),
        quick_cfg=TrainConfig(max_epochs=args.side_epochs, patience=5, max_seconds=args.side_seconds,
                              seed=args.seed),
        lomo=args.lomo,
        sizes=tuple(sorted(set(args.curve_size))) if args.curve_size else evaluate.CURVE_SIZES,
        protocols=("all", *(args.protocol or ("lolo", "lomo", "curve"))),
    )
    args.out_dir.mkdir(parents=True, exist_ok=True)
    for f in fitted.values():  # the all-powder models, ready for the runtime
        export(f, args.out_dir / "models", ds.material_names)
    text = json.dumps(asdict(report), indent=2)
    (args.out_dir / "report.json").write_text(text)
    if args.figures is not None:
        args.figures.mkdir(parents=True, exist_ok=True)
        figures.spectrograms(ds, args.figures / "audio_spectrograms.png")
        figures.rmse_per_powder(report, args.figures / "audio_rmse_per_powder.png")
        if report.learning_curve:
            figures.learning_curve(report, args.figures / "audio_learning_curve.png")
        pours = evaluate.real_time(fitted, ds, evaluate.Report(), args.seed)
        figures.real_time(fitted, ds, pours, args.figures / "audio_real_time.png")
    if args.json:
        print(text)
    return 0


def _run_pour(args: argparse.Namespace) -> int:
    if args.min_target_mg >= args.max_target_mg:
        from powderbot.drivers.errors import ConfigError

        raise ConfigError(
            f"--min-target-mg ({args.min_target_mg:g}) must be below --max-target-mg ({args.max_target_mg:g})"
        )
    if args.model is not None and not args.model.is_file():
        from powderbot.drivers.errors import ConfigError

        raise ConfigError(f"--model {args.model}: no such file")
    from powderbot.controller.research.experiments import audio_pour
    from powderbot.drivers.lab.materials import builtin_library
    from powderbot.models.audio.runtime import StreamingEstimator, shipped_model_path

    library = builtin_library()
    materials = [library.get(n) for n in (args.material or ["SiO2", "NaCl", "flour"])]
    estimator = StreamingEstimator(args.model or shipped_model_path())
    trials = audio_pour.run(materials, estimator, args.trials, args.max_target_mg, args.seed,
                            min_target_mg=args.min_target_mg)
    summary = audio_pour.summarise(trials)
    if args.figure is not None:
        from powderbot.controller.research.training.audio import figures

        figures.pour_to_mass(trials, args.figure)
    if args.json:
        print(json.dumps({"per_powder": summary, "trials": [asdict(t) for t in trials]}, indent=2))
    else:
        for name, s in summary.items():
            print(
                f"{name}: error {s['mean_error_mg']:+.2f} ± {s['sd_error_mg']:.2f} mg (RMSE {s['rmse_mg']:.2f}) over "
                f"{int(s['stopped_on_audio'])} pours stopped on audio; {int(s['ran_out'])} of {int(s['trials'])} "
                "ran out of powder before the target"
            )
    return 0
