"""Write RealSense `.db3` recordings from numpy frames, without a camera.

A `rs.software_device` stands in for the camera and `rs.recorder` writes what it "streams", so the
file plays back through librealsense (and `RealSenseCamera`) exactly like one from a D405.
librealsense ≥ 2.58 records only ROS 2 `.db3` files.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pyrealsense2 as rs

DEPTH_UNITS_M = 0.0001  # the D405's default depth unit
_FOCAL_PER_WIDTH = 0.68  # fx/width of a D405 colour stream, close enough for synthetic intrinsics


def write_recording(
    path: Path,
    frames: Iterable[np.ndarray],
    fps: int = 30,
    width: int | None = None,
    height: int | None = None,
    *,
    depth: Iterable[np.ndarray] | None = None,
    depth_units_m: float = DEPTH_UNITS_M,
) -> int:
    """Record H×W×3 uint8 BGR `frames` (and optional H'×W' uint16 `depth`, one per frame) to `path`.

    Width and height default to the first frame's. Frames are consumed lazily, so a long generator
    never sits in memory. Returns the number of frames written.
    """
    path = Path(path)
    if path.suffix != ".db3":
        raise ValueError(f"{path}: RealSense recordings must have the .db3 extension (librealsense ≥ 2.58)")
    if not path.parent.is_dir():
        raise ValueError(f"{path}: folder {path.parent} does not exist")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    colour_iter = iter(frames)
    first = next(colour_iter, None)
    if first is None:
        raise ValueError(f"{path}: no frames to record")
    height = first.shape[0] if height is None else height
    width = first.shape[1] if width is None else width
    colour_iter = itertools.chain([first], colour_iter)
    depth_iter: Iterator[np.ndarray] | None = None
    depth_first: np.ndarray | None = None
    if depth is not None:
        depth_iter = iter(depth)
        depth_first = next(depth_iter, None)
        if depth_first is None:
            raise ValueError(f"{path}: depth was given but holds no frames")
        depth_iter = itertools.chain([depth_first], depth_iter)

    device = rs.software_device()
    device.register_info(rs.camera_info.name, "powderbot synthetic recording")
    device.register_info(rs.camera_info.serial_number, "synthetic")
    # One sensor for both streams, as on a D405 (colour comes from the stereo module): a playback
    # device dispatches each sensor on its own thread, and two sensors race each other's frames.
    sensor = device.add_sensor("Stereo Module")
    colour_profile = sensor.add_video_stream(
        _video_stream(rs.stream.color, rs.format.bgr8, 3, width, height, fps, uid=0, width_ref=width)
    ).as_video_stream_profile()
    profiles = [colour_profile]
    depth_profile = None
    if depth_first is not None:
        d_h, d_w = depth_first.shape[:2]
        depth_profile = sensor.add_video_stream(
            _video_stream(rs.stream.depth, rs.format.z16, 2, d_w, d_h, fps, uid=1, width_ref=d_w), True
        ).as_video_stream_profile()
        sensor.add_read_only_option(rs.option.depth_units, depth_units_m)
        depth_profile.register_extrinsics_to(colour_profile, _identity_extrinsics())
        device.create_matcher(rs.matchers.default)
        profiles.append(depth_profile)

    recorder = rs.recorder(str(path), device)
    sensor.open(profiles)
    queue = rs.frame_queue(1)  # nobody reads it; the recorder taps the sensor itself
    sensor.start(queue)
    count = 0
    try:
        for index, colour in enumerate(colour_iter):
            timestamp_ms = index * 1000.0 / fps
            pixels = _checked(colour, (height, width, 3), np.uint8, f"{path}: frame {index}")
            _submit(sensor, colour_profile, pixels, 3, index, timestamp_ms)
            if depth_iter is not None and depth_first is not None:
                depth_frame = next(depth_iter, None)
                if depth_frame is None:
                    raise ValueError(f"{path}: depth ran out at frame {index}")
                d = _checked(depth_frame, depth_first.shape, np.uint16, f"{path}: depth frame {index}")
                _submit(sensor, depth_profile, d, 2, index, timestamp_ms, depth_units_m)
            count += 1
        if depth_iter is not None and next(depth_iter, None) is not None:
            raise ValueError(f"{path}: more depth frames than colour frames")
    except BaseException:
        _close(sensor)
        del recorder
        path.unlink(missing_ok=True)  # never leave a truncated recording behind
        raise
    _close(sensor)
    del recorder  # the file is flushed and closed when the recorder is destroyed
    return count


def _close(sensor: rs.software_sensor) -> None:
    sensor.stop()
    sensor.close()


def _submit(
    sensor: rs.software_sensor,
    profile: rs.video_stream_profile,
    pixels: np.ndarray,
    bpp: int,
    index: int,
    timestamp_ms: float,
    depth_units_m: float | None = None,
) -> None:
    # A fresh frame object per frame: librealsense keeps using a frame it was handed.
    frame = rs.software_video_frame()
    frame.pixels = pixels  # `pixels` (the caller's contiguous array) outlives this call
    frame.stride = pixels.shape[1] * bpp
    frame.bpp = bpp
    frame.timestamp = timestamp_ms
    frame.domain = rs.timestamp_domain.hardware_clock
    frame.frame_number = index
    frame.profile = profile
    if depth_units_m is not None:
        frame.depth_units = depth_units_m
    sensor.on_video_frame(frame)


def _checked(array: np.ndarray, shape: tuple[int, ...], dtype: type, what: str) -> np.ndarray:
    if array.shape != tuple(shape) or array.dtype != dtype:
        raise ValueError(
            f"{what}: expected {'×'.join(map(str, shape))} {np.dtype(dtype).name}, "
            f"got {'×'.join(map(str, array.shape))} {array.dtype}"
        )
    return np.ascontiguousarray(array)


def _video_stream(
    kind: rs.stream, fmt: rs.format, bpp: int, width: int, height: int, fps: int, uid: int, width_ref: int
) -> rs.video_stream:
    intrinsics = rs.intrinsics()
    intrinsics.width, intrinsics.height = width, height
    intrinsics.fx = intrinsics.fy = _FOCAL_PER_WIDTH * width_ref
    intrinsics.ppx, intrinsics.ppy = width / 2.0, height / 2.0
    intrinsics.model = rs.distortion.none
    intrinsics.coeffs = [0.0] * 5
    stream = rs.video_stream()
    stream.type, stream.fmt, stream.bpp = kind, fmt, bpp
    stream.index, stream.uid = 0, uid
    stream.width, stream.height, stream.fps = width, height, fps
    stream.intrinsics = intrinsics
    return stream


def _identity_extrinsics() -> rs.extrinsics:
    extrinsics = rs.extrinsics()
    extrinsics.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    extrinsics.translation = [0.0, 0.0, 0.0]
    return extrinsics
