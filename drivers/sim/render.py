"""A small physically-based renderer of the scoop station, for the simulated D405.

Everything is in millimetres in the robot's base frame. The static scene (bench, container, powder
bed) is ray-cast once per illuminance and bed height; the spatula (metal blade and handle, the
powder heap on it, lumps) is a cloud of surface points splatted through the same pinhole camera
with a z-buffer. Light is a set of ceiling fixtures (more of them lit for more lux) plus diffuse
ambient; the sensor has auto-exposure, shot and read noise and grey-world white balance. Nothing
here reads the fill estimator: what the estimator sees follows from geometry, light and colour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from powderbot.drivers.sim import spatula

# --- the bench ---------------------------------------------------------------------------------
BENCH_SRGB = (104, 98, 92)  # dark grey laminate bench top
CONTAINER_SRGB = (232, 230, 228)  # white polypropylene container, wall and floor
CONTAINER_WALL_MM = 2.0
STEEL_ALBEDO = 0.22  # diffuse part of brushed stainless steel
STEEL_SPECULAR = 0.55  # specular reflectance of steel at these angles
STEEL_SHININESS = 40.0  # Blinn-Phong exponent of a brushed finish
HANDLE_RADIUS_MM = 1.5
HANDLE_LENGTH_MM = 60.0
HANDLE_RISE_DEG = 12.0  # the handle climbs from the blade towards the gripper
SPLAT_STEP_MM = 0.1  # surface sampling of the spatula: < 1 px at the camera's 6 px/mm
THIN_FILM_MM = 0.05  # powder thinner than this lets the blade show through
GRAIN_TEXTURE = 0.05  # relative albedo variation of the powder surface (granular speckle)

# --- light -------------------------------------------------------------------------------------
# Ceiling fixtures as (elevation°, azimuth°) of the direction towards them; the first is the one
# left lit in the dimmest condition. The paper varied illuminance by switching fixtures (Section 3.3).
FIXTURES_DEG = ((62.0, 200.0), (70.0, 20.0), (55.0, 110.0), (75.0, 290.0), (58.0, 330.0), (66.0, 160.0))
LUX_PER_FIXTURE = 120.0  # horizontal illuminance one fixture adds at the bench
AMBIENT_SHARE = 0.3  # inter-reflected light from walls and ceiling, of the fixtures' own light
DAYLIGHT_LUX = 12.0  # cool spill from windows and corridor, always there
FIXTURE_RGB = np.array([1.0, 0.93, 0.80])  # 4000 K fluorescent, linear sRGB, G = 1 near
DAYLIGHT_RGB = np.array([0.93, 1.0, 1.10])  # 6500 K
AWB_STRENGTH = 0.8  # grey-world white balance corrects most, not all, of a colour cast

# --- sensor (OV9782 class, 3 µm global shutter; order-of-magnitude assumptions, not fitted) --------
F_NUMBER = 2.0
SATURATION_LUX_S = 0.3  # sensor-plane exposure that fills the well at unit gain
FULL_WELL_E = 10000.0
READ_NOISE_E = 3.0
AE_TARGET = 0.18  # auto-exposure brings the frame's mean to mid-grey (linear)
EXPOSURE_MIN_MS = 0.1
NOISE_BANK = 6
NOISE_TILE = (127, 163)
# --- depth: D405 stereo, 18 mm baseline, sub-pixel disparity noise ---------------------------------
STEREO_BASELINE_MM = 18.0
DISPARITY_NOISE_PX = 0.08
# Min-Z ∝ f·B / max disparity: ~7 cm at 1280×720 (datasheet), 2/3 of it at 640×480 (f scaled by 2/3).
DEPTH_MIN_MM = 47.0  # nearer than this the D405 gives no depth (0)


def srgb_to_linear(srgb: tuple[int, int, int] | np.ndarray) -> np.ndarray:
    """8-bit sRGB to linear reflectance in [0, 1]: colours are given as sRGB, light adds linearly."""
    c = np.asarray(srgb, np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _lut_linear_to_srgb8() -> np.ndarray:
    x = np.linspace(0.0, 1.0, 4096)
    y = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)


_SRGB_LUT = _lut_linear_to_srgb8()


def encode_srgb8(linear_rgb: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] (any shape, last axis RGB) to 8-bit BGR through the sRGB curve."""
    idx = np.clip(linear_rgb * 4095.0, 0, 4095).astype(np.int32)
    return _SRGB_LUT[idx[..., ::-1]]


