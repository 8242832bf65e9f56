"""The fill sampler (Algorithm 1 as a task) against a scripted camera, on simulated time.

On a FastForwardLoop robot time costs no wall time and no other process can stretch it: the
sampler's schedule is pinned exactly, however busy the machine (a 1000× wall clock was not).
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterable
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from powderbot.controller.fill_sampler import FillSample, FillSampler, vote
from powderbot.controller.lab.config import FillConfig
from powderbot.controller.scoop_loop import ScoopVerdict
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.errors import ConfigError, DeviceTimeout
from powderbot.drivers.lab.geometry import CameraConfig
from powderbot.drivers.protocols import Camera, Frame

CAMERA = CameraConfig()  # 640×480, the authors' ROIs
SPOON_AREA = CAMERA.spoon_roi.w * CAMERA.spoon_roi.h  # 4950
POWDER_BGR = (123, 153, 197)
BACKGROUND_BGR = (40, 30, 20)
DT = 2.0

pytestmark = pytest.mark.simtime


def fill_frame(p_fill: float, low_confidence: bool = False, width: int = 640, height: int = 480) -> np.ndarray:
    """A frame whose spoon ROI holds one connected powder region of exactly p_fill % of its area."""
    image = np.full((height, width, 3), BACKGROUND_BGR, np.uint8)
    x, y, w, h = CAMERA.container_roi.as_tuple()
    image[y : y + h, x : x + w] = POWDER_BGR
    if low_confidence:
        image[y : y + h, x : x + w // 2] = BACKGROUND_BGR
    x, y, w, h = CAMERA.spoon_roi.as_tuple()
    spoon = image[y : y + h, x : x + w].reshape(-1, 3)  # a copy: write back below
    spoon[: round(p_fill / 100 * SPOON_AREA)] = POWDER_BGR  # row-major prefix: one component
    image[y : y + h, x : x + w] = spoon.reshape(h, w, 3)
    return image


class ScriptedCamera:
    """Serves the script in order, then repeats its last item: an image, 'drop' or 'stall'."""

    name = "test-camera"

    def __init__(self, clock: LoopClock, script: Iterable[np.ndarray | str]) -> None:
        self.clock = clock
        self.script = list(script)
        self.calls = 0
        self.delivered = 0
        self.called = asyncio.Event()

    async def connect(self) -> None: ...
    async def close(self) -> None: ...

    async def frame(self, timeout_s: float = 1.0) -> Frame:
        item = self.script[min(self.calls, len(self.script) - 1)]
        self.calls += 1
        self.called.set()
        if isinstance(item, str) and item == "drop":
            await self.clock.sleep(timeout_s)
            raise DeviceTimeout(self.name, f"no frame within {timeout_s} s")
        if isinstance(item, str) and item == "stall":
            await asyncio.Event().wait()  # a driver that never gives up
        self.delivered += 1
        assert not isinstance(item, str), item  # a script holds images, "drop" and "stall"
        return Frame(index=self.delivered, timestamp_s=self.clock.now(), color_bgr=item)


class RecordingClock(LoopClock):
    def __init__(self) -> None:
        super().__init__()
        self.sleeps: list[float] = []

    async def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        await super().sleep(seconds)


def config(**overrides: Any) -> FillConfig:
    values = dict(update_interval_s=DT, samples=5, frame_timeout_s=2.0, max_frame_retries=2, sampling="interval")
    return FillConfig(**{**values, **overrides})


FILLS = [10.0, 20.0, 30.0, 40.0, 50.0]


def test_scripted_camera_is_a_camera() -> None:
    assert isinstance(ScriptedCamera(LoopClock(), []), Camera)


async def test_returns_the_mean_of_n_samples_taken_delta_t_apart() -> None:
    clock = RecordingClock()
    camera = ScriptedCamera(clock, [fill_frame(p) for p in FILLS])
    seen: list[FillSample] = []
    start = clock.now()
    result = await FillSampler(camera, clock, config(), CAMERA, seen.append).measure()
    assert result.p_fill == pytest.approx(30.0)
    assert [s.p_fill for s in result.samples] == pytest.approx(FILLS)
    assert [s.index for s in seen] == [0, 1, 2, 3, 4]
    times = [start] + [s.timestamp_s for s in seen]
    assert all(later - earlier >= DT - 1e-3 for earlier, later in zip(times, times[1:], strict=False))
    # On simulated time a frame costs no robot time: the sampler sleeps exactly Δt before each sample.
    assert clock.sleeps == pytest.approx([DT] * 5)
    assert camera.calls == 5


async def test_each_sample_is_logged_as_fill_sample() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, [fill_frame(p) for p in FILLS])
    with capture_logs() as logs:
        await FillSampler(camera, clock, config(), CAMERA).measure()
    events = [e for e in logs if e["event"] == "fill_sample"]
    assert [e["index"] for e in events] == [0, 1, 2, 3, 4]
    assert [e["p_fill"] for e in events] == pytest.approx(FILLS)
    assert all(e["camera"] == "test-camera" and e["low_confidence"] is False for e in events)


async def test_async_on_sample_callbacks_are_awaited() -> None:
    clock = LoopClock()
    seen: list[int] = []

    async def on_sample(sample: FillSample) -> None:
        await clock.sleep(0.01)
        seen.append(sample.index)

    camera = ScriptedCamera(clock, [fill_frame(20.0)])
    await FillSampler(camera, clock, config(samples=3), CAMERA, on_sample).measure()
    assert seen == [0, 1, 2]


async def test_vote_returns_the_median_of_the_winning_class() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, [fill_frame(p) for p in (10.0, 20.0, 22.0, 24.0, 40.0)])
    sampler = FillSampler(camera, clock, config(reduce="vote"), CAMERA, t_empty=16.0, t_clumps=28.0)
    result = await sampler.measure()
    assert result.p_fill == pytest.approx(22.0, abs=0.02)
    assert (result.fill_class, result.reduce) == (ScoopVerdict.ACCEPTED, "vote")


def test_vote_without_a_majority_falls_back_to_the_overall_median() -> None:
    assert vote([10.0, 12.0, 20.0, 30.0, 35.0], 16.0, 28.0) == (20.0, ScoopVerdict.ACCEPTED)
    assert vote([10.0, 12.0, 14.0, 30.0, 35.0], 16.0, 28.0) == (12.0, ScoopVerdict.UNDER)


def test_vote_needs_thresholds() -> None:
    clock = LoopClock()
    with pytest.raises(ValueError, match="t_empty and t_clumps"):
        FillSampler(ScriptedCamera(clock, []), clock, config(reduce="vote"), CAMERA)


async def test_mean_is_classified_when_thresholds_are_given() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, [fill_frame(10.0)])
    result = await FillSampler(camera, clock, config(), CAMERA, t_empty=16.0, t_clumps=28.0).measure()
    assert result.fill_class is ScoopVerdict.UNDER


async def test_a_dropped_frame_is_logged_and_retried() -> None:
    clock = LoopClock()
    frames = [fill_frame(p) for p in FILLS]
    camera = ScriptedCamera(clock, [frames[0], "drop", *frames[1:]])
    with capture_logs() as logs:
        result = await FillSampler(camera, clock, config(), CAMERA).measure()
    assert result.p_fill == pytest.approx(30.0)
    assert camera.calls == 6
    dropped = [e for e in logs if e["event"] == "fill_frame_dropped"]
    assert len(dropped) == 1 and dropped[0]["sample"] == 1 and dropped[0]["log_level"] == "warning"


async def test_a_late_frame_from_a_driver_that_never_times_out_is_retried() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, ["stall", fill_frame(20.0)])
    result = await FillSampler(camera, clock, config(samples=2), CAMERA).measure()
    assert result.p_fill == pytest.approx(20.0)
    assert camera.calls == 3


async def test_a_stalled_camera_raises_a_device_timeout_naming_it() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, [fill_frame(20.0), "stall"])
    with pytest.raises(DeviceTimeout, match="test-camera") as info:
        await FillSampler(camera, clock, config(max_frame_retries=2), CAMERA).measure()
    assert info.value.device == "test-camera"
    assert "fill sample 2/5 in 3 attempts" in str(info.value)
    assert camera.calls == 1 + 3


async def test_a_camera_that_keeps_timing_out_gives_up_after_the_retries() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, ["drop"])
    with pytest.raises(DeviceTimeout, match="test-camera"):
        await FillSampler(camera, clock, config(max_frame_retries=0), CAMERA).measure()
    assert camera.calls == 1


async def test_cancelling_mid_buffer_leaves_no_task_behind() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, [fill_frame(20.0)])
    two_taken = asyncio.Event()

    def on_sample(sample: FillSample) -> None:
        if sample.index == 1:
            two_taken.set()

    sampler = FillSampler(camera, clock, config(), CAMERA, on_sample)
    task = sampler.start()
    await asyncio.wait_for(two_taken.wait(), timeout=5)
    await sampler.cancel()
    assert task.cancelled()
    assert asyncio.all_tasks() == {asyncio.current_task()}
    assert camera.calls == 2
    result = await sampler.measure()  # the sampler is usable again
    assert len(result.samples) == 5


async def test_cancelling_during_a_camera_read_leaves_no_task_behind() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, ["stall"])
    task = FillSampler(camera, clock, config(frame_timeout_s=60.0), CAMERA).start()
    await asyncio.wait_for(camera.called.wait(), timeout=5)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert asyncio.all_tasks() == {asyncio.current_task()}


async def test_a_second_background_measurement_is_refused_while_one_runs() -> None:
    clock = LoopClock()
    sampler = FillSampler(ScriptedCamera(clock, [fill_frame(20.0)]), clock, config(), CAMERA)
    sampler.start()
    with pytest.raises(RuntimeError, match="already running"):
        sampler.start()
    with pytest.raises(RuntimeError, match="already running"):
        await sampler.measure()
    await sampler.cancel()


async def test_the_sampler_runs_alongside_other_work() -> None:
    clock = LoopClock()
    sampler = FillSampler(ScriptedCamera(clock, [fill_frame(20.0)]), clock, config(), CAMERA)
    task = sampler.start()
    ticks = 0
    while not task.done():
        await clock.sleep(0.5)
        ticks += 1
    assert (await task).p_fill == pytest.approx(20.0)
    assert ticks >= 5  # the loop kept running other work across 5 × Δt


async def test_a_majority_of_low_confidence_samples_marks_the_measurement() -> None:
    clock = LoopClock()
    flags = [True, False, True, False, True]
    camera = ScriptedCamera(clock, [fill_frame(20.0, low_confidence=f) for f in flags])
    result = await FillSampler(camera, clock, config(), CAMERA).measure()
    assert [s.low_confidence for s in result.samples] == flags
    assert (result.low_confidence_samples, result.low_confidence) == (3, True)


async def test_a_minority_of_low_confidence_samples_does_not() -> None:
    clock = LoopClock()
    flags = [True, False, False, False, True]
    camera = ScriptedCamera(clock, [fill_frame(20.0, low_confidence=f) for f in flags])
    result = await FillSampler(camera, clock, config(), CAMERA).measure()
    assert (result.low_confidence_samples, result.low_confidence) == (2, False)


async def test_frames_of_another_resolution_are_a_config_error() -> None:
    clock = LoopClock()
    camera = ScriptedCamera(clock, [fill_frame(20.0, width=1280, height=720)])
    with pytest.raises(ConfigError, match="1280×720.*640×480"):
        await FillSampler(camera, clock, config(), CAMERA).measure()
