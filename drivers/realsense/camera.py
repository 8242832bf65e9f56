"""Intel RealSense (D405) camera over pyrealsense2: a live device by serial, or a `.db3`/`.bag` file.

Every librealsense call blocks, so each one runs in the camera's single worker thread; the event
loop only awaits. Playback runs as fast as the reader (not in real time) and never drops a frame,
so a recording replays the same frames in the same order every time. The live D405 path follows
the librealsense documentation but was never run against a camera here (a warning says so at
connect); playback is tested against recordings written by `realsense_recording`.

Always `close()` a camera: closing a playback reads the rest of the file first, because
librealsense 2.59 crashes the process when a non-real-time playback is stopped mid-file.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyrealsense2 as rs
import structlog

from powderbot.drivers.errors import DeviceError, DeviceNotConnected, DeviceTimeout
from powderbot.drivers.protocols import Frame
from powderbot.drivers.settings import RealSenseSettings

log = structlog.get_logger(__name__)

_PLAYBACK_POLL_S = 0.05  # how often a playback wait checks whether the file has ended
_DRAIN_LIMIT_S = 60.0  # longest close() spends reading a recording to its end (see _stop)


class EndOfRecording(DeviceError):
    """A played-back recording has no more frames."""


@dataclass(frozen=True)
class StreamSpec:
    """One stream profile a device (or recording) offers, as a user would name it."""

    stream: str
    width: int
    height: int
    fps: int
    format: str

    def __str__(self) -> str:
        return f"{self.stream} {self.width}x{self.height}@{self.fps} {self.format}"


def stream_specs(device: rs.device) -> list[StreamSpec]:
    """All video stream profiles of `device`'s sensors, enumerated rather than assumed."""
    specs = []
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            if profile.is_video_stream_profile():
                video = profile.as_video_stream_profile()
                specs.append(
                    StreamSpec(
                        profile.stream_type().name,
                        video.width(),
                        video.height(),
                        profile.fps(),
                        profile.format().name,
                    )
                )
    return sorted(set(specs), key=lambda s: (s.stream, -s.width, -s.height, -s.fps, s.format))


def pick_profile(
    available: list[StreamSpec], stream: str, formats: tuple[str, ...], width: int, height: int, fps: int
) -> StreamSpec | None:
    """The profile matching `stream` at width×height@fps in the first of `formats` offered."""
    for fmt in formats:
        for spec in available:
            if (spec.stream, spec.width, spec.height, spec.fps, spec.format) == (
                stream,
                width,
                height,
                fps,
                fmt,
            ):
                return spec
    return None


def pick_depth_profile(available: list[StreamSpec], width: int, height: int, fps: int) -> StreamSpec | None:
    """A z16 depth profile at `fps`, the colour size if offered, else the largest (align resamples)."""
    same = pick_profile(available, "depth", ("z16",), width, height, fps)
    if same is not None:
        return same
    at_fps = [s for s in available if s.stream == "depth" and s.format == "z16" and s.fps == fps]
    return max(at_fps, key=lambda s: s.width * s.height, default=None)


