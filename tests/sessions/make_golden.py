"""Regenerate the golden sessions in tests/sessions/ from the simulated lab.

    python tests/sessions/make_golden.py            # all of them
    python tests/sessions/make_golden.py flour_over_then_ok --policy scripted:proportional

Each scenario is a fixed material, target, seed and lab tweak, recorded with the lab's policy
(default: the shipped ONNX model, embedded in the session so a retrained model does not stale it).
Run it after a deliberate change of the controller's behaviour, check the new traces in
`tests/controller/sessions/test_replay.py`'s expectations, and commit the sessions with the change.
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from powderbot.controller.controller import WeighingController
from powderbot.controller.lab.config import LabConfig, load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.lab.logs import configure_logging
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest, JobResult
from powderbot.controller.scoop_planner import check_planner_setup
from powderbot.controller.sessions.record import start_recording
from powderbot.drivers.clock import LoopClock, run_fast
from powderbot.drivers.devices import Devices
from powderbot.drivers.lab.materials import library_with

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Scenario:
    name: str
    material: str
    target_mg: float
    seed: int
    description: str
    fill_height_mm: float | None = None
    stall_scale_after_step: int | None = None  # set the sim scale's `stalled` after this dispense step


SCENARIOS = (
    Scenario(
        "sugar_ok", "sugar", 20.0, 0, "free-flowing powder: over-scoops at 40–50°, accepted at 55°, dispensed fast"
    ),
    Scenario("flour_over_then_ok", "flour", 20.0, 2, "cohesive powder: over-scoops at 40° and 45°, accepted at 50°"),
    Scenario("depleted", "sugar", 20.0, 0, "depleted container (2 mm of powder)", fill_height_mm=2.0),
    Scenario(
        "scale_fault",
        "NaCl",
        20.0,
        1,
        "scale stops answering after the first dispense step",
        stall_scale_after_step=1,
    ),
)


async def record(scenario: Scenario, out: Path, policy_spec: str | None = None) -> JobResult:
    """Run one scenario on the simulated lab with recording on; returns the job's result."""
    # A recorded session scoops with Algorithm 2: the planner's height maps are not recorded yet.
    lab: LabConfig = check_planner_setup(load_lab(), recording=True)
    spec = policy_spec or lab.dispense.policy_model
    material = library_with(None).get(scenario.material)
    request = JobRequest(material.name, scenario.target_mg, seed=scenario.seed, id=f"golden-{scenario.name}")
    sim_devices = build_devices(lab, material, LoopClock(), seed=scenario.seed, fill_height_mm=scenario.fill_height_mm)
    devices = start_recording(
        sim_devices,
        out,
        lab,
        material,
        request,
        spec,
        embed_policy=True,
        scenario={
            "name": scenario.name,
            "description": scenario.description,
            "fill_height_mm": scenario.fill_height_mm,
            "stall_scale_after_step": scenario.stall_scale_after_step,
        },
    )
    controller = WeighingController(lab, devices, load_policy(spec))
    injector = None
    if scenario.stall_scale_after_step is not None:
        injector = asyncio.create_task(_stall_after(controller, devices, scenario.stall_scale_after_step))
    try:
        result = await controller.run_job(request)
    finally:
        if injector is not None:
            injector.cancel()
        await devices.close()
    devices.record_result(result)
    return result


async def _stall_after(controller: WeighingController, devices: Devices, steps: int) -> None:
    queue = controller.events.subscribe()
    while True:
        event = await queue.get()
        if event.kind == "dispense_step" and event.data["index"] >= steps:
            assert devices.sim is not None
            devices.sim.scale.stalled = True
            return


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help=f"scenarios (default all: {', '.join(s.name for s in SCENARIOS)})")
    parser.add_argument("--policy", default=None, help="policy spec (default: the lab file's)")
    parser.add_argument("--out", type=Path, default=HERE, help="folder of the sessions (default tests/sessions)")
    args = parser.parse_args(argv)
    configure_logging(json=False, level="ERROR")
    chosen = [s for s in SCENARIOS if not args.names or s.name in args.names]
    unknown = set(args.names) - {s.name for s in SCENARIOS}
    if unknown:
        parser.error(f"unknown scenarios: {', '.join(sorted(unknown))}")
    for scenario in chosen:
        folder = args.out / scenario.name
        shutil.rmtree(folder, ignore_errors=True)
        result = run_fast(record(scenario, folder, args.policy))
        size_kb = sum(f.stat().st_size for f in folder.iterdir()) / 1024
        verdicts = ", ".join(f"{a.pitch_deg:g}°/{a.depth_mm:g}mm {a.verdict}" for a in result.scoop_attempts)
        print(
            f"{scenario.name}: {result.outcome.value} final={result.final_mg} [{verdicts}] "
            f"{len(result.dispense_steps)} steps, {size_kb:.0f} kB"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
