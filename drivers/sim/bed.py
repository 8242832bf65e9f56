"""The container's powder bed as a height field: carved by scoop strokes, settled by the angle of repose.

The flat-bed model in `world.py` cannot show what the scoop model of issue 16 needs to see: a crater
left by the last stroke, a bed tilted when the container was set down, the thin edge near the wall.
Here the bed is a height field (mm above the inside floor) on a `ContainerGrid` in the container
frame (`drivers/lab/heightgrid.py`); cells outside the inner radius are wall and hold no powder.

A stroke is the blade's leading edge travelling along a path (eqn (1) or whatever the arm executed):
everything above the edge within the blade's width is swept. The blade keeps what
`physics.holding_volume_mm3` says it can hold at that pitch and penetration, saturating with the
swept volume as in `physics.expected_scoop_volume_mm3` but with the swept volume measured on the
bed instead of the flat-bed ⅔·c·d·w; what it does not keep falls back into the trench, and then
the whole bed relaxes until no slope is steeper than the angle of repose. Volume is conserved
exactly: what the bed loses is what the spoon holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from powderbot.drivers.lab.heightgrid import CameraPose, ContainerGrid, PinholeIntrinsics, bilinear, fill_outside
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim import physics

PATH_STEP_MM = 0.25  # the stroke is resampled this finely before it is rasterised onto the grid
SETTLE_TOLERANCE_MM = 1e-3  # a slope may exceed the angle of repose by this much height per cell pair
SETTLE_MAX_ITERATIONS = 20000
# Neighbour offsets (dy, dx) of the 8-neighbourhood and their distance in cells.
_DIRECTIONS = [(dy, dx, math.hypot(dy, dx)) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


@dataclass(frozen=True)
class SweptRegion:
    """Where the blade's edge passed below the powder: the cut floor per cell and what lay above it."""

    cut_floor_mm: np.ndarray  # (n, n), +inf where the blade did not pass
    swept_volume_mm3: float
    penetration_mm: float  # deepest point of the edge below the local surface
    chord_mm: float  # horizontal length of the path under the surface
    pitch_deg: float


@dataclass(frozen=True)
class BedScoop:
    """The outcome of one stroke: what the spoon holds and what the bed did."""

    load: physics.SpoonLoad
    taken_mm3: float  # bulk volume removed from the bed (powder plus lumps)
    swept_volume_mm3: float
    stroke: physics.StrokeGeometry


def _shift(a: np.ndarray, dy: int, dx: int, fill: float) -> np.ndarray:
    """out[i, j] = a[i + dy, j + dx] (the neighbour in direction (dy, dx)), `fill` beyond the edge."""
    out = np.full_like(a, fill)
    n0, n1 = a.shape
    out[max(0, -dy) : n0 - max(0, dy), max(0, -dx) : n1 - max(0, dx)] = a[
        max(0, dy) : n0 - max(0, -dy), max(0, dx) : n1 - max(0, -dx)
    ]
    return out


