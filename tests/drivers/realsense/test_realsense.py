"""RealSense driver and recorder against real `.db3` files written through a software device."""

from __future__ import annotations

import argparse
import asyncio
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyrealsense2 as rs
import pytest

from powderbot.controller.cli import camera as cli_camera
from powderbot.drivers.errors import ConfigError, DeviceError, DeviceNotConnected, DeviceTimeout
from powderbot.drivers.protocols import Camera, Frame
from powderbot.drivers.realsense.camera import (
    EndOfRecording,
    RealSenseCamera,
    StreamSpec,
    pick_depth_profile,
    pick_profile,
)
from powderbot.drivers.realsense.recording import write_recording
from powderbot.drivers.settings import RealSenseSettings

W, H = 64, 48


def stamped_noise(n: int, seed: int = 0) -> list[np.ndarray]:
    """Distinct frames: noise with the frame index written into the first row."""
    rng = np.random.default_rng(seed)
    frames = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    for i, frame in enumerate(frames):
        frame[0, :8] = i
    return frames


async def read_all(camera: RealSenseCamera) -> list[Frame]:
    frames = []
    while True:
        try:
            frames.append(await camera.frame(timeout_s=2.0))
        except EndOfRecording:
            return frames


Recording = tuple[Path, list[np.ndarray]]  # a .db3 file and the frames written into it


@pytest.fixture
def recording(tmp_path: Path) -> Recording:
    frames = stamped_noise(12)
    path = tmp_path / "noise.db3"
    assert write_recording(path, frames, fps=30) == 12
    return path, frames


async def test_recording_plays_back_exact_pixels_in_order(recording: Recording) -> None:
    path, written = recording
    camera = RealSenseCamera.from_file(path)
    assert isinstance(camera, Camera)
    await camera.connect()
    try:
        played = await read_all(camera)
    finally:
        await camera.close()
    assert [f.index for f in played] == list(range(12))
    assert [f.timestamp_s for f in played] == pytest.approx([i / 30 for i in range(12)])
    for frame, expected in zip(played, written, strict=True):
        assert frame.color_bgr.dtype == np.uint8 and frame.color_bgr.shape == (H, W, 3)
        np.testing.assert_array_equal(frame.color_bgr, expected)
        assert frame.depth is None


async def test_frames_are_copied_out_of_librealsense_buffers(recording: Recording) -> None:
    path, written = recording
    camera = RealSenseCamera.from_file(path)
    await camera.connect()
    try:
        first = await camera.frame()
        rest = await read_all(camera)
    finally:
        await camera.close()
    assert first.color_bgr.flags.owndata and first.color_bgr.flags.writeable
    np.testing.assert_array_equal(first.color_bgr, written[0])  # still intact after more reads
    assert len(rest) == 11


