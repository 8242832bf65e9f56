"""Algorithm 1 as an asyncio task: sample P_fill N times and reduce the samples to one value.

Two ways to take the N samples (`[fill] sampling`): "interval", one every Δt_update (the authors'
code, which waits out the spatula's ringing after the lift by brute force), or "still", N
consecutive frames of the 30 fps stream as soon as the blade is seen to be still: the spoon ROI's
image shift between consecutive frames (phase correlation) stays under `still_shift_px` for
`still_frames` frames in a row. A frame that moves again discards the samples taken so far.

`measure()` is a plain coroutine (the controller awaits it after each scoop); `start()` runs the same
coroutine as a background task for callers that want to do other work meanwhile. Neither creates
threads or inner tasks, so cancelling at any await (a clock sleep or a camera read) leaves nothing
running. The estimate itself takes a fraction of a millisecond, so it runs on the event loop.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import statistics
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from powderbot.controller.lab.config import FillConfig
from powderbot.controller.lab.logs import get_logger
from powderbot.controller.scoop_loop import ScoopVerdict, classify
from powderbot.drivers.errors import ConfigError, DeviceTimeout
from powderbot.drivers.lab.geometry import CameraConfig
from powderbot.drivers.protocols import Camera, Clock, Frame
from powderbot.models.fill import FillEstimate, estimate_fill

_FRAME_GUARD = 1.25  # our own timeout, relative to frame_timeout_s, for drivers that never give up

log = get_logger("powderbot.fill")


@dataclass(frozen=True)
class FillSample:
    """One entry of H_fill, as published to `on_sample` and the `fill_sample` log event."""

    index: int  # 0 … N-1 within this measurement
    timestamp_s: float  # clock time when the frame arrived
    p_fill: float
    low_confidence: bool
    frame_index: int
    estimate: FillEstimate


@dataclass(frozen=True)
class FillMeasurement:
    """MEASUREVOLUME()'s answer: the reduced P_fill and the samples behind it."""

    p_fill: float
    samples: tuple[FillSample, ...]
    reduce: Literal["mean", "vote"]
    low_confidence_samples: int
    low_confidence: bool  # more than half of the samples had an unreliable container reference
    fill_class: ScoopVerdict | None  # the class of p_fill when thresholds are known, else None
    waited_s: float = 0.0  # from the start of the measurement to the first sample
    still: bool = True  # "still" sampling: the blade was still for every sample (False: timed out)


SampleCallback = Callable[[FillSample], Awaitable[None] | None]


def vote(values: list[float], t_empty: float, t_clumps: float) -> tuple[float, ScoopVerdict]:
    """The authors' majority vote, made to return a number: the median of the winning class.

    Each sample is classified (under / accepted / over, `scoop_loop.classify`); the class with
    strictly the most samples wins and its median is returned. With no strict winner (say 2-2-1 of
    five) the evidence conflicts, and the median of all samples is returned instead, with its own class.
    """
    classes = [classify(v, t_empty, t_clumps) for v in values]
    counts = {c: classes.count(c) for c in set(classes)}
    top = max(counts.values())
    winners = [c for c, n in counts.items() if n == top]
    if len(winners) == 1:
        value = statistics.median(v for v, c in zip(values, classes, strict=True) if c == winners[0])
        return value, winners[0]
    value = statistics.median(values)
    return value, classify(value, t_empty, t_clumps)


def image_shift_px(before: np.ndarray, after: np.ndarray) -> float:
    """How far (px) the content of a greyscale crop moved between two frames (phase correlation)."""
    window = _hann(before.shape)
    (dx, dy), _ = cv2.phaseCorrelate(before, after, window)
    return float(math.hypot(dx, dy))


_HANN: dict[tuple[int, ...], np.ndarray] = {}


def _hann(shape: tuple[int, ...]) -> np.ndarray:
    if shape not in _HANN:
        _HANN[shape] = cv2.createHanningWindow((shape[1], shape[0]), cv2.CV_32F)
    return _HANN[shape]