class Bed:
    """The powder surface of one container; `height_mm[iy, ix]` is 0 outside the inner radius."""

    def __init__(self, grid: ContainerGrid, height_mm: np.ndarray) -> None:
        if height_mm.shape != (grid.n, grid.n):
            raise ValueError(f"height field {height_mm.shape} does not match the {grid.n}×{grid.n} grid")
        self.grid = grid
        self.mask = grid.inside_mask()
        self.height_mm = np.where(self.mask, np.clip(height_mm, 0.0, grid.depth_mm), 0.0).astype(float)

    # --- construction ---------------------------------------------------------------------------
    @classmethod
    def flat(cls, grid: ContainerGrid, fill_height_mm: float) -> Bed:
        return cls(grid, np.full((grid.n, grid.n), fill_height_mm))

    @classmethod
    def of_volume(cls, grid: ContainerGrid, volume_mm3: float) -> Bed:
        """A level bed holding `volume_mm3` (what world.py's container mass gives, over the density)."""
        bed = cls.flat(grid, 0.0)
        return cls.flat(grid, volume_mm3 / (bed.mask.sum() * grid.cell_mm**2))

    @classmethod
    def tilted(cls, grid: ContainerGrid, mean_height_mm: float, slope_deg: float, azimuth_deg: float) -> Bed:
        """A bed left sloping (the container was tipped and set down); below the AoR it stays so."""
        x, y = grid.centres_mm()
        a = math.radians(azimuth_deg)
        h = mean_height_mm + math.tan(math.radians(slope_deg)) * (x * math.cos(a) + y * math.sin(a))
        return cls(grid, h)

    def copy(self) -> Bed:
        return Bed(self.grid, self.height_mm.copy())

    # --- measures -------------------------------------------------------------------------------
    @property
    def cell_area_mm2(self) -> float:
        return self.grid.cell_mm**2

    def volume_mm3(self) -> float:
        return float(self.height_mm[self.mask].sum() * self.cell_area_mm2)

    def mass_mg(self, material: Material) -> float:
        return self.volume_mm3() * material.density_mg_per_mm3

    def mean_height_mm(self) -> float:
        return float(self.height_mm[self.mask].mean())

    def height_at_mm(self, x_mm: np.ndarray | float, y_mm: np.ndarray | float) -> np.ndarray:
        """Bilinear surface height at container-frame points (the wall cells take their inside neighbour)."""
        return bilinear(self._padded_height(), self.grid, x_mm, y_mm)

    def _padded_height(self) -> np.ndarray:
        """The height field with wall cells given the nearest inside value, for interpolation near the wall."""
        return fill_outside(self.height_mm, self.mask)

    def max_slope_excess_mm(self, angle_deg: float) -> float:
        """Largest height difference between neighbours beyond what the angle allows (0 when settled)."""
        tan_a = math.tan(math.radians(angle_deg))
        worst = 0.0
        for dy, dx, dist in _DIRECTIONS:
            hn = _shift(self.height_mm, dy, dx, 0.0)
            valid = self.mask & _shift(self.mask, dy, dx, False)
            excess = np.where(valid, self.height_mm - hn - tan_a * dist * self.grid.cell_mm, 0.0)
            worst = max(worst, float(excess.max()))
        return worst

    # --- scooping -------------------------------------------------------------------------------
    def swept(
        self, path_xyz_mm: np.ndarray, pitch_deg: float, blade_width_mm: float = physics.BLADE_WIDTH_MM
    ) -> SweptRegion:
        """The region the blade's edge sweeps along a path of (x, y, z) points in the container frame.

        A cell is swept where it lies within half the blade's width across the path of a path point
        and within half a step along it; its cut floor is the lowest edge height over such points.
        """
        pts = _resample(np.asarray(path_xyz_mm, dtype=float), PATH_STEP_MM)
        x, y = self.grid.centres_mm()
        cut = np.full(x.shape, np.inf)
        tangent = np.gradient(pts[:, :2], axis=0) if len(pts) > 1 else np.array([[1.0, 0.0]])
        norms = np.linalg.norm(tangent, axis=1, keepdims=True)
        tangent = np.where(norms > 1e-9, tangent / np.maximum(norms, 1e-12), np.array([1.0, 0.0]))
        half_along = PATH_STEP_MM / 2.0 + self.grid.cell_mm / 2.0
        for (px, py, pz), (tx, ty) in zip(pts, tangent, strict=True):
            dx, dy = x - px, y - py
            along = dx * tx + dy * ty
            across = -dx * ty + dy * tx
            hit = (np.abs(across) <= blade_width_mm / 2.0) & (np.abs(along) <= half_along)
            cut = np.where(hit, np.minimum(cut, max(pz, 0.0)), cut)
        cut = np.where(self.mask, cut, np.inf)
        above = np.clip(self.height_mm - cut, 0.0, None)
        above = np.where(np.isfinite(above), above, 0.0)
        surface = self.height_at_mm(pts[:, 0], pts[:, 1])
        under = pts[:, 2] < surface
        penetration = float(np.max(surface - pts[:, 2])) if under.any() else 0.0
        chord = 0.0
        if under.any():
            seg = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
            chord = float(seg[under[1:] & under[:-1]].sum())
        return SweptRegion(cut, float(above.sum() * self.cell_area_mm2), max(penetration, 0.0), chord, pitch_deg)

    def carve(self, region: SweptRegion, taken_mm3: float, aor_deg: float) -> float:
        """Remove `taken_mm3` (at most the swept volume) from the swept region, let the rest fall back
        into the trench in proportion to how deep the blade cut there, then settle.

        Returns the volume actually removed.
        """
        depth = np.where(self.mask & np.isfinite(region.cut_floor_mm), self.height_mm - region.cut_floor_mm, 0.0)
        depth = np.clip(depth, 0.0, None)
        swept = float(depth.sum() * self.cell_area_mm2)
        taken = min(max(taken_mm3, 0.0), swept)
        if swept > 0.0:
            # Carve to the cut floor, then the unheld share of each column falls back where it was.
            self.height_mm -= depth * (taken / swept)
        self.settle(aor_deg)
        return taken

    def scoop(
        self,
        path_xyz_mm: np.ndarray,
        pitch_deg: float,
        material: Material,
        rng: np.random.Generator,
        params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
    ) -> BedScoop:
        """One stroke: what the blade keeps (physics' holding law on the measured swept volume, random
        packing, cohesive lumps), removed from the bed, which then settles by the angle of repose."""
        region = self.swept(path_xyz_mm, pitch_deg)
        stroke = physics.StrokeGeometry(pitch_deg, region.penetration_mm, region.chord_mm)
        held = expected_held_volume_mm3(material, stroke, region.swept_volume_mm3, params)
        packing = float(np.clip(rng.normal(params.packing_mean, params.packing_sd), 0.6, 1.0))
        powder = held * packing
        n_lumps = int(rng.poisson(physics.expected_lump_count(material, stroke))) if held > 0.0 else 0
        mean = max(material.lump_mass_mg, 1e-9)
        mu = math.log(mean) - physics.LUMP_SIZE_SIGMA**2 / 2.0
        lumps = [float(m) for m in rng.lognormal(mu, physics.LUMP_SIZE_SIGMA, size=n_lumps)]
        # Lumps are bed powder too: never take more than was swept, nor more than the blade holds.
        room = min(region.swept_volume_mm3, physics.carry_bound_mm3(material, params)) - powder
        kept: list[float] = []
        for m in lumps:
            v = m / material.density_mg_per_mm3
            if v <= room:
                kept.append(m)
                room -= v
        want = powder + sum(kept) / material.density_mg_per_mm3
        taken = self.carve(region, want, material.angle_of_repose_deg)
        if taken < want - 1e-9:  # rounding at an empty bed: the spoon holds what came out
            kept, powder = [], taken
        return BedScoop(physics.SpoonLoad(powder, kept), taken, region.swept_volume_mm3, stroke)

    def deposit(self, volume_mm3: float, x_mm: float, y_mm: float, aor_deg: float, radius_mm: float = 3.0) -> None:
        """Powder falling back into the container (a spoon emptied over it) lands as a mound, then settles."""
        if volume_mm3 <= 0.0:
            return
        x, y = self.grid.centres_mm()
        w = np.where(self.mask, np.exp(-((x - x_mm) ** 2 + (y - y_mm) ** 2) / (2.0 * radius_mm**2)), 0.0)
        if w.sum() <= 0.0:
            w = self.mask.astype(float)
        self.height_mm += w / w.sum() * volume_mm3 / self.cell_area_mm2
        self.settle(aor_deg)

    def crater(self, x_mm: float, y_mm: float, radius_mm: float, depth_mm: float, aor_deg: float) -> None:
        """Dig a bowl and pile what came out round its rim (a poke or a spoon pressed in), then settle."""
        x, y = self.grid.centres_mm()
        r = np.hypot(x - x_mm, y - y_mm)
        dig = np.where(self.mask & (r < radius_mm), depth_mm * (1.0 - (r / radius_mm) ** 2), 0.0)
        dig = np.minimum(dig, self.height_mm)
        ring = np.where(self.mask & (r >= radius_mm) & (r < 1.6 * radius_mm), 1.0, 0.0)
        self.height_mm -= dig
        if ring.sum() > 0:
            self.height_mm += ring / ring.sum() * dig.sum()
        else:
            self.height_mm += np.where(self.mask, dig.sum() / self.mask.sum(), 0.0)
        self.settle(aor_deg)

    # --- settling -------------------------------------------------------------------------------
    def settle(self, aor_deg: float) -> int:
        """Relax every slope steeper than the angle of repose, conserving volume; returns the iterations.

        Each pass moves, from every over-steep cell pair, half the excess height downhill, scaled so no
        cell gives away more than half of its largest excess in one pass (a stable Jacobi relaxation);
        the wall is a no-flow boundary.
        """
        tan_a = math.tan(math.radians(aor_deg))
        cell = self.grid.cell_mm
        valid = [self.mask & _shift(self.mask, dy, dx, False) for dy, dx, _ in _DIRECTIONS]
        h = self.height_mm
        for iteration in range(SETTLE_MAX_ITERATIONS):
            excess = []
            for (dy, dx, dist), ok in zip(_DIRECTIONS, valid, strict=True):
                e = h - _shift(h, dy, dx, 0.0) - tan_a * dist * cell
                excess.append(np.where(ok & (e > 0.0), e, 0.0))
            stack = np.stack(excess)
            worst = float(stack.max())
            if worst <= SETTLE_TOLERANCE_MM:
                self.height_mm = h
                return iteration
            # Aim a little past the angle so the relaxation ends instead of creeping up to it.
            q = np.where(stack > 0.0, (stack + SETTLE_TOLERANCE_MM / 2.0) / 2.0, 0.0)
            total = q.sum(axis=0)
            largest = q.max(axis=0)
            scale = np.where(total > 0.0, largest / np.maximum(total, 1e-12), 0.0)
            q *= scale * 0.5
            h = h - q.sum(axis=0)
            for (dy, dx, _), qd in zip(_DIRECTIONS, q, strict=True):
                h = h + _shift(qd, -dy, -dx, 0.0)
        self.height_mm = h
        return SETTLE_MAX_ITERATIONS