async def test_depth_is_aligned_to_the_colour_frame(tmp_path: Path) -> None:
    colour = stamped_noise(5)
    depth = [np.full((H // 2, W // 2), 2000 + 10 * i, np.uint16) for i in range(5)]  # half resolution
    path = tmp_path / "depth.db3"
    write_recording(path, colour, depth=depth)
    camera = RealSenseCamera.from_file(path, align_depth=True)
    await camera.connect()
    try:
        played = await read_all(camera)
    finally:
        await camera.close()
    assert len(played) == 5
    for i, frame in enumerate(played):
        np.testing.assert_array_equal(frame.color_bgr, colour[i])
        assert frame.depth is not None and frame.depth.shape == (H, W) and frame.depth.dtype == np.uint16
        covered = frame.depth[frame.depth > 0]
        assert covered.size > 0.9 * H * W
        assert set(np.unique(covered)) == {2000 + 10 * i}


async def test_align_depth_on_a_colour_only_recording_is_refused(recording: Recording) -> None:
    path, _ = recording
    camera = RealSenseCamera.from_file(path, align_depth=True)
    with pytest.raises(DeviceError, match="no depth stream"):
        await camera.connect()


async def test_missing_recording_is_a_clear_error(tmp_path: Path) -> None:
    camera = RealSenseCamera.from_file(tmp_path / "absent.db3")
    with pytest.raises(DeviceError, match="recording not found") as info:
        await camera.connect()
    assert info.value.device == f"realsense {tmp_path / 'absent.db3'}"


async def test_end_of_recording_is_typed_and_prompt(recording: Recording) -> None:
    path, _ = recording
    camera = RealSenseCamera.from_file(path)
    await camera.connect()
    try:
        assert len(await read_all(camera)) == 12
        # Prompt, not the whole timeout: a driver that waited out its 10-minute timeout would hit
        # this 60 s guard (a hang detector, far from any normal duration), and a timeout would
        # be a DeviceTimeout, not EndOfRecording.
        with pytest.raises(EndOfRecording, match="end of recording"):
            await asyncio.wait_for(camera.frame(timeout_s=600.0), 60.0)
    finally:
        await camera.close()


class StalledPipeline:
    """A live pipeline whose camera went quiet: each wait blocks for its whole timeout."""

    def __init__(self, real: Any, playback: Any) -> None:  # pyrealsense2 objects (untyped)
        self.real = real
        self.playback = playback  # released only after stop(), as the driver does

    def try_wait_for_frames(self, timeout_ms: int) -> tuple[bool, None]:
        time.sleep(timeout_ms / 1000)
        return False, None

    def stop(self) -> None:
        while self.playback.current_status() != rs.playback_status.stopped:  # as the driver's close()
            self.real.try_wait_for_frames(50)
        self.real.stop()


async def test_stalled_camera_times_out_without_blocking_the_loop(recording: Recording) -> None:
    camera = RealSenseCamera.from_file(recording[0])
    await camera.connect()
    ticks = 0

    async def ticker() -> None:
        nonlocal ticks
        while True:
            await asyncio.sleep(0.01)
            ticks += 1

    try:
        await camera.frame()
        camera._pipeline, camera._playback = StalledPipeline(camera._pipeline, camera._playback), None
        task = asyncio.create_task(ticker())
        with pytest.raises(DeviceTimeout, match="no colour frame within 0.3 s") as info:
            await camera.frame(timeout_s=0.3)
        task.cancel()
        assert ticks >= 15
        assert info.value.device == f"realsense {recording[0]}"
    finally:
        await camera.close()


async def test_playback_reads_never_block_the_loop(recording: Recording) -> None:
    camera = RealSenseCamera.from_file(recording[0])
    await camera.connect()
    loop_thread = threading.get_ident()
    ticks = 0

    async def ticker() -> None:
        nonlocal ticks
        while True:
            await asyncio.sleep(0)
            ticks += 1

    task = asyncio.create_task(ticker())
    try:
        played = await read_all(camera)
        worker = await camera._run(threading.get_ident)
        assert worker == await camera._run(threading.get_ident) != loop_thread  # one dedicated thread
    finally:
        task.cancel()
        await camera.close()
    assert len(played) == 12 and ticks >= len(played)


async def test_frame_before_connect_is_refused(recording: Recording) -> None:
    camera = RealSenseCamera.from_file(recording[0])
    with pytest.raises(DeviceNotConnected):
        await camera.frame()
    with pytest.raises(DeviceNotConnected):
        camera.info()


async def test_info_names_the_recording(recording: Recording) -> None:
    camera = RealSenseCamera.from_file(recording[0])
    await camera.connect()
    try:
        info = camera.info()
    finally:
        await camera.close()
    assert info["file"] == str(recording[0]) and info["colour"] == f"color {W}x{H}@30 bgr8"
    assert info["serial"] == "synthetic"


async def test_absent_serial_lists_connected_cameras() -> None:
    settings = RealSenseSettings(driver="realsense", serial="000000000000")
    camera = RealSenseCamera(settings)
    with pytest.raises(DeviceNotConnected, match="no RealSense with serial 000000000000 \\(connected: "):
        await camera.connect()


def test_settings_need_exactly_one_source() -> None:
    with pytest.raises(ValueError, match="exactly one"):
        RealSenseCamera(RealSenseSettings(driver="realsense"))
    with pytest.raises(ValueError, match="exactly one"):
        RealSenseCamera(RealSenseSettings(driver="realsense", serial="1", playback_file="x.db3"))


D405 = [
    StreamSpec("color", 1280, 720, 30, "rgb8"),
    StreamSpec("color", 640, 480, 90, "bgr8"),
    StreamSpec("color", 640, 480, 30, "rgb8"),
    StreamSpec("color", 640, 480, 30, "bgr8"),
    StreamSpec("depth", 848, 480, 30, "z16"),
    StreamSpec("depth", 1280, 720, 30, "z16"),
]


def test_profile_choice_prefers_bgr8_at_the_configured_mode() -> None:
    assert pick_profile(D405, "color", ("bgr8", "rgb8"), 640, 480, 30) == D405[3]
    assert pick_profile(D405, "color", ("bgr8", "rgb8"), 1280, 720, 30) == D405[0]
    assert pick_profile(D405, "color", ("bgr8", "rgb8"), 1280, 720, 90) is None


def test_depth_profile_falls_back_to_the_largest_at_the_fps() -> None:
    assert pick_depth_profile(D405, 640, 480, 30) == D405[5]
    assert pick_depth_profile(D405, 1280, 720, 30) == D405[5]
    assert pick_depth_profile(D405, 640, 480, 90) is None


def test_recorder_refuses_other_extensions(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\.db3 extension"):
        write_recording(tmp_path / "x.bag", stamped_noise(1))


def test_recorder_refuses_mismatched_frames_and_leaves_no_file(tmp_path: Path) -> None:
    frames = [*stamped_noise(2), np.zeros((H, W + 1, 3), np.uint8)]
    with pytest.raises(ValueError, match=r"frame 2: expected 48×64×3 uint8, got 48×65×3 uint8"):
        write_recording(tmp_path / "bad.db3", frames)
    assert not (tmp_path / "bad.db3").exists()


def test_recorder_refuses_depth_of_another_length(tmp_path: Path) -> None:
    depth = [np.zeros((H, W), np.uint16)] * 2
    with pytest.raises(ValueError, match="depth ran out at frame 2"):
        write_recording(tmp_path / "d.db3", stamped_noise(3), depth=depth)


def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    cli_camera.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    code: int = args.func(args)
    return code


def test_record_and_play_frames_round_trip_a_png_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "pngs"
    source.mkdir()
    frames = stamped_noise(4, seed=3)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(source / f"f{i:02d}.png"), frame)
    out = tmp_path / "pngs.db3"
    assert run_cli("record-frames", str(out), "--source", str(source), "--frames", "3") == 0
    assert run_cli("play-frames", str(out), "--out", str(tmp_path / "played")) == 0
    assert "3 frames of 64x48" in capsys.readouterr().out
    played = sorted((tmp_path / "played").glob("*.png"))
    assert len(played) == 3
    for path, expected in zip(played, frames, strict=False):
        np.testing.assert_array_equal(cv2.imread(str(path)), expected)


def test_record_frames_from_the_simulated_camera(tmp_path: Path) -> None:
    out = tmp_path / "sim.db3"
    assert run_cli("record-frames", str(out), "--frames", "3", "--lux", "40") == 0

    async def count() -> int:
        camera = RealSenseCamera.from_file(out)
        await camera.connect()
        try:
            return len(await read_all(camera))
        finally:
            await camera.close()

    assert asyncio.run(count()) == 3


def test_record_frames_says_when_the_simulated_camera_is_unavailable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "powderbot.drivers.sim.lab", None)
    with pytest.raises(ConfigError, match="simulated camera is unavailable"):
        run_cli("record-frames", str(tmp_path / "x.db3"))


def test_record_frames_refuses_a_bag_output(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"must end in \.db3"):
        run_cli("record-frames", str(tmp_path / "x.bag"), "--source", str(tmp_path))
