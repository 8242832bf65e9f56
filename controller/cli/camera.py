"""`powderbot record-frames` and `play-frames`: make and check RealSense `.db3` recordings.

A recording from the simulated camera or from a folder of PNGs plays back through the same
`RealSenseCamera` driver as a recording from the lab's D405, so replay tests need no camera.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.controller.cli.common import from_schema, input_file, integer, lab_parent, use
from powderbot.drivers.errors import ConfigError

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    import numpy as np

    from powderbot.drivers.protocols import Camera


DEFAULT_SIM_FRAMES = 30
DEFAULT_MATERIAL = "SiO2"


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    record = subparsers.add_parser(
        "record-frames",
        help="write colour frames (simulated camera or PNGs) into a RealSense .db3 recording",
        description="Record frames into a real RealSense .db3 file through a software device, so it "
        "plays back like a D405 recording (for replay tests and for checking the fill estimate).",
    )
    record.add_argument("out", type=Path, metavar="OUT.db3", help="the recording to write")
    record.add_argument("--frames",
        type=integer(1, 100_000),
        metavar="N",
        help=f"how many frames (sim: {DEFAULT_SIM_FRAMES}; folder: all PNGs)",
    )
    record.add_argument(
        "--source",
        default="sim",
        metavar="sim|IMAGE_DIR",
        help="'sim' for the simulated camera, or a folder of PNG frames in name order",
    )
    record.add_argument("--fps", type=integer(1, 300), default=30, help="frame rate stored in the recording")
    use(record, lab_parent(help='lab file (default: the simulated lab)'))
    record.add_argument("--material", default=DEFAULT_MATERIAL, metavar="M", help="powder in the simulated container")
    record.add_argument(
        "--lux", type=from_schema("SimCameraSettings", "lux"), metavar="L",
        help="simulated illuminance (default: the lab's)",
    )
    record.set_defaults(func=run_record)

    play = subparsers.add_parser(
        "play-frames",
        help="play a RealSense recording through the camera driver; count frames, optionally save PNGs",
        description="Play a .db3 (or .bag) recording through the RealSense driver exactly as the "
        "controller would, print what it holds and optionally write every colour frame as a PNG.",
    )
    play.add_argument("file", type=input_file, metavar="FILE.db3", help="the recording to play")
    play.add_argument("--out", type=Path, metavar="DIR", help="write frame_NNNNNN.png files here")
    play.set_defaults(func=run_play)


def run_record(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from powderbot.drivers.realsense.recording import write_recording

    out: Path = args.out
    if out.suffix != ".db3":
        raise ConfigError(f"{out}: RealSense recordings must end in .db3 (librealsense ≥ 2.58 writes no .bag)")
    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {args.frames}")
    if args.fps < 1:
        raise ConfigError(f"--fps must be at least 1, got {args.fps}")
    if args.source == "sim":
        total = args.frames or DEFAULT_SIM_FRAMES
        frames = _sim_frames(args, total)
    else:
        paths = _png_paths(Path(args.source))[: args.frames]
        total = len(paths)
        frames = _png_frames(paths)
    try:
        count = write_recording(out, tqdm(frames, total=total, unit="frame", desc=out.name), fps=args.fps)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    print(f"wrote {count} frames to {out}")
    return 0


def run_play(args: argparse.Namespace) -> int:
    import asyncio

    import cv2

    from powderbot.drivers.realsense.camera import EndOfRecording, RealSenseCamera

    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)

    async def play() -> tuple[int, dict[str, str], tuple[int, ...]]:
        camera = RealSenseCamera.from_file(args.file)
        await camera.connect()
        count, shape = 0, ()
        try:
            while True:
                try:
                    frame = await camera.frame(timeout_s=5.0)
                except EndOfRecording:
                    break
                count, shape = count + 1, frame.color_bgr.shape
                if args.out is not None:
                    cv2.imwrite(str(args.out / f"frame_{count - 1:06d}.png"), frame.color_bgr)
            return count, camera.info(), shape
        finally:
            await camera.close()

    count, info, shape = asyncio.run(play())
    for key, value in info.items():
        print(f"{key}: {value}")
    size = f" of {shape[1]}x{shape[0]}" if shape else ""
    print(f"{count} frames{size}" + (f" written to {args.out}" if args.out is not None else ""))
    return 0


def _sim_frames(args: argparse.Namespace, n: int) -> Iterator[np.ndarray]:
    """`n` BGR frames from the simulated camera of the lab file (`--lab`, `--material`, `--lux`)."""
    from powderbot.controller.lab.config import load_lab
    from powderbot.drivers.lab.materials import library_with

    try:
        from powderbot.drivers.sim.lab import build_sim_lab
    except ImportError as exc:
        raise ConfigError(f"the simulated camera is unavailable ({exc}); use --source IMAGE_DIR") from None
    lab = load_lab(args.lab)
    material = library_with(None).get(args.material)
    if args.lux is not None and args.lux <= 0:
        raise ConfigError(f"--lux must be positive, got {args.lux}")
    camera = build_sim_lab(lab, material, lux=args.lux).camera
    return _camera_frames(camera, n)


def _camera_frames(camera: Camera, n: int) -> Iterator[np.ndarray]:
    """Pull `n` frames lazily from an async camera, one event loop for the whole run."""
    import asyncio

    with asyncio.Runner() as runner:
        runner.run(camera.connect())
        try:
            for _ in range(n):
                yield runner.run(camera.frame()).color_bgr
        finally:
            runner.run(camera.close())


def _png_paths(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise ConfigError(f"--source {folder}: neither 'sim' nor a folder of PNG frames")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".png")
    if not paths:
        raise ConfigError(f"--source {folder}: no .png files in it")
    return paths


def _png_frames(paths: list[Path]) -> Iterator[np.ndarray]:
    import cv2

    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ConfigError(f"{path}: not a PNG OpenCV can read")
        yield image
