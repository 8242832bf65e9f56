"""Dosing on audio (issue 17): robot time per job and |error| per powder, with and without it.

Each powder is weighed at 15 and 20 mg with `--seeds` seeds on the simulated lab as shipped, three
times over: `[audio] settle = "off"` (the balance alone), "shorten" and "skip". Per step it also
compares what the microphone heard with what the simulated world let fall into the vial since the
last settle (hidden state, read here only to judge the listener): a *miss* is a step the listener
called quiet although at least `--miss-mg` fell.

Run: python bench/bench_audio_settle.py [--seeds N] [--powders SiO2,flour] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
from typing import Any

from powderbot.controller.controller import WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig, load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.lab.logs import configure_logging
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest, JobResult
from powderbot.controller.scoop_planner import build_scoop_planner
from powderbot.drivers.clock import LoopClock, run_fast
from powderbot.drivers.lab.materials import builtin_library

POWDERS = ("SiO2", "sugar", "NaCl", "semolina", "NaHCO3", "pectin", "flour")
MODES = ("off", "shorten", "skip")


async def _job(lab: LabConfig, material: str, seed: int, target_mg: float) -> tuple[JobResult, list[dict[str, Any]]]:
    """One job; the listener's verdicts beside the vial mass the world added since the last settle."""
    powder = builtin_library().get(material)
    devices = build_devices(lab, powder, LoopClock(), seed=seed)
    events = EventBus(log_events=False)
    planner = build_scoop_planner(lab, powder, devices, seed)  # the lab file's planner, as `weigh` builds it
    controller = WeighingController(lab, devices, load_policy(lab.dispense.policy_model), events, scoop_planner=planner)
    world = devices.sim.world if devices.sim is not None else None
    verdicts: list[dict[str, Any]] = []
    last = {"vial_mg": 0.0}
    emit = controller._emit

    def watch(kind: str, **data: Any) -> None:
        if world is not None and kind == "scale_reading":
            last["vial_mg"] = world.vial_mg
        if world is not None and kind == "audio_settle":
            verdicts.append({**data, "fell_mg": world.vial_mg - last["vial_mg"]})
        if world is not None and kind == "dispense_step":
            last["vial_mg"] = world.vial_mg
        emit(kind, **data)

    controller._emit = watch  # type: ignore[method-assign]
    try:
        result = await controller.run_job(JobRequest(material, target_mg))
    finally:
        await devices.close()
    return result, verdicts


def measure(lab: LabConfig, powders: list[str], seeds: int, miss_mg: float,
            modes: list[str] | tuple[str, ...] = MODES) -> dict[str, dict[str, dict[str, float]]]:
    table: dict[str, dict[str, dict[str, float]]] = {}
    for powder in powders:
        table[powder] = {}
        for mode in modes:
            run_lab = lab.model_copy(update={"audio": lab.audio.model_copy(update={"settle": mode})})
            results, verdicts = [], []
            for seed in range(1, seeds + 1):
                for target in (15.0, 20.0):
                    result, heard = run_fast(_job(run_lab, powder, seed, target))
                    results.append(result)
                    verdicts.extend(heard)
            errors = [abs(r.error_mg) for r in results if r.error_mg is not None]
            quiet = [v for v in verdicts if v["settle"] in ("skipped", "shortened")]
            table[powder][mode] = {
                "jobs": len(results),
                "robot_s": statistics.fmean(r.total_s for r in results),
                "dispense_s": statistics.fmean(r.durations_s.get("dispense", 0.0) for r in results),
                "abs_error_mg": statistics.fmean(errors) if errors else float("nan"),
                "max_abs_error_mg": max(errors) if errors else float("nan"),
                "ok": sum(r.within_tolerance for r in results) / len(results),
                "steps": statistics.fmean(len(r.dispense_steps) for r in results),
                "steps_heard": len(verdicts),
                "steps_quiet": len(quiet),
                "misses": sum(v["fell_mg"] >= miss_mg for v in quiet),
                "missed_mg": sum(v["fell_mg"] for v in quiet),
            }
    return table


def _print(table: dict[str, dict[str, dict[str, float]]]) -> None:
    print(f"{'powder':9s} {'settle':8s} {'robot s':>8s} {'disp s':>7s} {'|err|':>6s} {'max':>6s} {'ok':>5s} "
          f"{'steps':>5s} {'heard':>5s} {'quiet':>5s} {'miss':>4s} {'missed mg':>9s}")
    for powder, runs in table.items():
        for mode, r in runs.items():
            print(f"{powder:9s} {mode:8s} {r['robot_s']:8.1f} {r['dispense_s']:7.1f} {r['abs_error_mg']:6.2f} "
                  f"{r['max_abs_error_mg']:6.2f} {r['ok']:5.0%} {r['steps']:5.1f} {r['steps_heard']:5.0f} "
                  f"{r['steps_quiet']:5.0f} {r['misses']:4.0f} {r['missed_mg']:9.2f}")
    for mode in next(iter(table.values())):
        rows = [runs[mode] for runs in table.values()]
        print(f"{'mean':9s} {mode:8s} {statistics.fmean(r['robot_s'] for r in rows):8.1f} "
              f"{statistics.fmean(r['dispense_s'] for r in rows):7.1f} "
              f"{statistics.fmean(r['abs_error_mg'] for r in rows):6.2f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2, help="seeds per powder and target")
    parser.add_argument("--powders", default=",".join(POWDERS))
    parser.add_argument("--nothing-fell-mg", type=float, default=None, help="override [audio] nothing_fell_mg")
    parser.add_argument("--listen-s", type=float, default=None, help="override [audio] listen_s")
    parser.add_argument("--miss-mg", type=float, default=0.3, help="a quiet step that let this much fall is a miss")
    parser.add_argument("--modes", default=",".join(MODES))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    configure_logging(json=False, level="ERROR")
    lab = load_lab()
    overrides = {"nothing_fell_mg": args.nothing_fell_mg, "listen_s": args.listen_s}
    audio = lab.audio.model_copy(update={k: v for k, v in overrides.items() if v is not None})
    lab = lab.model_copy(update={"audio": audio})
    table = measure(lab, args.powders.split(","), args.seeds, args.miss_mg, args.modes.split(","))
    print(json.dumps(table, indent=1)) if args.json else _print(table)


if __name__ == "__main__":
    main()