class RealSenseCamera:
    """The `Camera` protocol over one RealSense device or recording (`RealSenseSettings`)."""

    def __init__(self, settings: RealSenseSettings, name: str = "camera") -> None:
        if (settings.serial is None) == (settings.playback_file is None):
            raise ValueError("realsense settings need exactly one of `serial` or `playback_file`")
        self.name = name
        self.settings = settings
        self.device_label = f"realsense {settings.serial}" if settings.serial else f"realsense {settings.playback_file}"
        self._executor: ThreadPoolExecutor | None = None
        self._pipeline: rs.pipeline | None = None
        self._playback: rs.playback | None = None
        self._align: rs.align | None = None
        self._info: dict[str, str] = {}

    @classmethod
    def from_file(cls, path: Path | str, align_depth: bool = False, name: str = "camera") -> RealSenseCamera:
        """A camera that plays back the recording at `path`."""
        settings = RealSenseSettings(driver="realsense", playback_file=str(path), align_depth=align_depth)
        return cls(settings, name)

    @property
    def is_playback(self) -> bool:
        return self.settings.playback_file is not None

    async def connect(self) -> None:
        if self._pipeline is not None:
            return
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"realsense-{self.name}")
        try:
            await self._run(self._open_playback if self.is_playback else self._open_live)
        except BaseException:
            self._executor.shutdown(wait=False)
            self._executor = None
            raise
        log.info("realsense_connected", camera=self.name, **self._info)

    async def close(self) -> None:
        if self._executor is None:
            return
        try:
            if self._pipeline is not None:
                await self._run(self._stop)
        finally:
            self._executor.shutdown(wait=False)
            self._executor = None

    async def frame(self, timeout_s: float = 1.0) -> Frame:
        """The next frame; `DeviceTimeout` if none comes in `timeout_s`, `EndOfRecording` at the end."""
        if self._pipeline is None:
            raise DeviceNotConnected(self.device_label, "frame() before connect()")
        out: Frame = await self._run(self._next_frame, timeout_s)
        return out

    def info(self) -> dict[str, str]:
        """What `powderbot doctor` shows: device name, serial and firmware, or the recording's file."""
        if not self._info:
            raise DeviceNotConnected(self.device_label, "info() before connect()")
        return dict(self._info)

    async def _run(self, func: Any, *args: Any) -> Any:
        assert self._executor is not None
        return await asyncio.get_running_loop().run_in_executor(self._executor, func, *args)

    # Everything below runs in the worker thread.

    def _open_playback(self) -> None:
        path = Path(self.settings.playback_file or "")
        if not path.is_file():
            raise DeviceError(self.device_label, f"recording not found: {path}")
        available = stream_specs(_load_recording(path, self.device_label))
        colour = next((s for s in available if s.stream == "color"), None)
        if colour is None or colour.format not in ("bgr8", "rgb8"):
            raise DeviceError(
                self.device_label, f"no bgr8/rgb8 colour stream in {path}; it holds: {_listing(available)}"
            )
        wants_depth = self.settings.align_depth
        if wants_depth and not any(s.stream == "depth" for s in available):
            raise DeviceError(
                self.device_label,
                f"align_depth is set but {path} has no depth stream; it holds: {_listing(available)}",
            )
        if (colour.width, colour.height) != (self.settings.width, self.settings.height):
            log.warning(
                "realsense_recording_size",
                camera=self.name,
                recording=str(colour),
                configured=f"{self.settings.width}x{self.settings.height}",
            )
        config = rs.config()
        config.enable_device_from_file(str(path), repeat_playback=False)
        config.enable_stream(rs.stream.color)
        if wants_depth:
            config.enable_stream(rs.stream.depth)
        pipeline = rs.pipeline()
        # Switch real time off on the resolved device *before* start: the pipeline reuses it, and a
        # file replayed in real time drops whatever the reader is not fast enough for.
        device = config.resolve(rs.pipeline_wrapper(pipeline)).get_device()
        playback = device.as_playback()
        playback.set_real_time(False)
        pipeline.start(config)
        self._pipeline, self._playback = pipeline, playback
        self._align = rs.align(rs.stream.color) if wants_depth else None
        self._info = {"file": str(path), "colour": str(colour), "duration": str(playback.get_duration())}
        self._info.update(_camera_info(device))

    def _open_live(self) -> None:
        serial = self.settings.serial or ""
        log.warning(
            "realsense_live_unverified",
            camera=self.name,
            serial=serial,
            message="live D405 capture was never checked on hardware here; check frames before use",
        )
        devices = {d.get_info(rs.camera_info.serial_number): d for d in rs.context().query_devices()}
        if serial not in devices:
            found = ", ".join(sorted(devices)) or "none"
            raise DeviceNotConnected(self.device_label, f"no RealSense with serial {serial} (connected: {found})")
        device = devices[serial]
        available = stream_specs(device)
        s = self.settings
        colour = pick_profile(available, "color", ("bgr8", "rgb8"), s.width, s.height, s.fps)
        if colour is None:
            offered = [x for x in available if x.stream == "color"]
            raise DeviceError(
                self.device_label,
                f"no colour profile {s.width}x{s.height}@{s.fps} bgr8/rgb8; offered: {_listing(offered)}",
            )
        config = rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.color, colour.width, colour.height, _format(colour), colour.fps)
        if s.align_depth:
            depth = pick_depth_profile(available, s.width, s.height, s.fps)
            if depth is None:
                offered = [x for x in available if x.stream == "depth"]
                raise DeviceError(
                    self.device_label, f"no z16 depth profile at {s.fps} fps; offered: {_listing(offered)}"
                )
            config.enable_stream(rs.stream.depth, depth.width, depth.height, rs.format.z16, depth.fps)
        pipeline = rs.pipeline()
        try:
            pipeline.start(config)
        except RuntimeError as exc:
            raise DeviceError(self.device_label, f"could not start streaming: {exc}") from None
        self._pipeline = pipeline
        self._align = rs.align(rs.stream.color) if s.align_depth else None
        self._info = {"colour": str(colour), **_camera_info(device)}

    def _stop(self) -> None:
        # librealsense 2.59 crashes (segfault, double free, "pure virtual method called") when a
        # non-real-time playback is stopped mid-file, or after its device handle was released:
        # read the file to its end first, and release the handles only after stop().
        try:
            if self._playback is not None and self._pipeline is not None:
                deadline = time.monotonic() + _DRAIN_LIMIT_S
                while self._playback.current_status() != rs.playback_status.stopped and time.monotonic() < deadline:
                    self._pipeline.try_wait_for_frames(int(_PLAYBACK_POLL_S * 1000))
            if self._pipeline is not None:
                self._pipeline.stop()
        finally:
            self._pipeline = self._playback = self._align = None

    def _next_frame(self, timeout_s: float) -> Frame:
        assert self._pipeline is not None
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            wait_s = min(remaining, _PLAYBACK_POLL_S) if self._playback is not None else remaining
            ok, frames = self._pipeline.try_wait_for_frames(max(1, int(wait_s * 1000)))
            if ok:
                frame = self._to_frame(frames)
                if frame is not None:
                    return frame
            elif self._playback is not None and self._playback.current_status() == rs.playback_status.stopped:
                raise EndOfRecording(self.device_label, "end of recording: no more frames")
            if time.monotonic() >= deadline:
                raise DeviceTimeout(self.device_label, f"no colour frame within {timeout_s:g} s")

    def _to_frame(self, frames: rs.composite_frame) -> Frame | None:
        if self._align is not None:
            frames = self._align.process(frames)
        colour = frames.get_color_frame()
        if not colour:
            return None  # a depth-only set from the syncer; the next one carries colour
        pixels = np.asanyarray(colour.get_data())
        if colour.get_profile().format() == rs.format.rgb8:
            bgr = np.ascontiguousarray(pixels[:, :, ::-1])
        else:
            bgr = pixels.copy()  # copy out: librealsense reuses its buffer once the frame is released
        depth = None
        if self._align is not None:
            depth_frame = frames.get_depth_frame()
            depth = np.asanyarray(depth_frame.get_data()).copy() if depth_frame else None
        return Frame(colour.get_frame_number(), colour.get_timestamp() / 1000.0, bgr, depth)


def _load_recording(path: Path, label: str) -> rs.device:
    try:
        return rs.context().load_device(str(path))
    except RuntimeError as exc:
        raise DeviceError(label, f"not a readable RealSense recording: {path} ({exc})") from None


def _camera_info(device: rs.device) -> dict[str, str]:
    fields = {
        "name": rs.camera_info.name,
        "serial": rs.camera_info.serial_number,
        "firmware": rs.camera_info.firmware_version,
    }
    return {key: device.get_info(info) for key, info in fields.items() if device.supports(info)}


def _format(spec: StreamSpec) -> rs.format:
    return getattr(rs.format, spec.format)


def _listing(specs: list[StreamSpec]) -> str:
    return ", ".join(map(str, specs)) or "nothing"