@dataclass(frozen=True)
class Pinhole:
    """The D405 colour stream as a pinhole camera: position, world→camera rotation, intrinsics."""

    position_mm: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3), rows are the camera's x (right), y (down), z (forward) axes
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int

    @classmethod
    def look_at(
        cls,
        position_mm: np.ndarray,
        target_mm: np.ndarray,
        fx_px: float,
        fy_px: float,
        cx_px: float,
        cy_px: float,
        width_px: int,
        height_px: int,
    ) -> Pinhole:
        """A camera at `position_mm` looking at `target_mm`, image rows level with the bench."""
        forward = target_mm - position_mm
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return cls(position_mm, np.stack([right, down, forward]), fx_px, fy_px, cx_px, cy_px, width_px, height_px)

    def project(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v) and depth Z (mm, along the optical axis) of N×3 world points."""
        cam = (points_mm - self.position_mm) @ self.rotation.T
        z = cam[:, 2]
        return self.fx_px * cam[:, 0] / z + self.cx_px, self.fy_px * cam[:, 1] / z + self.cy_px, z

    def rays(self) -> np.ndarray:
        """Unit world directions of every pixel's centre, H×W×3."""
        u, v = np.meshgrid(np.arange(self.width_px) + 0.0, np.arange(self.height_px) + 0.0)
        cam = np.stack([(u - self.cx_px) / self.fx_px, (v - self.cy_px) / self.fy_px, np.ones_like(u)], -1)
        world = cam @ self.rotation
        return world / np.linalg.norm(world, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Lighting:
    """Directions (towards the light), colours and irradiances of what lights the bench at `lux`."""

    lux: float
    directions: np.ndarray  # (n, 3) unit vectors
    irradiance_rgb: np.ndarray  # (n, 3): lux on a surface facing each light, times its colour
    ambient_rgb: np.ndarray  # (3,) lux from the upper hemisphere, times its colour


def lighting_at(lux: float) -> Lighting:
    """Fixtures switched on for `lux`: one per 120 lux (at least one), the rest ambient and daylight.

    Fewer fixtures mean a dominant direction, hard shadows and a cooler cast from daylight; more
    fixtures mean shadows from many directions that fill each other in.
    """
    daylight = min(DAYLIGHT_LUX, 0.5 * lux)
    artificial = lux - daylight
    n = int(np.clip(math.ceil(artificial / LUX_PER_FIXTURE), 1, len(FIXTURES_DEG)))
    directions, irradiance = [], []
    for elev_deg, azim_deg in FIXTURES_DEG[:n]:
        e, a = math.radians(elev_deg), math.radians(azim_deg)
        directions.append([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        horizontal = (1.0 - AMBIENT_SHARE) * artificial / n
        irradiance.append(FIXTURE_RGB * horizontal / math.sin(e))
    ambient = FIXTURE_RGB * AMBIENT_SHARE * artificial + DAYLIGHT_RGB * daylight
    return Lighting(lux, np.array(directions), np.array(irradiance), ambient)


def irradiance(normals: np.ndarray, light: Lighting, visibility: np.ndarray | None = None) -> np.ndarray:
    """Lux (RGB) arriving on surfaces with these normals; `visibility` (…×n) of each light, 1 = lit."""
    cos = np.clip(normals @ light.directions.T, 0.0, None)
    if visibility is not None:
        cos = cos * visibility
    sky = 0.5 * (1.0 + normals[..., 2:3])  # an upper-hemisphere ambient: floors get all, walls half
    return cos @ light.irradiance_rgb + sky * light.ambient_rgb


def specular(normals: np.ndarray, view_dirs: np.ndarray, light: Lighting) -> np.ndarray:
    """Blinn-Phong highlight (lux-equivalent RGB) of steel: bright where a fixture mirrors into the lens."""
    half = light.directions[None, :, :] + view_dirs[:, None, :]
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    n_dot_h = np.clip(np.einsum("pk,plk->pl", normals, half), 0.0, None)
    lit = (normals @ light.directions.T) > 0
    lobe = (STEEL_SHININESS + 8.0) / 8.0 * n_dot_h**STEEL_SHININESS * lit
    return STEEL_SPECULAR * (lobe @ light.irradiance_rgb)


@dataclass(frozen=True)
class Exposure:
    """Auto-exposure's choice and the sensor's noise at it, for one illuminance."""

    exposure_ms: float
    gain: float
    scale: float  # linear full-scale fraction per (reflectance × lux)
    wb_rgb: np.ndarray  # white-balance gains
    noise_sigma_8bit: float  # σ of sensor noise at mid-grey, in 8-bit sRGB steps


def sensor_fraction_per_lux(exposure_ms: float, gain: float) -> float:
    """Full-scale fraction a white Lambertian surface reaches per lux: E_sensor = ρE/(4N²)."""
    return gain * exposure_ms / 1000.0 / (4.0 * F_NUMBER**2) / SATURATION_LUX_S


def auto_exposure(mean_radiance_rgb: np.ndarray, exposure_max_ms: float, gain_max: float) -> tuple[float, float]:
    """Exposure first, then gain, to bring the metered mean (ρ·lux) to AE_TARGET; clipped to limits."""
    metered = float(np.mean(mean_radiance_rgb))
    per_ms = sensor_fraction_per_lux(1.0, 1.0) * metered
    needed = AE_TARGET / max(per_ms, 1e-12)  # ms at unit gain
    exposure = float(np.clip(needed, EXPOSURE_MIN_MS, exposure_max_ms))
    gain = float(np.clip(needed / exposure, 1.0, gain_max))
    return exposure, gain


def noise_sigma_8bit(gain: float) -> float:
    """Shot and read noise at the mid-grey target, in 8-bit steps after the sRGB curve."""
    electrons = AE_TARGET * FULL_WELL_E / gain
    sigma_fraction = math.sqrt(electrons + READ_NOISE_E**2) / FULL_WELL_E * gain
    slope = 1.055 / 2.4 * AE_TARGET ** (1 / 2.4 - 1)  # d(sRGB)/d(linear) at mid-grey
    return sigma_fraction * slope * 255.0


# --- the static scene --------------------------------------------------------------------------
@dataclass(frozen=True)
class StaticScene:
    """Per-pixel geometry of bench, container and bed: what each ray hits, where, facing where."""

    points_mm: np.ndarray  # H×W×3
    normals: np.ndarray  # H×W×3
    albedo: np.ndarray  # H×W×3 linear RGB
    depth_mm: np.ndarray  # H×W, Z along the optical axis
    visibility: np.ndarray  # H×W×len(FIXTURES_DEG): 1 where the container casts no shadow


def _cylinder_roots(
    origin: np.ndarray, dirs: np.ndarray, centre: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters where rays meet a vertical cylinder (NaN where they miss)."""
    ox, oy = origin[..., 0] - centre[0], origin[..., 1] - centre[1]
    dx, dy = dirs[..., 0], dirs[..., 1]
    a = dx * dx + dy * dy
    b = 2.0 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(disc)
        t1, t2 = (-b - root) / (2.0 * a), (-b + root) / (2.0 * a)
    return t1, t2


def _container_shadow(
    points: np.ndarray,
    surface: np.ndarray,
    light_dir: np.ndarray,
    centre: np.ndarray,
    r_in: float,
    r_out: float,
    z_bench: float,
    z_rim: float,
) -> np.ndarray:
    """1 where a point sees the light past the container's wall, else 0 (bed and bench only)."""
    vis = np.ones(points.shape[:-1], np.float32)
    dirs = np.broadcast_to(light_dir, points.shape)
    # Bed/floor points: the ray leaves the inner cylinder; below the rim means the wall is in the way.
    _, t_out = _cylinder_roots(points, dirs, centre, r_in)
    z_out = points[..., 2] + t_out * light_dir[2]
    inside = surface == 2
    vis[inside & (z_out < z_rim)] = 0.0
    # Bench points: the ray meets the outer wall below the rim.
    t_in, _ = _cylinder_roots(points, dirs, centre, r_out)
    z_in = points[..., 2] + t_in * light_dir[2]
    bench = surface == 0
    vis[bench & (t_in > 0) & (z_in < z_rim) & (z_in > z_bench)] = 0.0
    return vis


def cast_static_scene(
    cam: Pinhole,
    centre_xy_mm: tuple[float, float],
    inner_radius_mm: float,
    bottom_z_mm: float,
    depth_mm: float,
    bed_height_mm: float,
    bed_albedo: np.ndarray,
) -> StaticScene:
    """Ray-cast bench, container wall, rim and bed (or floor) for every pixel: ~100 ms, cached by the caller."""
    rays = cam.rays()
    origin = np.broadcast_to(cam.position_mm, rays.shape)
    centre = np.array([centre_xy_mm[0], centre_xy_mm[1]])
    r_in, r_out = inner_radius_mm, inner_radius_mm + CONTAINER_WALL_MM
    z_bench, z_rim = bottom_z_mm, bottom_z_mm + depth_mm
    z_bed = bottom_z_mm + max(bed_height_mm, 0.0)
    big = np.full(rays.shape[:-1], np.inf)
    hits = []  # (t, surface id)  0 bench, 1 rim, 2 bed, 3 outer wall, 4 inner wall

    def radial(t: np.ndarray) -> np.ndarray:
        p = origin + rays * np.where(np.isfinite(t), t, 0.0)[..., None]
        return np.hypot(p[..., 0] - centre[0], p[..., 1] - centre[1])

    with np.errstate(divide="ignore", invalid="ignore"):
        for z_plane, sid in ((z_bench, 0), (z_rim, 1), (z_bed, 2)):
            t = (z_plane - origin[..., 2]) / rays[..., 2]
            t = np.where(t > 0, t, np.inf)
            r = radial(t)
            ok = {0: r > r_out, 1: (r >= r_in) & (r <= r_out), 2: r < r_in}[sid]
            hits.append((np.where(ok, t, big), sid))
        t1, _ = _cylinder_roots(origin, rays, centre, r_out)
        z1 = origin[..., 2] + t1 * rays[..., 2]
        hits.append((np.where((t1 > 0) & (z1 >= z_bench) & (z1 <= z_rim), t1, big), 3))
        _, t2 = _cylinder_roots(origin, rays, centre, r_in)
        z2 = origin[..., 2] + t2 * rays[..., 2]
        hits.append((np.where((t2 > 0) & (z2 >= z_bed) & (z2 <= z_rim), t2, big), 4))
    ts = np.stack([h[0] for h in hits])
    which = np.argmin(ts, axis=0)
    t = np.take_along_axis(ts, which[None], 0)[0]
    surface = np.array([h[1] for h in hits])[which]
    surface = np.where(np.isfinite(t), surface, 0)
    t = np.where(np.isfinite(t), t, 5000.0)
    points = origin + rays * t[..., None]
    normals = np.zeros_like(points)
    normals[..., 2] = 1.0
    for sid, sign in ((3, 1.0), (4, -1.0)):
        m = surface == sid
        dx, dy = points[m, 0] - centre[0], points[m, 1] - centre[1]
        norm = np.hypot(dx, dy)
        normals[m, 0], normals[m, 1], normals[m, 2] = sign * dx / norm, sign * dy / norm, 0.0
    bench, plastic = srgb_to_linear(BENCH_SRGB), srgb_to_linear(CONTAINER_SRGB)
    albedo = np.where((surface == 0)[..., None], bench, plastic)
    if bed_height_mm > 0.3:
        albedo = np.where((surface == 2)[..., None], bed_albedo, albedo)
    light_all = [_fixture_dir(i) for i in range(len(FIXTURES_DEG))]
    visibility = np.stack(
        [_container_shadow(points, surface, d, centre, r_in, r_out, z_bench, z_rim) for d in light_all], -1
    )
    depth = (points - cam.position_mm) @ cam.rotation[2]
    return StaticScene(
        points.astype(np.float32),
        normals.astype(np.float32),
        albedo.astype(np.float32),
        depth.astype(np.float32),
        visibility,
    )


def _fixture_dir(i: int) -> np.ndarray:
    e, a = (math.radians(x) for x in FIXTURES_DEG[i])
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


# --- the spatula and its load ------------------------------------------------------------------
@dataclass(frozen=True)
class SpoonCloud:
    """Surface points of spatula and load in the blade's frame (mm; x along the blade, z up)."""

    points_mm: np.ndarray  # N×3
    normals: np.ndarray  # N×3
    albedo: np.ndarray  # N×3 linear RGB
    metal: np.ndarray  # N bool


def bowl_profile_mm(
    x_mm: np.ndarray,
    y_mm: np.ndarray,
    bowl_mm: float,
    cavity_length_mm: float = spatula.CAVITY_LENGTH_MM,
    cavity_width_mm: float = spatula.CAVITY_WIDTH_MM,
) -> np.ndarray:
    """Depth of the cavity below the rim plane: half an ellipsoid under the opening, 0 on the rim."""
    r2 = (2.0 * x_mm / cavity_length_mm) ** 2 + (2.0 * y_mm / cavity_width_mm) ** 2
    return bowl_mm * np.sqrt(np.clip(1.0 - r2, 0.0, None))


def heap_surface_mm(
    volume_mm3: float,
    angle_deg: float,
    length_mm: float,
    width_mm: float,
    bowl_mm: float,
    step_mm: float = SPLAT_STEP_MM,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Grid (x, y), blade top and powder top (mm) of `volume_mm3` heaped at the angle of repose.

    The pile is the steepest heap the blade's rectangle can carry (a roof rising at tan φ from the
    edges), lowered until it holds the volume: a small load is a ridge sunk into the dish, a large
    one covers the blade to its edges.
    """
    xs = np.arange(-length_mm / 2 + step_mm / 2, length_mm / 2, step_mm)
    ys = np.arange(-width_mm / 2 + step_mm / 2, width_mm / 2, step_mm)
    x, y = np.meshgrid(xs, ys)
    blade = -bowl_profile_mm(x, y, bowl_mm)
    roof = math.tan(math.radians(angle_deg)) * np.minimum(length_mm / 2 - np.abs(x), width_mm / 2 - np.abs(y))
    cell = step_mm * step_mm

    def held(drop: float) -> float:
        return float(np.maximum(roof - drop - blade, 0.0).sum() * cell)

    if volume_mm3 <= 0.0:
        return x, y, blade, blade.copy()
    lo, hi = -20.0, float(roof.max() + bowl_mm)  # drop: negative raises the roof above its stable height
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if held(mid) > volume_mm3 else (lo, mid)
    return x, y, blade, np.maximum(roof - 0.5 * (lo + hi), blade)


def spoon_cloud(
    volume_mm3: float,
    lumps_mg: list[float],
    density_mg_per_mm3: float,
    angle_deg: float,
    powder_albedo: np.ndarray,
    length_mm: float,
    width_mm: float,
    bowl_mm: float,
    seed: int,
) -> SpoonCloud:
    """Points of the blade (steel), the heap and lumps (powder) on it, and the handle (steel)."""
    rng = np.random.default_rng(seed)
    x, y, blade, top = heap_surface_mm(
        volume_mm3 - sum(lumps_mg) / density_mg_per_mm3 if lumps_mg else volume_mm3,
        angle_deg,
        length_mm,
        width_mm,
        bowl_mm,
    )
    for mass in lumps_mg:  # a lump is a sphere of the powder's bulk density resting on the heap
        r = 0.5 * (6.0 * mass / (math.pi * density_mg_per_mm3)) ** (1 / 3)
        cx = rng.uniform(-length_mm / 2 + r, length_mm / 2 - r) if length_mm > 2 * r else 0.0
        cy = rng.uniform(-width_mm / 2 + r, width_mm / 2 - r) if width_mm > 2 * r else 0.0
        iy, ix = np.unravel_index(np.argmin((x - cx) ** 2 + (y - cy) ** 2), x.shape)
        base = top[iy, ix] - 0.3 * r
        cap = base + np.sqrt(np.clip(r * r - (x - cx) ** 2 - (y - cy) ** 2, 0.0, None))
        top = np.where((x - cx) ** 2 + (y - cy) ** 2 < r * r, np.maximum(top, cap), top)
    gy, gx = np.gradient(top, SPLAT_STEP_MM)
    normals = np.stack([-gx, -gy, np.ones_like(top)], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    powder = (top - blade) > THIN_FILM_MM
    texture = 1.0 + GRAIN_TEXTURE * rng.standard_normal(top.shape)
    albedo = np.where(powder[..., None], powder_albedo * texture[..., None], STEEL_ALBEDO)
    pts = np.stack([x, y, top], -1).reshape(-1, 3)
    nrm, alb, metal = normals.reshape(-1, 3), albedo.reshape(-1, 3), ~powder.ravel()
    # The handle: a steel rod from the blade's back edge, rising towards the gripper.
    s = np.arange(0.0, HANDLE_LENGTH_MM, SPLAT_STEP_MM * 1.5)
    ang = np.linspace(0.0, 2 * math.pi, 24, endpoint=False)
    ss, aa = np.meshgrid(s, ang)
    rise = math.radians(HANDLE_RISE_DEG)
    axis = np.stack(
        [-length_mm / 2 - ss * math.cos(rise), np.zeros_like(ss), HANDLE_RADIUS_MM + ss * math.sin(rise)], -1
    )
    # Unit vectors around the rod's axis (−cos r, 0, sin r): y and (sin r, 0, cos r).
    radial = np.stack([math.sin(rise) * np.sin(aa), np.cos(aa), math.cos(rise) * np.sin(aa)], -1)
    hp = (axis + HANDLE_RADIUS_MM * radial).reshape(-1, 3)
    hn = radial.reshape(-1, 3)
    return SpoonCloud(
        np.concatenate([pts, hp]).astype(np.float32),
        np.concatenate([nrm, hn]).astype(np.float32),
        np.concatenate([alb, np.full((len(hp), 3), STEEL_ALBEDO)]).astype(np.float32),
        np.concatenate([metal, np.ones(len(hp), bool)]),
    )


def blade_to_world(points_mm: np.ndarray, centre_mm: np.ndarray, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Blade-frame points placed at the TCP: pitch (tip down positive) about y, then yaw about z."""
    p, w = math.radians(pitch_deg), math.radians(yaw_deg)
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(w), -math.sin(w), 0], [math.sin(w), math.cos(w), 0], [0, 0, 1]])
    return points_mm @ (rz @ ry).T + centre_mm


def splat(u: np.ndarray, v: np.ndarray, z: np.ndarray, width_px: int, height_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point per pixel: (flat pixel indices, index of the point that wins each)."""
    ui, vi = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    ok = (ui >= 0) & (ui < width_px) & (vi >= 0) & (vi < height_px) & (z > 0)
    idx = np.nonzero(ok)[0]
    pix = vi[idx] * width_px + ui[idx]
    order = np.lexsort((z[idx], pix))
    pix_sorted = pix[order]
    first = np.ones(len(order), bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    return pix_sorted[first], idx[order][first]


def shadow_polygon_px(cam: Pinhole, outline_mm: np.ndarray, light_dir: np.ndarray, plane_z_mm: float) -> np.ndarray:
    """The spatula's outline cast along a light onto a horizontal plane, as image pixels (for fillPoly)."""
    t = (outline_mm[:, 2] - plane_z_mm) / max(light_dir[2], 1e-6)
    ground = outline_mm - t[:, None] * light_dir[None, :]
    u, v, _ = cam.project(ground)
    hull = cv2.convexHull(np.stack([u, v], -1).astype(np.float32))
    return np.round(hull).astype(np.int32)
