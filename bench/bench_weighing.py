"""One whole simulated weighing on simulated time: wall time (target ≤ 0.5 s) and the event loop's
worst lag during it (target ≤ 5 ms), per powder.

Run: python bench/bench_weighing.py  (logging at WARNING: the per-sample info lines would measure the
terminal, not the controller)
"""

from __future__ import annotations

import asyncio
import time

from powderbot.controller.controller import WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.lab.logs import configure_logging
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest
from powderbot.controller.scoop_planner import build_scoop_planner
from powderbot.drivers.clock import FastForwardLoop, LoopClock, run_fast
from powderbot.drivers.lab.materials import builtin_library


async def one_weighing(material: str, seed: int) -> tuple[float, float, float, str]:
    lab = load_lab()
    powder = builtin_library().get(material)
    devices = build_devices(lab, powder, LoopClock(), seed=seed)
    planner = build_scoop_planner(lab, powder, devices, seed)  # the lab file's planner, as `weigh` builds it
    controller = WeighingController(
        lab, devices, load_policy(lab.dispense.policy_model), EventBus(log_events=False), scoop_planner=planner
    )
    loop = asyncio.get_running_loop()
    assert isinstance(loop, FastForwardLoop)
    await controller.power_on_if_needed()  # connect devices (setup, not part of the weighing)
    loop.reset_lag()
    t0 = time.perf_counter()
    result = await controller.run_job(JobRequest(material, 15.0))
    wall = time.perf_counter() - t0
    # The longest stretch of wall time between two polls of the loop: how long any other task
    # (the sampler, an HTTP request) could have had to wait.
    return wall, loop.max_turn_wall_s, result.total_s, result.outcome.value


def main() -> None:
    configure_logging(json=False, level="WARNING")
    print("whole weighing, 15 mg, simulated time (wall s / worst loop lag ms / robot s / outcome)")
    wall, lag, _, _ = run_fast(one_weighing("sugar", 99))
    print(
        f"  (first job in the process, one-time imports and warm-up: {wall:.3f} s, lag {lag * 1000:.1f} ms)"
    )
    walls = []
    for material in ("SiO2", "sugar", "NaCl", "semolina", "NaHCO3", "pectin", "flour"):
        wall, lag, robot, outcome = run_fast(one_weighing(material, 1))
        walls.append(wall)
        print(f"  {material:9s} {wall:6.3f} s   lag {lag * 1000:6.2f} ms   robot {robot:6.1f} s   {outcome}")
    print(
        f"  worst wall time {max(walls):.3f} s (target ≤ 0.5 s); robot/wall speed-up "
        f"≈ {robot / wall:.0f}× for the last job"
    )


if __name__ == "__main__":
    main()
