"""The simulated powder bed (drivers/sim/bed.py) and the real depth → height-map conversion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from powderbot.drivers.lab.heightgrid import CameraPose, ContainerGrid, PinholeIntrinsics
from powderbot.drivers.lab.materials import Material, builtin_library
from powderbot.drivers.realsense.heightmap import height_map_from_depth
from powderbot.drivers.sim.bed import Bed, eqn1_path_mm, render_depth_mm

GRID = ContainerGrid(inner_radius_mm=23.0, depth_mm=40.0, cell_mm=1.0)
INTRINSICS = PinholeIntrinsics(320, 240, 220.0, 220.0, 160.0, 120.0)


def material(name: str = "flour") -> Material:
    return builtin_library().get(name)


def centre_stroke(depth_mm: float = 15.0) -> np.ndarray:
    return eqn1_path_mm(-12.5, 0.0, 20.0, depth_mm, 25.0)


@pytest.mark.parametrize("name", ["SiO2", "NaCl", "flour"])
def test_a_scoop_removes_exactly_what_the_spoon_holds(name: str) -> None:
    m = material(name)
    bed = Bed.flat(GRID, 17.0)
    rng = np.random.default_rng(1)
    for _ in range(5):
        before = bed.volume_mm3()
        result = bed.scoop(centre_stroke(), 40.0, m, rng)
        removed = before - bed.volume_mm3()
        assert result.taken_mm3 > 1.0
        assert removed == pytest.approx(result.taken_mm3, rel=1e-9, abs=1e-6)
        assert result.load.volume_mm3(m) == pytest.approx(result.taken_mm3, rel=1e-9, abs=1e-6)
        assert result.taken_mm3 <= result.swept_volume_mm3 + 1e-9


def test_settling_leaves_no_slope_steeper_than_the_angle_of_repose_and_conserves_volume() -> None:
    m = material("NaCl")
    bed = Bed.flat(GRID, 10.0)
    bed.height_mm[bed.mask & (np.abs(GRID.centres_mm()[0]) < 4.0)] += 15.0  # a vertical-walled ridge
    before = bed.volume_mm3()
    assert bed.max_slope_excess_mm(m.angle_of_repose_deg) > 5.0
    bed.settle(m.angle_of_repose_deg)
    assert bed.volume_mm3() == pytest.approx(before, rel=1e-9)
    assert bed.max_slope_excess_mm(m.angle_of_repose_deg) <= 2e-3
    # ... and it settled only as far as the angle allows: a steeper powder keeps a taller ridge.
    steep = Bed.flat(GRID, 10.0)
    steep.height_mm[steep.mask & (np.abs(GRID.centres_mm()[0]) < 4.0)] += 15.0
    steep.settle(60.0)
    assert steep.height_mm.max() > bed.height_mm.max() + 1.0


def test_the_trench_after_a_stroke_is_settled() -> None:
    m = material("semolina")  # keeps bowl and heap at 40°, so the stroke takes enough to leave a trench
    bed = Bed.flat(GRID, 17.0)
    bed.scoop(centre_stroke(), 40.0, m, np.random.default_rng(0))
    assert bed.max_slope_excess_mm(m.angle_of_repose_deg) <= 2e-3
    x, y = GRID.centres_mm()
    centre = bed.height_mm[(np.abs(x) < 2) & (np.abs(y) < 2)].mean()
    aside = bed.height_mm[bed.mask & (np.abs(x) < 2) & (np.abs(y - 15.0) < 2)].mean()
    assert centre < aside - 0.1 < 17.0  # a (settled, shallow) trench where the blade passed


def test_a_deeper_stroke_sweeps_and_removes_more() -> None:
    m = material("semolina")
    swept, taken = [], []
    for depth in (6.0, 10.0, 15.0):
        bed = Bed.flat(GRID, 17.0)
        swept.append(bed.swept(centre_stroke(depth), 40.0).swept_volume_mm3)
        before = bed.volume_mm3()
        bed.scoop(centre_stroke(depth), 40.0, m, np.random.default_rng(3))  # same packing draw each time
        taken.append(before - bed.volume_mm3())
    assert swept[0] < swept[1] < swept[2]
    assert taken[0] < taken[1] < taken[2]


def test_the_swept_volume_matches_the_parabola_on_a_flat_bed() -> None:
    # Edge 3 mm above a 17 mm bed, 15 mm deep: under the surface the parabola's segment is ⅔·chord·depth.
    bed = Bed.flat(GRID, 17.0)
    region = bed.swept(centre_stroke(15.0), 40.0)
    t = np.roots([4 * 15.0, -4 * 15.0, 3.0])  # where 20 − 60 t(1 − t) = 17
    chord = abs(t[0] - t[1]) * 25.0
    expected = 6.0 * (2.0 / 3.0) * chord * 12.0
    assert region.penetration_mm == pytest.approx(12.0, abs=0.05)
    assert region.chord_mm == pytest.approx(chord, abs=0.6)
    assert region.swept_volume_mm3 == pytest.approx(expected, rel=0.12)


def test_walls_hold_no_powder_and_a_tilted_bed_below_the_aor_stays() -> None:
    bed = Bed.tilted(GRID, 17.0, 15.0, 0.0)
    assert not bed.height_mm[~bed.mask].any()
    before = bed.height_mm.copy()
    bed.settle(material("flour").angle_of_repose_deg)
    assert np.abs(bed.height_mm - before).max() < 1e-9
    assert bed.volume_mm3() == pytest.approx(17.0 * bed.mask.sum(), rel=0.01)


def test_depth_render_is_nearer_above_a_heap() -> None:
    bed = Bed.flat(GRID, 12.0)
    bed.deposit(600.0, 8.0, 0.0, material("flour").angle_of_repose_deg)
    pose = CameraPose.looking_down(150.0)
    depth = render_depth_mm(bed, INTRINSICS, pose)

    def pixel(x_mm: float, y_mm: float, z_mm: float) -> tuple[int, int]:
        p_cam = pose.rotation.T @ (np.array([x_mm, y_mm, z_mm]) - pose.translation_mm)
        return (
            int(round(INTRINSICS.cy_px + INTRINSICS.fy_px * p_cam[1] / p_cam[2])),
            int(round(INTRINSICS.cx_px + INTRINSICS.fx_px * p_cam[0] / p_cam[2])),
        )

    heap = depth[pixel(8.0, 0.0, float(bed.height_at_mm(8.0, 0.0)))]
    flat = depth[pixel(-12.0, 0.0, float(bed.height_at_mm(-12.0, 0.0)))]
    assert heap < flat - 2.0
    assert heap == pytest.approx(150.0 - float(bed.height_at_mm(8.0, 0.0)), abs=0.3)
    assert depth.max() == pytest.approx(153.0, abs=0.5)  # the table beyond the container
    assert depth.min() == pytest.approx(110.0, abs=0.5)  # the rim's top, 40 mm up


@pytest.mark.parametrize("tilt_deg", [0.0, 20.0])
def test_height_map_from_depth_recovers_the_bed_and_masks_the_walls(tilt_deg: float) -> None:
    bed = Bed.tilted(GRID, 17.0, 12.0, 30.0)
    bed.crater(-5.0, 4.0, 6.0, 5.0, material("pectin").angle_of_repose_deg)
    pose = CameraPose.looking_down(150.0, y_mm=-40.0 * math.sin(math.radians(tilt_deg)), tilt_deg=tilt_deg)
    depth = render_depth_mm(bed, INTRINSICS, pose)
    hm = height_map_from_depth(depth, INTRINSICS, pose, GRID)
    # The rim (40 mm up) is in the frame but never in the map; nothing outside the inner radius is valid.
    assert (depth > 0).sum() > 0.9 * depth.size
    x, y = GRID.centres_mm()
    assert not hm.valid[np.hypot(x, y) > GRID.inner_radius_mm - 1.0].any()
    assert np.isnan(hm.height_mm[~hm.valid]).all()
    assert hm.valid.sum() > 0.8 * bed.mask.sum()
    err = hm.height_mm[hm.valid] - bed.height_mm[hm.valid]
    assert np.sqrt(np.mean(err**2)) < 0.3
    assert np.nanmax(hm.height_mm) < bed.height_mm.max() + 0.5


def test_height_map_rejects_a_frame_of_the_wrong_size() -> None:
    with pytest.raises(ValueError, match="does not match"):
        height_map_from_depth(np.zeros((10, 10)), INTRINSICS, CameraPose.looking_down(150.0), GRID)