def expected_held_volume_mm3(
    material: Material,
    stroke: physics.StrokeGeometry,
    swept_mm3: float,
    params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
) -> float:
    """Mean bulk volume the blade keeps from a measured swept volume (no packing noise, no lumps):
    physics' holding law, saturating with what was swept, shed with stroke length as measured."""
    if swept_mm3 <= 0.0 or stroke.penetration_mm <= 0.0:
        return 0.0
    hold = physics.holding_volume_mm3(material, stroke, params)
    retained = hold * (1.0 - math.exp(-swept_mm3 / max(hold, 1e-9)))
    shedding = math.exp(-material.stroke_shedding_per_mm * (stroke.chord_mm - physics.REFERENCE_CHORD_MM))
    return min(retained * shedding, swept_mm3)


def eqn1_path_mm(
    start_x_mm: float, start_y_mm: float, start_z_mm: float, depth_mm: float, length_mm: float, n: int = 100
) -> np.ndarray:
    """Eqn (1) in the container frame: x = A_x + tL, y = A_y, z = A_z − 4D·t(1 − t); shape (n, 3)."""
    t = np.linspace(0.0, 1.0, n)
    return np.stack(
        [start_x_mm + t * length_mm, np.full(n, start_y_mm), start_z_mm - 4.0 * depth_mm * t * (1.0 - t)], axis=1
    )