class FillSampler:
    """Samples one camera for Algorithm 1; one measurement at a time."""

    def __init__(
        self,
        camera: Camera,
        clock: Clock,
        config: FillConfig,
        camera_config: CameraConfig,
        on_sample: SampleCallback | None = None,
        *,
        t_empty: float | None = None,
        t_clumps: float | None = None,
    ) -> None:
        if config.reduce == "vote" and (t_empty is None or t_clumps is None):
            raise ValueError("reduce = 'vote' needs t_empty and t_clumps to classify the samples")
        self.camera = camera
        self.clock = clock
        self.config = config
        self.camera_config = camera_config
        self.on_sample = on_sample
        self.t_empty = t_empty
        self.t_clumps = t_clumps
        self._task: asyncio.Task[FillMeasurement] | None = None
        self._busy = False

    def start(self) -> asyncio.Task[FillMeasurement]:
        """Run `measure()` in the background (the controller awaits it after a scoop)."""
        self._refuse_if_running()
        self._task = asyncio.create_task(self._run(), name=f"fill-sampler:{self.camera.name}")
        return self._task

    async def cancel(self) -> None:
        """Stop the background measurement, if any, and wait until it has stopped."""
        task, self._task = self._task, None
        if task is None or task.done():
            return
        task.cancel()
        try:
            await task
        except asyncio.CancelledError:
            current = asyncio.current_task()
            if current is not None and current.cancelling():
                raise  # we were cancelled ourselves, not just the measurement

    async def measure(self) -> FillMeasurement:
        """Algorithm 1: N samples Δt_update apart (after t_update = now), reduced to one P_fill."""
        self._refuse_if_running()
        return await self._run()

    def _refuse_if_running(self) -> None:
        # One camera stream: two measurements would split its frames between them.
        if self._busy or (self._task is not None and not self._task.done()):
            raise RuntimeError(f"fill sampler on {self.camera.name}: a measurement is already running")

    async def _run(self) -> FillMeasurement:
        self._busy = True
        try:
            return await self._measure()
        finally:
            self._busy = False

    async def _measure(self) -> FillMeasurement:
        if self.config.sampling == "still":
            return await self._measure_when_still()
        return await self._measure_at_intervals()

    async def _measure_when_still(self) -> FillMeasurement:
        """N consecutive frames once the blade's image has stopped moving (module docstring)."""
        cfg = self.config
        started = self.clock.now()
        deadline = started + cfg.still_timeout_s
        history: list[FillSample] = []
        previous: np.ndarray | None = None
        still_run = 0
        timed_out = False
        first_sample_s = started
        while True:
            frame = await self._frame(len(history))
            arrived_s = self.clock.now()
            roi = self._spoon_grey(frame)
            shift = math.inf if previous is None else image_shift_px(previous, roi)
            previous = roi
            if shift <= cfg.still_shift_px:
                still_run += 1
            elif not timed_out:
                still_run = 0
                history.clear()  # it moved again: what was sampled so far may be blurred or displaced
            if not timed_out and arrived_s >= deadline:
                timed_out = True
                log.warning("fill_not_still", camera=self.camera.name, waited_s=round(arrived_s - started, 3))
            if still_run < cfg.still_frames and not timed_out:
                continue
            if not history:
                first_sample_s = arrived_s
            estimate = self._estimate(frame)
            sample = FillSample(
                len(history), arrived_s, estimate.p_fill, estimate.low_confidence, frame.index, estimate
            )
            history.append(sample)
            await self._publish(sample)
            if len(history) == cfg.samples:
                return self._reduce(tuple(history), waited_s=first_sample_s - started, still=not timed_out)

    def _spoon_grey(self, frame: Frame) -> np.ndarray:
        r = self.camera_config.spoon_roi
        crop = frame.color_bgr[r.y : r.y + r.h, r.x : r.x + r.w]
        return cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY).astype(np.float32)

    async def _measure_at_intervals(self) -> FillMeasurement:
        cfg = self.config
        history: deque[FillSample] = deque(maxlen=cfg.samples)  # H_fill
        t_update = self.clock.now()
        while True:
            await self.clock.sleep(t_update + cfg.update_interval_s - self.clock.now())
            frame = await self._frame(len(history))
            arrived_s = self.clock.now()
            estimate = self._estimate(frame)
            sample = FillSample(
                index=len(history),
                timestamp_s=arrived_s,
                p_fill=estimate.p_fill,
                low_confidence=estimate.low_confidence,
                frame_index=frame.index,
                estimate=estimate,
            )
            history.append(sample)
            await self._publish(sample)
            if len(history) == cfg.samples:
                return self._reduce(tuple(history))
            t_update = self.clock.now()

    async def _frame(self, index: int) -> Frame:
        """One frame, retrying a dropped or late one up to `max_frame_retries` times."""
        cfg = self.config
        attempts = cfg.max_frame_retries + 1
        for attempt in range(1, attempts + 1):
            try:
                async with self.clock.timeout(cfg.frame_timeout_s * _FRAME_GUARD):
                    return await self.camera.frame(timeout_s=cfg.frame_timeout_s)
            except (DeviceTimeout, TimeoutError) as exc:
                log.warning(
                    "fill_frame_dropped",
                    camera=self.camera.name,
                    sample=index,
                    attempt=attempt,
                    of=attempts,
                    error=str(exc) or type(exc).__name__,
                )
        raise DeviceTimeout(
            self.camera.name,
            f"no frame for fill sample {index + 1}/{cfg.samples} in {attempts} attempts "
            f"of {cfg.frame_timeout_s} s each; is the camera still streaming?",
        )

    def _estimate(self, frame: Frame) -> FillEstimate:
        cam = self.camera_config
        height, width = frame.color_bgr.shape[:2]
        if (width, height) != (cam.width_px, cam.height_px):
            raise ConfigError(
                f"camera {self.camera.name} delivers {width}×{height} frames but the lab file's "
                f"camera.width_px/height_px say {cam.width_px}×{cam.height_px}; the ROIs assume the latter"
            )
        return estimate_fill(
            frame.color_bgr,
            cam.spoon_roi,
            cam.container_roi,
            self.config.tau_colour,
            max_reference_spread=self.config.max_reference_spread,
        )

    async def _publish(self, sample: FillSample) -> None:
        log.info(
            "fill_sample",
            camera=self.camera.name,
            index=sample.index,
            timestamp_s=round(sample.timestamp_s, 4),
            p_fill=round(sample.p_fill, 3),
            low_confidence=sample.low_confidence,
        )
        if self.on_sample is not None:
            result = self.on_sample(sample)
            if inspect.isawaitable(result):
                await result

    def _reduce(self, samples: tuple[FillSample, ...], *, waited_s: float = 0.0, still: bool = True) -> FillMeasurement:
        values = [s.p_fill for s in samples]
        fill_class: ScoopVerdict | None = None
        if self.config.reduce == "vote":
            assert self.t_empty is not None and self.t_clumps is not None  # checked in __init__
            p_fill, fill_class = vote(values, self.t_empty, self.t_clumps)
        else:
            p_fill = statistics.fmean(values)
            if self.t_empty is not None and self.t_clumps is not None:
                fill_class = classify(p_fill, self.t_empty, self.t_clumps)
        low = sum(s.low_confidence for s in samples)
        measurement = FillMeasurement(
            p_fill=p_fill,
            samples=samples,
            reduce=self.config.reduce,
            low_confidence_samples=low,
            low_confidence=2 * low > len(samples),
            fill_class=fill_class,
            waited_s=waited_s,
            still=still,
        )
        log.info(
            "fill_measured",
            camera=self.camera.name,
            p_fill=round(p_fill, 3),
            reduce=measurement.reduce,
            fill_class=fill_class.value if fill_class else None,
            low_confidence_samples=low,
            low_confidence=measurement.low_confidence,
        )
        return measurement
