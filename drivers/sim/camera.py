"""Simulated fixed D405: renders 640×480 BGR frames and aligned depth (mm) of the scoop station.

The scene is rendered, not drawn from the fill estimator's formula (`drivers/sim/render.py`): the
load on the blade is a heap at the powder's angle of repose holding the world's spoon volume, with
its lumps; the blade and handle are steel with highlights; the container shows its bed at the
world's surface height, or its floor once empty. All of it is projected through a pinhole model
of the D405 at the pose in `SimCameraSettings`. Illuminance switches ceiling fixtures (shading and
shadows change), auto-exposure and white balance follow it, and sensor noise grows with gain.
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
from powderbot.drivers.sim import physics, render, spatula
from powderbot.drivers.sim.world import PowderWorld

TREMBLE_MM = 0.05  # sd of the blade's position between frames: the arm at standstill, servoing
CACHE_LIMIT = 64  # entries per cache; beyond it the oldest go (a long run meets many bed heights)
_SHARED_SCENES: dict[tuple, render.StaticScene] = {}  # ray-cast scenes (~0.3 s each), across cameras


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
        st = settings
        self.pinhole = render.Pinhole.look_at(
            np.array(st.position_m) * 1000.0,
            np.array(st.look_at_m) * 1000.0,
            st.fx_px,
            st.fy_px,
            st.cx_px,
            st.cy_px,
            camera.width_px,
            camera.height_px,
        )
        self._scenes: dict[float, render.StaticScene] = {}
        self._exposures: dict[tuple[float, float], tuple[render.Exposure, np.ndarray]] = {}
        self._bases: dict[tuple, np.ndarray] = {}
        self._clouds: dict[tuple, tuple[render.SpoonCloud, np.ndarray]] = {}
        self._noise: dict[float, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._depth_noise: list[np.ndarray] = []
        self._sigma_key: float | None = None
        self._sigma = np.zeros(0, np.float32)
        self._render_at_s: float | None = None  # a frame's instant (a bare render() shows the blade at rest)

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
        self._render_at_s = self.clock.now()
        try:
            colour, depth = self.render_with_depth()
        finally:
            self._render_at_s = None
        return Frame(self.index, self.clock.now(), colour, depth_mm=depth)

    async def stream(self) -> AsyncIterator[Frame]:
        """Frames at the camera's rate for as long as the caller keeps iterating."""
        while True:
            yield await self.frame()

    # --- rendering ------------------------------------------------------------------------------
    def _bed_key_mm(self) -> float:
        """Bed height rounded to 0.1 mm: the static scene is re-cast only when the bed visibly moves."""
        return round(self.world.surface_height_mm(), 1)

    def _scene(self, bed_mm: float) -> render.StaticScene:
        if bed_mm not in self._scenes:
            lab = self.world.lab
            st = self.settings
            centre = (lab.locations.scoop_station.x_m * 1000.0, lab.locations.scoop_station.y_m * 1000.0)
            # Shared between cameras of the same lab: experiments build one sim lab per trial.
            key = (
                st.position_m,
                st.look_at_m,
                st.fx_px,
                st.fy_px,
                st.cx_px,
                st.cy_px,
                self.camera.width_px,
                self.camera.height_px,
                centre,
                lab.container.inner_radius_mm,
                lab.container.bottom_z_m,
                lab.container.depth_mm,
                bed_mm,
                self.world.material.color_rgb,
            )
            if key not in _SHARED_SCENES:
                _trim(_SHARED_SCENES, 8)
                _SHARED_SCENES[key] = render.cast_static_scene(
                    self.pinhole,
                    centre,
                    lab.container.inner_radius_mm,
                    lab.container.bottom_z_m * 1000.0,
                    lab.container.depth_mm,
                    bed_mm,
                    render.srgb_to_linear(self.world.material.color_rgb).astype(np.float32),
                )
            _trim(self._scenes, 4)
            self._scenes[bed_mm] = _SHARED_SCENES[key]
        return self._scenes[bed_mm]

    def _exposure(self, bed_mm: float) -> tuple[render.Exposure, np.ndarray]:
        """Auto-exposure and white balance metered on the static scene, and its 8-bit frame."""
        key = (self.lux, bed_mm)
        if key not in self._exposures:
            scene, light = self._scene(bed_mm), render.lighting_at(self.lux)
            n = len(light.directions)
            radiance = scene.albedo * render.irradiance(scene.normals, light, scene.visibility[..., :n])
            mean_rgb = radiance.reshape(-1, 3).mean(axis=0)
            exposure_ms, gain = render.auto_exposure(mean_rgb, self.settings.exposure_max_ms, self.settings.gain_max)
            scale = render.sensor_fraction_per_lux(exposure_ms, gain)
            grey_world = mean_rgb[1] / mean_rgb
            wb = 1.0 + render.AWB_STRENGTH * (grey_world - 1.0)
            exp = render.Exposure(exposure_ms, gain, scale, wb, render.noise_sigma_8bit(gain))
            _trim(self._exposures, CACHE_LIMIT)
            self._exposures[key] = (exp, render.encode_srgb8(radiance * (scale * wb)))
        return self._exposures[key]

    def exposure(self) -> render.Exposure:
        """What auto-exposure chose for the scene as it is now (tests and the docs read it)."""
        return self._exposure(self._bed_key_mm())[0]

    def _spoon_outline_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Blade rectangle (with the heap's height) and handle, in world mm, for shadow casting."""
        tcp = self.world.tcp
        length, width = physics.BLADE_LENGTH_MM, physics.BLADE_WIDTH_MM
        top = 2.0
        blade = np.array([[sx * length / 2, sy * width / 2, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, top)])
        rise = math.radians(render.HANDLE_RISE_DEG)
        r = render.HANDLE_RADIUS_MM
        ends = [(-length / 2 - s * math.cos(rise), r + s * math.sin(rise)) for s in (0.0, render.HANDLE_LENGTH_MM)]
        handle = np.array([[x, sy * r, z] for x, z in ends for sy in (-1, 1)])
        centre = np.array(tcp.position()) * 1000.0
        return (
            render.blade_to_world(blade, centre, tcp.pitch_deg, tcp.yaw_deg),
            render.blade_to_world(handle, centre, tcp.pitch_deg, tcp.yaw_deg),
        )

    def _base(self, bed_mm: float, spoon: bool) -> np.ndarray:
        """The static frame with the spatula's shadows on bed and bench, cached per pose to 0.5 mm."""
        tcp = self.world.tcp
        pose = (
            round(tcp.x_m * 2000),
            round(tcp.y_m * 2000),
            round(tcp.z_m * 2000),
            round(tcp.pitch_deg),
            round(tcp.yaw_deg),
        )
        key = (self.lux, bed_mm, spoon, pose if spoon else None)
        if key in self._bases:
            return self._bases[key]
        exp, static8 = self._exposure(bed_mm)
        frame = static8.copy()
        if spoon:
            scene, light = self._scene(bed_mm), render.lighting_at(self.lux)
            h, w = frame.shape[:2]
            lab = self.world.lab
            planes = ((2, lab.container.bottom_z_m * 1000.0 + max(bed_mm, 0.0)), (0, lab.container.bottom_z_m * 1000.0))
            lit = scene.visibility[..., : len(light.directions)].copy()
            touched = np.zeros((h, w), bool)
            surface_z = scene.points_mm[..., 2]
            for i, direction in enumerate(light.directions):
                mask = np.zeros((h, w), np.uint8)
                for outline in self._spoon_outline_mm():
                    for _, z_plane in planes:
                        cv2.fillPoly(mask, [render.shadow_polygon_px(self.pinhole, outline, direction, z_plane)], 1)
                on_plane = (
                    mask.astype(bool) & (scene.normals[..., 2] > 0.99) & (surface_z < self.world.tcp.z_m * 1000.0)
                )
                lit[on_plane, i] = 0.0
                touched |= on_plane
            if touched.any():
                radiance = scene.albedo[touched] * render.irradiance(scene.normals[touched], light, lit[touched])
                frame[touched] = render.encode_srgb8(radiance * (exp.scale * exp.wb_rgb))
        _trim(self._bases, CACHE_LIMIT)
        self._bases[key] = frame
        return frame

    def _spoon_colours(self) -> tuple[render.SpoonCloud, np.ndarray]:
        """The load's surface points and their shaded 8-bit colours, cached per load, light and pitch."""
        spoon, material, tcp = self.world.spoon, self.world.material, self.world.tcp
        lumps = tuple(round(m, 4) for m in spoon.lumps_mg)
        key = (
            round(spoon.volume_mm3(material), 3),
            lumps,
            self.lux,
            self._bed_key_mm(),
            round(tcp.pitch_deg, 1),
            round(tcp.yaw_deg, 1),
        )
        if key in self._clouds:
            return self._clouds[key]
        cloud = render.spoon_cloud(
            spoon.volume_mm3(material),
            list(spoon.lumps_mg),
            material.density_mg_per_mm3,
            physics.heap_angle_deg(material),
            render.srgb_to_linear(material.color_rgb),
            physics.BLADE_LENGTH_MM,
            physics.BLADE_WIDTH_MM,
            spatula.CAVITY_DEPTH_MM,
            seed=hash(lumps) & 0xFFFFFFFF,
        )
        exp, _ = self._exposure(self._bed_key_mm())
        light = render.lighting_at(self.lux)
        centre = np.array(tcp.position()) * 1000.0
        world_pts = render.blade_to_world(cloud.points_mm, centre, tcp.pitch_deg, tcp.yaw_deg)
        normals = render.blade_to_world(cloud.normals, np.zeros(3), tcp.pitch_deg, tcp.yaw_deg)
        view = self.pinhole.position_mm - world_pts
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        radiance = cloud.albedo * render.irradiance(normals, light)
        radiance[cloud.metal] += render.specular(normals[cloud.metal], view[cloud.metal], light)
        colours = render.encode_srgb8(radiance * (exp.scale * exp.wb_rgb))
        _trim(self._clouds, CACHE_LIMIT)
        self._clouds[key] = (cloud, colours)
        return cloud, colours

    def _noise_pair(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self.lux not in self._noise:
            sigma = self.exposure().noise_sigma_8bit
            h, w = self.camera.height_px, self.camera.width_px
            noise_rng = np.random.default_rng(self.world.seed + 7919)
            pairs = []
            for _ in range(render.NOISE_BANK):
                # A tile of odd size repeated over the frame: cheap to draw, no visible seams in an ROI.
                tile = noise_rng.standard_normal((render.NOISE_TILE[0], render.NOISE_TILE[1], 3), dtype=np.float32)
                reps = (-(-h // render.NOISE_TILE[0]), -(-w // render.NOISE_TILE[1]), 1)
                scaled = np.tile(tile, reps)[:h, :w] * sigma
                pairs.append((np.clip(scaled, 0, 255).astype(np.uint8), np.clip(-scaled, 0, 255).astype(np.uint8)))
            _trim(self._noise, 4)
            self._noise[self.lux] = pairs
            if not self._depth_noise:
                for _ in range(render.NOISE_BANK):
                    tile = noise_rng.standard_normal(render.NOISE_TILE, dtype=np.float32)
                    reps2 = (-(-h // render.NOISE_TILE[0]), -(-w // render.NOISE_TILE[1]))
                    self._depth_noise.append(np.tile(tile, reps2)[:h, :w].copy())
        return self._noise[self.lux][k]

    def render(self) -> np.ndarray:
        """One BGR frame of the scene as it is now."""
        return self.render_with_depth()[0]

    def render_with_depth(self) -> tuple[np.ndarray, np.ndarray]:
        """One BGR frame and its aligned depth (float32 mm along the optical axis, 0 = no depth)."""
        bed_mm = self._bed_key_mm()
        scene = self._scene(bed_mm)
        visible = self.world.spoon_visible()
        frame = self._base(bed_mm, visible).copy()
        depth = scene.depth_mm.copy()
        if visible:
            self._draw_spoon(frame, depth)
        rng = self.world.camera_rng
        k = int(rng.integers(render.NOISE_BANK))
        plus, minus = self._noise_pair(k)
        cv2.add(frame, plus, dst=frame)
        cv2.subtract(frame, minus, dst=frame)
        # Stereo depth error grows as Z²: σ_Z = Z²·σ_d / (f·B), from the static scene's depth (cached).
        depth += self._depth_sigma(bed_mm) * self._depth_noise[k]
        depth[depth < render.DEPTH_MIN_MM] = 0.0
        return frame, depth

    def _depth_sigma(self, bed_mm: float) -> np.ndarray:
        if self._sigma_key != bed_mm:
            z = self._scene(bed_mm).depth_mm
            self._sigma = (
                z * z * np.float32(render.DISPARITY_NOISE_PX / (self.pinhole.fx_px * render.STEREO_BASELINE_MM))
            )
            self._sigma_key = bed_mm
        return self._sigma

    def _draw_spoon(self, frame: np.ndarray, depth: np.ndarray) -> None:
        cloud, colours = self._spoon_colours()
        tcp = self.world.tcp
        # The blade trembles a little on the arm: each frame's edges land on slightly different pixels;
        # right after a motion it also rings (the world's tool vibration), so a still blade and a
        # vibrating one look different and the sampler can tell them apart from the pixels alone.
        jitter = self.world.camera_rng.normal(0.0, TREMBLE_MM, 3)
        ringing = np.array(self.world.tool_vibration_mm(self._render_at_s)) if self._render_at_s is not None else 0.0
        centre = np.array(tcp.position()) * 1000.0 + jitter + ringing
        pts = render.blade_to_world(cloud.points_mm, centre, tcp.pitch_deg, tcp.yaw_deg)
        u, v, z = self.pinhole.project(pts)
        pix, win = render.splat(u, v, z, self.camera.width_px, self.camera.height_px)
        flat_depth = depth.reshape(-1)
        front = z[win] < flat_depth[pix]
        pix, win = pix[front], win[front]
        frame.reshape(-1, 3)[pix] = colours[win]
        flat_depth[pix] = z[win]


def _trim(cache: dict, limit: int) -> None:
    """Drop the oldest entries so a cache holds fewer than `limit`."""
    while len(cache) >= limit:
        cache.pop(next(iter(cache)))
