"""Algorithm 1's sampler against the simulated camera, on simulated time."""

from __future__ import annotations

import asyncio

import pytest

from powderbot.controller.fill_sampler import FillSample, FillSampler
from powderbot.controller.lab.config import load_lab
from powderbot.drivers.errors import DeviceTimeout
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim.lab import SimLab, build_sim_lab
from powderbot.drivers.sim.world import Place

pytestmark = pytest.mark.simtime
_SHIPPED = load_lab()
# These tests pin the interval sampling of the authors' code; the "still" sampling is
# tests/controller/test_throughput.py's.
LAB = _SHIPPED.model_copy(update={"fill": _SHIPPED.fill.model_copy(update={"sampling": "interval"})})


def _loaded_spoon(volume_mm3: float) -> SimLab:
    sim = build_sim_lab(LAB, builtin_library().get("semolina"))
    world = sim.world
    world.tool_place, world.container_place = Place.GRIPPER, Place.STATION
    # Where the scoop leaves the blade for the camera: the stroke's end (L = 25 mm), lifted 40 mm.
    world.tcp = LAB.locations.scoop_start.pose().with_position(0.5125, 0.0, 0.11)
    world.spoon.powder_mm3 = volume_mm3
    return sim


async def test_n_samples_at_the_update_interval_from_the_sim_camera() -> None:
    sim = _loaded_spoon(110.0)
    samples: list[FillSample] = []
    sampler = FillSampler(sim.camera, sim.clock, LAB.fill, LAB.camera, on_sample=samples.append)
    t0 = sim.clock.now()
    measurement = await sampler.measure()
    assert len(measurement.samples) == LAB.fill.samples == len(samples)
    gaps = [b.timestamp_s - a.timestamp_s for a, b in zip(samples, samples[1:], strict=False)]
    assert all(g == pytest.approx(LAB.fill.update_interval_s, abs=0.05) for g in gaps)
    assert samples[0].timestamp_s - t0 == pytest.approx(LAB.fill.update_interval_s, abs=0.05)
    assert 16.0 < measurement.p_fill < 28.0  # 110 mm³ reads as an acceptable scoop
    assert len({round(s.p_fill, 3) for s in samples}) > 1  # frames differ; the mean is a real average


async def test_a_fuller_spoon_reads_fuller() -> None:
    readings = []
    for volume in (10.0, 110.0, 200.0):
        sim = _loaded_spoon(volume)
        readings.append((await FillSampler(sim.camera, sim.clock, LAB.fill, LAB.camera).measure()).p_fill)
    assert readings == sorted(readings) and readings[0] < LAB.scoop.t_empty < readings[1]


async def test_cancelling_a_measurement_leaves_no_task_behind() -> None:
    sim = _loaded_spoon(50.0)
    before = len(asyncio.all_tasks())
    task = FillSampler(sim.camera, sim.clock, LAB.fill, LAB.camera).start()
    await sim.clock.sleep(LAB.fill.update_interval_s * 2.5)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert len(asyncio.all_tasks()) == before


async def test_a_stalled_sim_camera_times_out_naming_the_camera() -> None:
    sim = _loaded_spoon(50.0)
    sim.camera.stalled = True
    with pytest.raises(DeviceTimeout, match="sim camera"):
        await FillSampler(sim.camera, sim.clock, LAB.fill, LAB.camera).measure()


async def test_the_camera_streams_at_its_frame_rate() -> None:
    sim = _loaded_spoon(50.0)
    frames = []
    async for frame in sim.camera.stream():
        frames.append(frame)
        if len(frames) == 4:
            break
    gaps = [b.timestamp_s - a.timestamp_s for a, b in zip(frames, frames[1:], strict=False)]
    assert all(g == pytest.approx(1 / 30, rel=1e-6) for g in gaps)
    assert [f.index for f in frames] == [1, 2, 3, 4]