def _resample(pts: np.ndarray, step_mm: float) -> np.ndarray:
    if len(pts) < 2:
        return pts
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0.0:
        return pts[:1]
    u = np.linspace(0.0, s[-1], max(2, int(math.ceil(s[-1] / step_mm)) + 1))
    return np.stack([np.interp(u, s, pts[:, k]) for k in range(3)], axis=1)


# --- depth rendering -----------------------------------------------------------------------------
WALL_THICKNESS_MM = 2.0
TABLE_BELOW_FLOOR_MM = 3.0  # the station's surface, just under the container's inside floor
RAY_STEP_MM = 0.5


def render_depth_mm(
    bed: Bed,
    intrinsics: PinholeIntrinsics,
    pose: CameraPose,
    *,
    wall_thickness_mm: float = WALL_THICKNESS_MM,
    table_z_mm: float = -TABLE_BELOW_FLOOR_MM,
) -> np.ndarray:
    """An aligned depth image (mm along the optical axis, 0 = no return) of the container and its bed.

    The scene is a height field: the bed inside the inner radius, the rim (the wall's top at the
    container's depth) out to the wall's thickness, the table beyond. Rays are marched through it in
    `RAY_STEP_MM` steps of height and the crossing is interpolated, so the inner wall occludes the
    bed near it as a real camera sees it. Only rays that pass near the container are marched.
    """
    grid = bed.grid
    u, v = np.meshgrid(np.arange(intrinsics.width_px) + 0.0, np.arange(intrinsics.height_px) + 0.0)
    d_cam = np.stack(
        [(u - intrinsics.cx_px) / intrinsics.fx_px, (v - intrinsics.cy_px) / intrinsics.fy_px, np.ones_like(u)], axis=-1
    )
    d = d_cam @ np.asarray(pose.rotation, dtype=float).T  # container-frame direction per unit optical depth
    o = np.asarray(pose.translation_mm, dtype=float)
    depth = np.zeros(u.shape)
    down = d[..., 2] < -1e-9
    # The table plane, everywhere a ray reaches it.
    s_table = np.where(down, (table_z_mm - o[2]) / np.where(down, d[..., 2], -1.0), 0.0)
    depth[down & (s_table > 0)] = s_table[down & (s_table > 0)]
    top = grid.depth_mm
    outer = grid.inner_radius_mm + wall_thickness_mm
    s_top = np.where(down, (top - o[2]) / np.where(down, d[..., 2], -1.0), 0.0)
    s_top = np.maximum(s_top, 0.0)
    # Rays whose segment between the rim's height and the table passes within the outer radius.
    p0 = o[:2] + d[..., :2] * s_top[..., None]
    p1 = o[:2] + d[..., :2] * np.maximum(s_table, s_top)[..., None]
    seg = p1 - p0
    t = np.clip(-(p0 * seg).sum(-1) / np.maximum((seg * seg).sum(-1), 1e-12), 0.0, 1.0)
    closest = np.linalg.norm(p0 + seg * t[..., None], axis=-1)
    near = down & (closest <= outer + grid.cell_mm)
    if not near.any():
        return depth
    dn, sn0, sn1 = d[near], s_top[near], np.maximum(s_table[near], s_top[near])
    padded = bed._padded_height()

    def scene_height(px: np.ndarray, py: np.ndarray) -> np.ndarray:
        r = np.hypot(px, py)
        h = np.where(r < grid.inner_radius_mm, bilinear(padded, grid, px, py), table_z_mm)
        return np.where((r >= grid.inner_radius_mm) & (r <= outer), top, h)

    n_steps = int(math.ceil((top - table_z_mm) / RAY_STEP_MM)) + 1
    hit_s = np.zeros(len(dn))
    found = np.zeros(len(dn), dtype=bool)
    prev_s = sn0.copy()
    prev_gap = np.full(len(dn), np.inf)
    for k in range(n_steps + 1):
        s = sn0 + (sn1 - sn0) * min(1.0, k / n_steps)
        p = o + dn * s[:, None]
        gap = p[:, 2] - scene_height(p[:, 0], p[:, 1])
        new = ~found & (gap <= 0.0)
        if new.any():
            g0 = prev_gap[new]
            g0 = np.where(np.isfinite(g0), g0, 0.0)
            frac = np.where(g0 > 0, g0 / np.maximum(g0 - gap[new], 1e-12), 1.0)
            hit_s[new] = prev_s[new] + (s[new] - prev_s[new]) * frac
            found |= new
        prev_s, prev_gap = s, gap
        if found.all():
            break
    out = depth[near]
    out[found] = hit_s[found]
    depth[near] = out
    return depth
