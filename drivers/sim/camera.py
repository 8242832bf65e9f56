"""Simulated fixed camera: renders 640×480 BGR frames of the spatula and the container.

The powder's colour fills an area of the spoon ROI that grows with the scooped volume
(`physics.fill_fraction_percent`); the container ROI shows the powder bed, or the container's
floor once it is empty. Lighting of 40, 130 and 700 lux changes brightness, colour cast and noise.
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator

import cv2
import numpy as np

from powderbot.drivers.errors import DeviceTimeout
from powderbot.drivers.lab.geometry import CameraConfig
from powderbot.drivers.protocols import Clock, Frame
from powderbot.drivers.settings import SimCameraSettings
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.world import PowderWorld

BENCH_BGR = (92, 98, 104)
CONTAINER_FLOOR_BGR = (228, 230, 232)  # the white plastic floor of an empty container
BLADE_BGR = (150, 148, 146)
SPOON_SHADE = 0.93  # the gripper shades the spatula a little relative to the container
NOISE_BANK = 6  # pre-drawn sensor-noise frames, picked at random per frame
NOISE_TILE = (127, 163)
EDGE_JITTER = 0.04  # relative sd of the visible powder area between frames


def lighting(lux: float) -> tuple[float, np.ndarray, float]:
    """Brightness gain, BGR colour cast and sensor noise (8-bit σ) at an illuminance.

    Auto-exposure compensates most of the light level; what is left is a warm cast and more
    noise in dim light, a cool cast and slight over-exposure in bright light.
    """
    u = float(np.clip(math.log(lux / 130.0) / math.log(700.0 / 130.0), -1.5, 1.5))
    gain = (lux / 130.0) ** 0.08
    warm = np.array([0.92, 1.0, 1.07])  # at 40 lux (u ≈ -0.7)
    cool = np.array([1.05, 1.0, 0.95])  # at 700 lux (u = 1)
    cast = 1.0 + (cool - 1.0) * u if u >= 0 else 1.0 + (warm - 1.0) * (-u / 0.7)
    sigma = 1.5 + 2.5 * math.sqrt(130.0 / lux)
    return gain, cast, sigma


class SimCamera:
    """Frames at `fps` of robot time, rendered from the world's state at that instant.

    Fault injection for tests: `stalled = True` stops delivery; `drop_next = n` drops n frames.
    """

    name = "sim camera"

    def __init__(self, world: PowderWorld, clock: Clock, camera: CameraConfig, settings: SimCameraSettings) -> None:
        self.world = world
        self.clock = clock
        self.camera = camera
        self.settings = settings
        self.lux = settings.lux
        self.index = 0
        self.stalled = False
        self.drop_next = 0
        self._base_cache: dict[tuple[float, bool], np.ndarray] = {}
        self._noise: dict[float, list[tuple[np.ndarray, np.ndarray]]] = {}

    def prepare(self) -> None:
        """Draw the sensor-noise bank (~0.3 s of CPU) now, not in the middle of a job; idempotent.

        Synchronous so a caller on a real-time loop can run it in a worker thread (the daemon does).
        """
        self._noise_pair(0)

    async def connect(self) -> None:
        self.prepare()

    async def close(self) -> None:
        return None

    async def frame(self, timeout_s: float = 1.0) -> Frame:
        period = 1.0 / self.settings.fps
        if self.stalled:
            await self.clock.sleep(timeout_s)
            raise DeviceTimeout(self.name, f"no frame within {timeout_s:.2f} s")
        waited = 0.0
        while True:
            await self.clock.sleep(period)
            waited += period
            if self.drop_next <= 0:
                break
            self.drop_next -= 1
            if waited >= timeout_s:
                raise DeviceTimeout(self.name, f"no frame within {timeout_s:.2f} s (frames dropped)")
        self.index += 1
        return Frame(self.index, self.clock.now(), self.render())

    async def stream(self) -> AsyncIterator[Frame]:
        """Frames at the camera's rate for as long as the caller keeps iterating."""
        while True:
            yield await self.frame()

    # --- rendering ------------------------------------------------------------------------------
    def _tint(self, bgr: tuple[int, int, int] | np.ndarray, shade: float = 1.0) -> tuple[float, ...]:
        gain, cast, _ = lighting(self.lux)
        return tuple(float(v) for v in np.clip(np.asarray(bgr, float) * cast * gain * shade, 0, 255))

    def _base(self) -> np.ndarray:
        """Bench and container, cached per lighting and whether the container still shows powder."""
        has_powder = self.world.surface_height_mm() > 0.3
        key = (self.lux, has_powder)
        if key not in self._base_cache:
            cam = self.camera
            frame = np.empty((cam.height_px, cam.width_px, 3), np.uint8)
            frame[:] = np.array(self._tint(BENCH_BGR), np.uint8)
            x, y, w, h = cam.container_roi.as_tuple()
            centre = (x + w // 2, y + h // 2)
            radius = int(max(w, h) * 0.9)
            cv2.circle(frame, centre, radius + 6, self._tint((200, 200, 200)), -1)  # rim
            inside = self.world.material.color_bgr if has_powder else CONTAINER_FLOOR_BGR
            cv2.circle(frame, centre, radius, self._tint(inside), -1)
            self._base_cache[key] = frame
        return self._base_cache[key]

    def _noise_pair(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self.lux not in self._noise:
            _, _, sigma = lighting(self.lux)
            h, w = self.camera.height_px, self.camera.width_px
            noise_rng = np.random.default_rng(self.world.seed + 7919)
            pairs = []
            for _ in range(NOISE_BANK):
                # A tile of odd size repeated over the frame: cheap to draw, no visible seams in an ROI.
                tile = noise_rng.standard_normal((NOISE_TILE[0], NOISE_TILE[1], 3), dtype=np.float32)
                reps = (-(-h // NOISE_TILE[0]), -(-w // NOISE_TILE[1]), 1)
                scaled = np.tile(tile, reps)[:h, :w] * sigma
                pairs.append((np.clip(scaled, 0, 255).astype(np.uint8), np.clip(-scaled, 0, 255).astype(np.uint8)))
            self._noise[self.lux] = pairs
        return self._noise[self.lux][k]

    def render(self) -> np.ndarray:
        """One BGR frame of the scene as it is now."""
        frame = self._base().copy()
        if self.world.spoon_visible():
            self._draw_spoon(frame)
        k = int(self.world.camera_rng.integers(NOISE_BANK))
        plus, minus = self._noise_pair(k)
        cv2.add(frame, plus, dst=frame)
        cv2.subtract(frame, minus, dst=frame)
        return frame

    def _draw_spoon(self, frame: np.ndarray) -> None:
        x, y, w, h = self.camera.spoon_roi.as_tuple()
        cx, cy = x + w // 2, y + h // 2
        bw, bh = int(w * 0.46), int(h * 0.44)
        cv2.ellipse(frame, (cx, cy), (bw, bh), 0, 0, 360, self._tint(BLADE_BGR, SPOON_SHADE), -1)
        percent = physics.fill_fraction_percent(self.world.spoon_volume_mm3())
        area_px = percent / 100.0 * w * h
        if area_px < 1.0:
            return
        # The spatula trembles a little on the arm and the heap's edge shimmers: each frame's blob
        # differs by a few per cent in area and a pixel or two in place (why Algorithm 1 averages).
        rng = self.world.camera_rng
        area_px *= float(np.clip(rng.normal(1.0, EDGE_JITTER), 0.85, 1.15))
        cx += int(rng.integers(-1, 2))
        cy += int(rng.integers(-1, 2))
        b = math.sqrt(area_px / (math.pi * 1.6))
        a = 1.6 * b
        colour = self._tint(self.world.material.color_bgr, SPOON_SHADE)
        cv2.ellipse(frame, (cx, cy), (max(1, round(a)), max(1, round(b))), 0, 0, 360, colour, -1)
        lumps = self.world.spoon.lumps_mg
        for i, lump in enumerate(lumps[:6]):
            r = max(2, int(2.0 * lump ** (1 / 3)))
            angle = 2 * math.pi * i / max(len(lumps), 1)
            centre = (int(cx + 0.5 * a * math.cos(angle)), int(cy + 0.5 * b * math.sin(angle)))
            cv2.circle(frame, centre, r, self._tint(self.world.material.color_bgr, SPOON_SHADE * 0.9), -1)
