"""The container's frame and its height grid, and a pinhole camera looking at it.

Shared by the simulated bed (`drivers/sim/bed.py`), the real depth-to-height-map conversion
(`drivers/realsense/heightmap.py`) and the scoop model (`models/scoopmodel/`), so that a height map
means the same cells wherever it came from.

Container frame: origin on the container's axis at the inside floor, z up, x along the scoop stroke
(eqn (1) advances in the robot's +x), y completing a right-handed frame (the robot's +y when the
container stands upright at the station). Heights are mm above the inside floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ContainerGrid:
    """A square grid of `cell_mm` cells covering the container; cells outside `inner_radius_mm` are wall."""

    inner_radius_mm: float = 23.0
    depth_mm: float = 40.0
    cell_mm: float = 1.0

    @property
    def n(self) -> int:
        """Cells per side (the grid spans the inner diameter)."""
        return int(np.ceil(2.0 * self.inner_radius_mm / self.cell_mm))

    @property
    def half_span_mm(self) -> float:
        return self.n * self.cell_mm / 2.0

    def centres_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of every cell centre, each shaped (n, n) and indexed [iy, ix]."""
        c = (np.arange(self.n) + 0.5) * self.cell_mm - self.half_span_mm
        return np.meshgrid(c, c, indexing="xy")

    def inside_mask(self, margin_mm: float = 0.0) -> np.ndarray:
        """True for cells whose whole square lies within the inner radius less `margin_mm`."""
        x, y = self.centres_mm()
        corner = self.cell_mm * np.sqrt(0.5)
        out: np.ndarray = np.hypot(x, y) + corner <= self.inner_radius_mm - margin_mm
        return out

    def index_of(self, x_mm: np.ndarray | float, y_mm: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (iy, ix) indices of container-frame points (cell centres at integers)."""
        ix = (np.asarray(x_mm) + self.half_span_mm) / self.cell_mm - 0.5
        iy = (np.asarray(y_mm) + self.half_span_mm) / self.cell_mm - 0.5
        return iy, ix


@dataclass(frozen=True)
class PinholeIntrinsics:
    """An undistorted pinhole camera (RealSense aligned depth has no distortion model)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float


@dataclass(frozen=True)
class CameraPose:
    """Camera in the container frame: p_container = R · p_camera + t (camera z along the optical axis)."""

    rotation: np.ndarray  # 3×3, columns are the camera axes in the container frame
    translation_mm: np.ndarray  # camera centre in the container frame, mm

    @staticmethod
    def looking_down(height_mm: float, x_mm: float = 0.0, y_mm: float = 0.0, tilt_deg: float = 0.0) -> CameraPose:
        """A camera `height_mm` above the floor looking down, tilted about the container's x axis.

        Camera x is the container's x; camera y points to the container's −y when level, so the
        image's rows run along −y (as a camera mounted over the station sees it).
        """
        t = np.radians(tilt_deg)
        level = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
        tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(t), -np.sin(t)], [0.0, np.sin(t), np.cos(t)]])
        return CameraPose(tilt @ level, np.array([x_mm, y_mm, height_mm], dtype=float))


_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def _shifted(a: np.ndarray, dy: int, dx: int, fill: float | bool) -> np.ndarray:
    """out[i, j] = a[i + dy, j + dx], `fill` beyond the edge."""
    out = np.full_like(a, fill)
    n0, n1 = a.shape
    out[max(0, -dy) : n0 - max(0, dy), max(0, -dx) : n1 - max(0, dx)] = a[
        max(0, dy) : n0 - max(0, -dy), max(0, dx) : n1 - max(0, -dx)
    ]
    return out


def fill_outside(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Copy each masked-out cell from its nearest inside neighbour (by repeated dilation)."""
    out = np.where(mask, values, np.nan).astype(float)
    known = mask.copy()
    for _ in range(values.shape[0]):
        if known.all():
            break
        acc = np.zeros_like(out)
        cnt = np.zeros_like(out)
        for dy, dx in _NEIGHBOURS:
            v = _shifted(np.where(known, out, 0.0), dy, dx, 0.0)
            k = _shifted(known, dy, dx, False)
            acc += np.where(k, v, 0.0)
            cnt += k
        grow = ~known & (cnt > 0)
        out[grow] = acc[grow] / cnt[grow]
        known = known | grow
    return np.where(known, out, 0.0)


def bilinear(field: np.ndarray, grid: ContainerGrid, x_mm: np.ndarray | float, y_mm: np.ndarray | float) -> np.ndarray:
    """Bilinear interpolation of a grid field at container-frame points (clamped at the grid's edge)."""
    iy, ix = grid.index_of(x_mm, y_mm)
    n = grid.n
    iy = np.clip(iy, 0.0, n - 1.0)
    ix = np.clip(ix, 0.0, n - 1.0)
    y0 = np.clip(np.floor(iy).astype(int), 0, n - 2)
    x0 = np.clip(np.floor(ix).astype(int), 0, n - 2)
    fy, fx = iy - y0, ix - x0
    out: np.ndarray = (
        field[y0, x0] * (1 - fy) * (1 - fx)
        + field[y0, x0 + 1] * (1 - fy) * fx
        + field[y0 + 1, x0] * fy * (1 - fx)
        + field[y0 + 1, x0 + 1] * fy * fx
    )
    return out
