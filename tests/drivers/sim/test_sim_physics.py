"""The scooping and dispensing physics against what geometry and its stated laws require.

Each test names the source of what it checks (geometry, a stated assumption with its range, the
start/stop law of powder flow); none is derived from the paper's results (Fig. 3–5, Tables 2–3).
`tools/physics_mutation.py` shows that each of these fails when the law it guards is changed.
"""

from __future__ import annotations

import numpy as np
import pytest

from powderbot.drivers.lab.heightgrid import ContainerGrid
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.bed import Bed, eqn1_path_mm

LIBRARY = builtin_library()
POWDERS = [m.name for m in LIBRARY.materials]
GRID = ContainerGrid(inner_radius_mm=23.0, depth_mm=40.0, cell_mm=1.0)


@pytest.mark.parametrize("powder", POWDERS)
def test_no_stroke_carries_more_than_the_cavity_plus_a_full_heap(powder: str) -> None:
    # Geometry: a level blade holds at most its cavity and a heap on its outline at the heap angle.
    m = LIBRARY.get(powder)
    bound = physics.carry_bound_mm3(m)
    assert bound == pytest.approx(physics.bowl_volume_mm3() + physics.heap_volume_mm3(physics.heap_angle_deg(m)))
    for pitch in (0.0, 10.0, 20.0, 40.0, 60.0, 80.0):
        for depth in (0.5, 4.0, 10.0, 12.0, 14.0, 20.0, 30.0):
            for chord in (2.0, 10.0, 22.4, 40.0):
                stroke = physics.StrokeGeometry(pitch, depth, chord)
                assert physics.holding_volume_mm3(m, stroke) <= bound * (1.0 + 1e-12), stroke
                assert physics.expected_scoop_volume_mm3(m, stroke) <= bound * (1.0 + 1e-12), stroke
    rng = np.random.default_rng(3)
    deep_flat = physics.StrokeGeometry(10.0, 20.0, 30.0)
    for _ in range(300):  # packing noise and lumps included
        assert physics.scoop(m, deep_flat, rng).volume_mm3(m) <= bound * (1.0 + 1e-12)
    bed = Bed.flat(GRID, 17.0)
    for depth in (13.0, 17.0, 21.0):
        for _ in range(3):
            held = bed.scoop(eqn1_path_mm(-12.5, 0.0, 20.0, depth, 25.0), 20.0, m, rng).load
            assert held.volume_mm3(m) <= bound * (1.0 + 1e-12), depth


@pytest.mark.parametrize("powder", POWDERS)
def test_a_flat_stroke_deep_enough_fills_the_blade_to_the_bound(powder: str) -> None:
    # Geometry: a blade drawn flat (≤ 20°, no pitch loss) under a full heap's depth leaves full.
    m = LIBRARY.get(powder)
    stroke = physics.StrokeGeometry(physics.PITCH_SHEDDING_FROM_DEG, physics.DEPTH_FULL_HEAP_MM, 40.0)
    assert physics.expected_scoop_volume_mm3(m, stroke) == pytest.approx(physics.carry_bound_mm3(m), rel=1e-3)


@pytest.mark.parametrize("powder", POWDERS)
def test_a_deeper_stroke_loads_a_taller_heap_up_to_the_full_one(powder: str) -> None:
    # The depth assumption (docs/simulation.md, exponent 0.3–1.5 > 0): the heap a stroke loads grows
    # with its penetration until it is the full heap; it never shrinks with depth.
    m = LIBRARY.get(powder)
    depths = [4.0, 6.0, 8.0, 10.0, 12.0, physics.DEPTH_FULL_HEAP_MM]
    volumes = [physics.expected_scoop_volume_mm3(m, physics.StrokeGeometry(40.0, d, 40.0)) for d in depths]
    assert all(b > a * 1.005 for a, b in zip(volumes, volumes[1:], strict=False)), volumes
    deeper = physics.expected_scoop_volume_mm3(m, physics.StrokeGeometry(40.0, 2.0 * physics.DEPTH_FULL_HEAP_MM, 40.0))
    assert deeper == pytest.approx(volumes[-1], rel=1e-3)


@pytest.mark.parametrize("powder", ["SiO2", "sugar", "semolina", "flour"])
def test_an_avalanche_stops_where_the_tilted_blade_holds_its_load(powder: str) -> None:
    # Start/stop law (powder-physics notes): flow starts past the hysteresis and stops at the angle
    # that still holds the load; at the reference speed nothing overruns, so what stays on the spoon
    # is, on average over the quanta, what the tilted blade holds.
    m = LIBRARY.get(powder)
    full = physics.carry_bound_mm3(m)
    for tilt in (20.0, 30.0, 40.0):
        hold = physics.dispense_capacity_mm3(m, tilt)
        left = []
        for seed in range(40):
            model = physics.DispenseModel(m, physics.SpoonLoad(full), 0.0, np.random.default_rng(seed))
            model.tilt_to(tilt, physics.REFERENCE_VELOCITY)
            left.append(model.load.powder_mm3)
        if physics.dispense_capacity_mm3(m, tilt - m.hysteresis_deg) < full:  # past the start angle
            assert float(np.mean(left)) == pytest.approx(hold, rel=0.08, abs=1.0), (tilt, hold)


def test_a_level_spoon_holds_what_the_fullest_stroke_carries() -> None:
    # The same bound both ways: a load a blade can carry is one it can hold level.
    for m in LIBRARY.materials:
        assert physics.dispense_capacity_mm3(m, 0.0) == pytest.approx(physics.carry_bound_mm3(m))
