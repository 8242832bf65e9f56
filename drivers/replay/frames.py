"""Frame stores of a session: the pixels of every frame the controller consumed, in order.

Three formats, chosen when recording:

* `rois` — `frames.npz` with only the listed regions of each frame (the fill estimator reads the
  spoon and container ROIs and nothing else); replay pastes them into a black frame of the recorded
  size. A frame costs ~20 kB instead of ~900 kB, which keeps golden sessions small.
* `full` — `frames.npz` with whole frames.
* `db3` — a RealSense ROS 2 recording (`drivers.realsense_recording`), playable by librealsense
  tools and `RealSenseCamera`; pyrealsense2 is imported only for this format.
"""

from __future__ import annotations

import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from powderbot.drivers.protocols import Frame

FrameFormat = Literal["rois", "full", "db3"]
FRAME_FORMATS: tuple[FrameFormat, ...] = ("rois", "full", "db3")
Region = tuple[int, int, int, int]  # x, y, w, h in pixels
NPZ_FILE = "frames.npz"
DB3_FILE = "frames.db3"


class FrameStoreError(ValueError):
    """The frame store is missing, unreadable, or does not hold a frame the calls refer to."""


def frame_file(fmt: FrameFormat) -> str:
    return DB3_FILE if fmt == "db3" else NPZ_FILE


class FrameWriter:
    """Collects consumed frames during a recording and writes the store once, at the end.

    Every mode keeps per-frame crops of a list of regions; `full` and `db3` use one region, the
    whole frame. Depth aligned to colour is cropped the same way; depth of another size is kept whole.
    """

    def __init__(self, fmt: FrameFormat, regions: Sequence[Region] | None = None) -> None:
        if fmt not in FRAME_FORMATS:
            raise ValueError(f"frame format must be one of {', '.join(FRAME_FORMATS)}, got {fmt!r}")
        if fmt == "rois" and not regions:
            raise ValueError("frame format 'rois' needs the regions to keep (the lab's camera ROIs)")
        self.fmt = fmt
        self._regions: list[Region] = [_region(r) for r in regions or ()] if fmt == "rois" else []
        self._depth_regions: list[Region] = []
        self._shape: tuple[int, ...] | None = None
        self._depth_shape: tuple[int, ...] | None = None
        self._colour: list[list[np.ndarray]] = []
        self._depth: list[list[np.ndarray] | None] = []

    def __len__(self) -> int:
        return len(self._colour)

    def add(self, frame: Frame) -> int:
        """Keep `frame` (only its regions, for `rois`) and return its index in the store."""
        colour = np.asarray(frame.color_bgr)
        if self._shape is None:
            self._shape = colour.shape
            if not self._regions:
                self._regions = [(0, 0, colour.shape[1], colour.shape[0])]
            _check_regions(self._regions, colour.shape)
        elif colour.shape != self._shape:
            raise FrameStoreError(f"frame {frame.index} is {colour.shape}, earlier frames {self._shape}")
        self._colour.append([_crop(colour, r).copy() for r in self._regions])
        self._depth.append(None if frame.depth is None else self._keep_depth(np.asarray(frame.depth)))
        return len(self._colour) - 1

    def _keep_depth(self, depth: np.ndarray) -> list[np.ndarray]:
        if self._depth_shape is None:
            self._depth_shape = depth.shape
            aligned = depth.shape == self._shape[:2]  # type: ignore[index]
            self._depth_regions = self._regions if aligned else [(0, 0, depth.shape[1], depth.shape[0])]
        elif depth.shape != self._depth_shape:
            raise FrameStoreError(f"depth frame is {depth.shape}, earlier ones {self._depth_shape}")
        return [_crop(depth, r).copy() for r in self._depth_regions]

    def write(self, folder: Path) -> dict[str, object]:
        """Write the store into `folder`; returns the manifest's `frames` entry."""
        entry: dict[str, object] = {"format": self.fmt, "count": len(self._colour), "file": None}
        if not self._colour:
            return entry
        has_depth = any(d is not None for d in self._depth)
        entry.update(shape=list(self._shape or ()), depth=has_depth, file=frame_file(self.fmt))
        if self.fmt == "rois":
            entry["regions"] = [list(r) for r in self._regions]
        if self.fmt == "db3":
            self._write_db3(folder / DB3_FILE)
            return entry
        arrays: dict[str, np.ndarray] = {
            "shape": np.asarray(self._shape, np.int64),
            "regions": np.asarray(self._regions, np.int64).reshape(-1, 4),
        }
        for i in range(len(self._regions)):
            arrays[f"colour_{i}"] = np.stack([crops[i] for crops in self._colour])
        if has_depth:
            assert self._depth_shape is not None
            blank = [np.zeros((r[3], r[2]), np.uint16) for r in self._depth_regions]
            arrays["has_depth"] = np.asarray([d is not None for d in self._depth])
            arrays["depth_shape"] = np.asarray(self._depth_shape, np.int64)
            arrays["depth_regions"] = np.asarray(self._depth_regions, np.int64).reshape(-1, 4)
            for i in range(len(self._depth_regions)):
                arrays[f"depth_{i}"] = np.stack([(d or blank)[i] for d in self._depth])
        np.savez_compressed(folder / NPZ_FILE, **arrays)  # type: ignore[arg-type]
        return entry

    def _write_db3(self, path: Path) -> None:
        from powderbot.drivers.realsense.recording import write_recording

        depth = None
        if any(d is not None for d in self._depth):
            if any(d is None for d in self._depth):
                raise FrameStoreError("a .db3 recording needs depth on every frame or on none")
            depth = [d[0] for d in self._depth if d is not None]
        write_recording(path, [c[0] for c in self._colour], depth=depth)


