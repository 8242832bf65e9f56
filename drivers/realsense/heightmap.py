"""An aligned D405 depth frame → the powder bed's height map in the container frame.

The scoop model (issue 16) reads the bed as heights on a `ContainerGrid`; the camera gives depth in
mm along its optical axis (`rs.align` to colour, `depth_scale` applied). Pixels are deprojected with
the intrinsics, moved into the container frame with the camera's registered pose, and averaged per
cell. Points on or near the wall (the rim's top, the inner wall itself) would read as a tall
ridge of powder, so cells within `wall_margin_mm` of the inner radius are masked, as is everything
outside it. Pure numpy: `.db3` playback and synthetic depth go through the same function.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from powderbot.drivers.lab.heightgrid import CameraPose, ContainerGrid, PinholeIntrinsics

WALL_MARGIN_MM = 1.5  # the D405's depth blurs across the wall's edge by about a millimetre at 10–15 cm
FILL_PASSES = 3  # cells with no return (shadowed by the wall) borrow from neighbours this many cells away


@dataclass(frozen=True)
class HeightMap:
    """Heights (mm above the inside floor) per grid cell; NaN where masked or unseen."""

    grid: ContainerGrid
    height_mm: np.ndarray  # (n, n), indexed [iy, ix]
    valid: np.ndarray  # (n, n) bool: inside the masked radius and observed (or filled)
    points_per_cell: np.ndarray  # (n, n) int, how many depth pixels landed in each cell


def deproject_mm(depth_mm: np.ndarray, intrinsics: PinholeIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (k, 3) in mm of every pixel with a return, and their flat pixel indices."""
    if depth_mm.shape != (intrinsics.height_px, intrinsics.width_px):
        raise ValueError(
            f"depth frame {depth_mm.shape} does not match the intrinsics {intrinsics.height_px}×{intrinsics.width_px}"
        )
    flat = np.flatnonzero(np.isfinite(depth_mm) & (depth_mm > 0))
    v, u = np.divmod(flat, intrinsics.width_px)
    z = depth_mm.reshape(-1)[flat].astype(float)
    x = (u - intrinsics.cx_px) / intrinsics.fx_px * z
    y = (v - intrinsics.cy_px) / intrinsics.fy_px * z
    return np.stack([x, y, z], axis=1), flat


def height_map_from_depth(
    depth_mm: np.ndarray,
    intrinsics: PinholeIntrinsics,
    pose: CameraPose,
    grid: ContainerGrid,
    *,
    wall_margin_mm: float = WALL_MARGIN_MM,
) -> HeightMap:
    """Average the deprojected depth per cell in the container frame, masking the rim and walls."""
    points, _ = deproject_mm(depth_mm, intrinsics)
    p = points @ np.asarray(pose.rotation, dtype=float).T + np.asarray(pose.translation_mm, dtype=float)
    r = np.hypot(p[:, 0], p[:, 1])
    keep = (r <= grid.inner_radius_mm - wall_margin_mm) & (p[:, 2] >= -1.0) & (p[:, 2] <= grid.depth_mm)
    p = p[keep]
    iy, ix = grid.index_of(p[:, 0], p[:, 1])
    iy = np.rint(iy).astype(int)
    ix = np.rint(ix).astype(int)
    n = grid.n
    ok = (iy >= 0) & (iy < n) & (ix >= 0) & (ix < n)
    cell = iy[ok] * n + ix[ok]
    count = np.bincount(cell, minlength=n * n).reshape(n, n)
    total = np.bincount(cell, weights=p[ok, 2], minlength=n * n).reshape(n, n)
    inside = grid.inside_mask(margin_mm=wall_margin_mm)
    height = np.where(inside & (count > 0), total / np.maximum(count, 1), np.nan)
    height = _fill_gaps(height, inside)
    valid = inside & np.isfinite(height)
    return HeightMap(grid, np.where(valid, height, np.nan), valid, count)


def _fill_gaps(height: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Give unseen inside cells the mean of their seen neighbours, a few cells deep at most."""
    h = height.copy()
    n = h.shape[0]
    for _ in range(FILL_PASSES):
        missing = inside & ~np.isfinite(h)
        if not missing.any():
            break
        padded = np.pad(h, 1, constant_values=np.nan)
        stack = np.stack([padded[1 + dy : 1 + dy + n, 1 + dx : 1 + dx + n] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
        seen = np.isfinite(stack)
        cnt = seen.sum(axis=0)
        mean = np.where(cnt > 0, np.where(seen, stack, 0.0).sum(axis=0) / np.maximum(cnt, 1), np.nan)
        h = np.where(missing & (cnt > 0), mean, h)
    return h
