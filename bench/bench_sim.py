"""Simulated lab speed: one 10-step dispense episode (target ≤ 5 ms) and one rendered frame (≤ 10 ms).

Run: python bench/bench_sim.py
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from powderbot.controller.lab.config import load_lab
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.lab import build_sim_lab
from powderbot.drivers.sim.world import Place


def _median_ms(fn, repeats: int) -> float:  # noqa: ANN001
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times)


def dispense_episode(material, rng: np.random.Generator) -> None:  # noqa: ANN001
    load = physics.scoop(material, physics.StrokeGeometry(40.0, 12.0, 22.4), rng)
    model = physics.DispenseModel(material, load, 10.0, rng)
    for step in range(10):
        model.tilt_to(10.0 + 3.0 * step, 0.25)
        model.shake(6.0, 0.25)


def main() -> None:
    lab = load_lab()
    library = builtin_library()
    rng = np.random.default_rng(0)
    print("simulated lab")
    for name in ("SiO2", "flour"):
        material = library.get(name)
        ms = _median_ms(lambda m=material: dispense_episode(m, rng), 2000)
        print(f"  dispense episode (10 steps, {name:5s}): {ms:.3f} ms   (target ≤ 5 ms)")
    sim = build_sim_lab(lab, library.get("flour"))
    sim.world.tool_place, sim.world.container_place = Place.GRIPPER, Place.STATION
    sim.world.tcp = lab.locations.scoop_start.pose().with_position(0.5125, 0.0, 0.11)
    sim.world.spoon.powder_mm3 = 50.0
    assert sim.world.spoon_visible()
    sim.camera.render()  # ray-casts the static scene once (cached, shared between cameras)
    steady_ms = _median_ms(sim.camera.render_with_depth, 300)
    print(f"  render 640×480 frame + depth, same scoop: {steady_ms:.3f} ms   (target ≤ 10 ms)")
    volumes = iter(np.linspace(20.0, 90.0, 10000))

    def new_scoop() -> None:
        sim.world.spoon.powder_mm3 = float(next(volumes))
        sim.camera.render_with_depth()

    scoop_ms = _median_ms(new_scoop, 100)
    print(f"  first frame of a new scoop (heap re-shaded): {scoop_ms:.3f} ms")
    t0 = time.perf_counter()
    from powderbot.drivers.sim import render

    cam = sim.camera
    render.cast_static_scene(cam.pinhole, (500.0, 0.0), 23.0, 50.0, 40.0, 16.9, np.array([0.8, 0.8, 0.7]))
    print(f"  static scene ray-cast (once per bed height): {(time.perf_counter() - t0) * 1000:.0f} ms")


if __name__ == "__main__":
    main()