class FrameReader:
    """Rebuilds consumed frames from a store; frame `k` of the calls is entry `k` here."""

    def __init__(self, folder: Path, entry: dict[str, object]) -> None:
        self.fmt = entry.get("format")
        self.count = int(entry.get("count", 0))  # type: ignore[call-overload]
        self._colour: list[np.ndarray] = []
        self._depth: list[np.ndarray | None] = []
        if self.count == 0:
            return
        name = entry.get("file")
        path = folder / str(name)
        if not name or not path.is_file():
            raise FrameStoreError(f"{folder}: the manifest lists {self.count} frames in {name}: missing")
        if self.fmt == "db3":
            self._colour, self._depth = _read_db3(path)
        else:
            self._read_npz(path)
        if len(self._colour) != self.count:
            raise FrameStoreError(f"{path}: holds {len(self._colour)} frames, the manifest says {self.count}")

    def frame(self, k: int, meta: Frame) -> Frame:
        """Frame `k` with the recorded index and timestamp in `meta`."""
        if not 0 <= k < len(self._colour):
            raise FrameStoreError(f"frame reference {k} outside the store's {len(self._colour)} frames")
        return replace(meta, color_bgr=self._colour[k].copy(), depth=self._depth[k])

    def _read_npz(self, path: Path) -> None:
        try:
            with np.load(path) as data:
                shape = tuple(int(v) for v in data["shape"])
                self._colour = _paste(data, "colour", data["regions"], shape, np.uint8)
                self._depth = [None] * len(self._colour)
                if "has_depth" in data:
                    depth_shape = tuple(int(v) for v in data["depth_shape"])
                    depth = _paste(data, "depth", data["depth_regions"], depth_shape, np.uint16)
                    present = data["has_depth"]
                    self._depth = [d if p else None for d, p in zip(depth, present, strict=True)]
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:  # truncated, not a zip
            raise FrameStoreError(f"{path}: not a readable frame store ({exc})") from None


def _paste(data: Any, prefix: str, regions: np.ndarray, shape: tuple[int, ...], dtype: type) -> list[np.ndarray]:
    """Whole frames rebuilt from the stored crops; pixels outside every region are zero."""
    boxes = [_region(r) for r in regions]
    crops = [data[f"{prefix}_{i}"] for i in range(len(boxes))]
    frames: list[np.ndarray] = []
    for k in range(len(crops[0]) if crops else 0):
        image: np.ndarray = np.zeros(shape, dtype)
        for (x, y, w, h), crop in zip(boxes, crops, strict=True):
            image[y : y + h, x : x + w] = crop[k]
        frames.append(image)
    return frames


def _read_db3(path: Path) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    """All frames of a recording, synchronously (replay runs on simulated time: no threads)."""
    import pyrealsense2 as rs

    config = rs.config()
    config.enable_device_from_file(str(path), repeat_playback=False)
    pipeline = rs.pipeline()
    try:
        profile = pipeline.start(config)
    except RuntimeError as exc:
        raise FrameStoreError(f"{path}: not a readable RealSense recording ({exc})") from None
    playback = profile.get_device().as_playback()
    playback.set_real_time(False)
    has_depth = any(s.stream_type() == rs.stream.depth for s in profile.get_streams())
    colour: dict[int, np.ndarray] = {}
    depth: dict[int, np.ndarray] = {}
    try:
        while True:
            ok, frames = pipeline.try_wait_for_frames(500)
            if not ok:
                if playback.current_status() == rs.playback_status.stopped:
                    break
                continue
            c = frames.get_color_frame()
            if c:
                colour[c.get_frame_number()] = np.asanyarray(c.get_data()).copy()
            d = frames.get_depth_frame() if has_depth else None
            if d:
                depth[d.get_frame_number()] = np.asanyarray(d.get_data()).copy()
    finally:
        pipeline.stop()
    order = sorted(colour)
    return [colour[k] for k in order], [depth.get(k) if has_depth else None for k in order]


def _crop(image: np.ndarray, region: Region) -> np.ndarray:
    x, y, w, h = region
    return image[y : y + h, x : x + w]


def _region(values: Sequence[int] | np.ndarray) -> Region:
    x, y, w, h = (int(v) for v in values)
    return (x, y, w, h)


def _check_regions(regions: list[Region], shape: tuple[int, ...]) -> None:
    for x, y, w, h in regions:
        if x < 0 or y < 0 or w <= 0 or h <= 0 or x + w > shape[1] or y + h > shape[0]:
            raise FrameStoreError(f"region {(x, y, w, h)} does not fit a {shape[1]}×{shape[0]} frame")
