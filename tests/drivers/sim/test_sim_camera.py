"""The simulated D405 renders the scene: geometry, light and colour decide what the estimator sees."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from powderbot.controller.lab.config import load_lab
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.settings import SimCameraSettings
from powderbot.drivers.sim import render
from powderbot.drivers.sim.camera import SimCamera
from powderbot.drivers.sim.lab import SimLab, build_sim_lab
from powderbot.drivers.sim.world import Place
from powderbot.models.fill import estimate_fill

LAB = load_lab()
LIFTED = (0.5125, 0.0, 0.110)  # where the scoop leaves the blade for the camera (L = 25 mm)


def _sim(material: str = "semolina", volume_mm3: float = 0.0, lux: float | None = None, **kw: Any) -> SimLab:
    sim = build_sim_lab(LAB, builtin_library().get(material), lux=lux, **kw)
    world = sim.world
    world.tool_place, world.container_place = Place.GRIPPER, Place.STATION
    world.tcp = LAB.locations.scoop_start.pose().with_position(*LIFTED)
    world.spoon.powder_mm3 = volume_mm3
    return sim


def _p_fill(sim: SimLab) -> float:
    cam = LAB.camera
    return estimate_fill(sim.camera.render(), cam.spoon_roi, cam.container_roi, LAB.fill.tau_colour).p_fill


def _powder_px(frame: np.ndarray, empty: np.ndarray) -> int:
    """Pixels of the spoon ROI that the load changed from the empty spoon's frame."""
    x, y, w, h = LAB.camera.spoon_roi.as_tuple()
    diff = np.abs(frame[y : y + h, x : x + w].astype(int) - empty[y : y + h, x : x + w].astype(int)).sum(-1)
    return int((diff > 40).sum())


def test_more_powder_on_the_spoon_renders_a_larger_powder_area() -> None:
    empty = _sim().camera.render()
    areas = [_powder_px(_sim(volume_mm3=v).camera.render(), empty) for v in (5.0, 20.0, 60.0)]
    assert areas[0] < areas[1] < areas[2]
    fills = [_p_fill(_sim(volume_mm3=v)) for v in (5.0, 20.0, 60.0)]
    assert fills == sorted(fills) and fills[2] > fills[0] + 5.0


def test_a_heap_is_at_most_as_steep_as_the_powders_heap_angle() -> None:
    x, y, blade, top = render.heap_surface_mm(120.0, 35.0, 11.5, 6.0, 2.7)  # fills the 66 mm³ cavity
    held = float(np.maximum(top - blade, 0).sum() * render.SPLAT_STEP_MM**2)
    assert held == pytest.approx(120.0, rel=0.02)
    gy, gx = np.gradient(top, render.SPLAT_STEP_MM)
    covered = (top - blade) > 0.5  # the powder's own surface, not the cavity's steel wall
    assert np.percentile(np.hypot(gx, gy)[covered], 99) <= np.tan(np.radians(35.0)) * 1.5


def test_a_small_load_sits_in_the_cavity_below_the_rim() -> None:
    x, y, blade, top = render.heap_surface_mm(20.0, 35.0, 11.5, 6.0, 2.7)
    powder = (top - blade) > 0.0
    assert float(top[powder].max()) < 0.0 and float(blade.min()) == pytest.approx(-2.7, abs=0.05)


def test_lumps_show_on_the_spoon() -> None:
    plain = _sim("flour", 20.0)
    lumpy = _sim("flour", 20.0)
    lumpy.world.spoon.lumps_mg = [8.0, 6.0]
    empty = _sim("flour").camera.render()
    assert _powder_px(lumpy.camera.render(), empty) > _powder_px(plain.camera.render(), empty)


def test_brighter_light_raises_brightness_when_exposure_cannot_compensate() -> None:
    fixed = SimCameraSettings(exposure_max_ms=0.2, gain_max=1.0)
    means = []
    for lux in (40.0, 130.0, 700.0):
        sim = _sim(volume_mm3=30.0, lux=lux)
        sim.camera = SimCamera(sim.world, sim.clock, LAB.camera, fixed.model_copy(update={"lux": lux}))
        means.append(float(sim.camera.render().mean()))
    assert means[0] < means[1] < means[2]


def test_auto_exposure_follows_illuminance_and_dim_light_is_noisier() -> None:
    exposures, noise = [], []
    for lux in (40.0, 700.0):
        cam = _sim(volume_mm3=30.0, lux=lux).camera
        exp = cam.exposure()
        exposures.append(exp.exposure_ms * exp.gain)
        a, b = cam.render().astype(float), cam.render().astype(float)
        noise.append(float(np.std(a[400:470, 20:120] - b[400:470, 20:120])))  # the bench: flat, static
    assert exposures[0] > 5 * exposures[1]
    assert noise[0] > noise[1]


def test_shadows_move_with_illuminance() -> None:
    """Switching fixtures on moves the spatula's and the wall's shadows on the bed."""
    frames = [_sim(volume_mm3=30.0, lux=lux).camera.render().astype(float) for lux in (40.0, 700.0)]
    x, y, w, h = 150, 350, 200, 90  # the visible bed
    bed = [f[y : y + h, x : x + w].mean(-1) for f in frames]
    dark = [(b < np.median(b) - 25).mean() for b in bed]
    assert dark[0] > dark[1] + 0.05  # one fixture casts hard shadows, six fill them in


def test_depth_is_aligned_millimetres_nearer_at_the_bowl_than_at_the_bench() -> None:
    sim = _sim(volume_mm3=30.0)

    async def one() -> object:
        return await sim.camera.frame()

    frame = asyncio.run(one())
    depth = frame.depth_mm  # type: ignore[attr-defined]
    assert depth is not None and depth.shape == frame.color_bgr.shape[:2] and depth.dtype == np.float32  # type: ignore[attr-defined]
    u, v, z = sim.camera.pinhole.project(np.array([[512.5, 0.0, 110.0]]))
    blade = depth[int(v[0]), int(u[0])]
    assert 65.0 < blade < 80.0  # the camera stands 70 mm from the blade
    bench = depth[470, 30]
    assert bench > blade + 20.0
    bed = depth[390, 300]
    assert blade < bed < bench


def test_rois_cover_the_spoon_and_the_bed_as_seen() -> None:
    cam = _sim().camera
    corners = np.array([[512.5 + sx * 6, sy * 3, 110.0] for sx in (-1, 1) for sy in (-1, 1)])
    u, v, _ = cam.pinhole.project(corners)
    x, y, w, h = LAB.camera.spoon_roi.as_tuple()
    assert (u > x).all() and (u < x + w).all() and (v > y).all() and (v < y + h).all()
    scene = cam._scene(cam._bed_key_mm())
    x, y, w, h = LAB.camera.container_roi.as_tuple()
    bed_z = LAB.container.bottom_z_m * 1000.0 + cam.world.surface_height_mm()
    roi_z = scene.points_mm[y : y + h, x : x + w, 2]
    assert np.allclose(roi_z, round(bed_z, 1), atol=0.2)


def test_an_empty_container_shows_its_floor_not_the_powder() -> None:
    full, empty = _sim("semolina"), _sim("semolina", fill_height_mm=0.0)
    cam = LAB.camera
    ref_full = estimate_fill(full.camera.render(), cam.spoon_roi, cam.container_roi).reference_lab
    ref_empty = estimate_fill(empty.camera.render(), cam.spoon_roi, cam.container_roi).reference_lab
    assert np.linalg.norm(np.subtract(ref_full, ref_empty)) > 15.0
