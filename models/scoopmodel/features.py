"""What the scoop model sees: a local height map centred on the start point, and the action's features.

As in the thesis (Chapter 2), the map is cut from the container's height map around point A so the
model need not learn where in the container it is: 14 rows across the stroke × 48 columns along it,
from `MAP_BEHIND_MM` behind A to 40 mm ahead (the thesis's 4 cm behind / 20 cm ahead, scaled to a
12 × 6 mm blade and a 46 mm container). Heights are relative to A's height, so the same stroke over
the same surface looks the same at any fill level; the wall reads as the rim's height, a barrier.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from powderbot.drivers.lab.heightgrid import ContainerGrid, bilinear, fill_outside
from powderbot.drivers.lab.materials import Material

MAP_ROWS, MAP_COLS = 14, 48
MAP_CELL_MM = 1.0
MAP_BEHIND_MM = 8.0
ACTION_DIM = 9
# Scales that bring each action feature to order one (container-frame mm, degrees, g/cm³).
_XY_SCALE_MM, _Z_SCALE_MM, _D_SCALE_MM, _L_SCALE_MM, _AOR_SCALE_DEG = 23.0, 20.0, 15.0, 25.0, 45.0


@dataclass(frozen=True)
class ScoopAction:
    """Eqn (1) in the container frame: start point A (mm; z above the inside floor), pitch θ, depth D, length L."""

    x_mm: float
    y_mm: float
    z_mm: float
    pitch_deg: float
    depth_mm: float
    length_mm: float

    def as_array(self) -> np.ndarray:
        return np.array([self.x_mm, self.y_mm, self.z_mm, self.pitch_deg, self.depth_mm, self.length_mm])

    @staticmethod
    def from_array(a: np.ndarray) -> ScoopAction:
        return ScoopAction(*(float(v) for v in a[:6]))


def map_offsets_mm() -> tuple[np.ndarray, np.ndarray]:
    """(along, across) offsets from A of every local-map cell centre, each (14, 48)."""
    along = (np.arange(MAP_COLS) + 0.5) * MAP_CELL_MM - MAP_BEHIND_MM
    across = (np.arange(MAP_ROWS) + 0.5 - MAP_ROWS / 2.0) * MAP_CELL_MM
    return np.meshgrid(along, across, indexing="xy")


def local_height_maps(height_mm: np.ndarray, valid: np.ndarray, grid: ContainerGrid, actions: np.ndarray) -> np.ndarray:
    """Local maps (B, 14, 48) for actions (B, ≥3) = (x, y, z, …): heights relative to A, the wall at the rim.

    `height_mm` is the container's height map (NaN allowed where `valid` is False).
    """
    filled = fill_outside(np.where(valid, height_mm, 0.0), valid)
    along, across = map_offsets_mm()
    a = np.atleast_2d(actions)
    px = a[:, 0, None, None] + along[None]
    py = a[:, 1, None, None] + across[None]
    h = bilinear(filled, grid, px, py)
    wall = np.hypot(px, py) > grid.inner_radius_mm
    h = np.where(wall, grid.depth_mm, h)
    out: np.ndarray = (h - a[:, 2, None, None]).astype(np.float32)
    return out


def action_features(actions: np.ndarray, material: Material) -> np.ndarray:
    """(B, 9): x, y, z of A, sin θ, cos θ, D, L (scaled), and the powder's AoR and bulk density."""
    a = np.atleast_2d(actions)
    theta = np.radians(a[:, 3])
    b = len(a)
    return np.stack(
        [
            a[:, 0] / _XY_SCALE_MM,
            a[:, 1] / _XY_SCALE_MM,
            a[:, 2] / _Z_SCALE_MM,
            np.sin(theta),
            np.cos(theta),
            a[:, 4] / _D_SCALE_MM,
            a[:, 5] / _L_SCALE_MM,
            np.full(b, material.angle_of_repose_deg / _AOR_SCALE_DEG),
            np.full(b, material.bulk_density_g_per_cm3),
        ],
        axis=1,
    ).astype(np.float32)


def edge_heights_mm(actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eqn (1)'s leading-edge height relative to A over each local-map column, and where it passes.

    Returns (edge (B, 14, 48), under (B, 14, 48) bool: the cell lies in the blade's width and the
    stroke's length). z(t) = −4D·t(1 − t) with t = along / L.
    """
    a = np.atleast_2d(actions)
    along, across = map_offsets_mm()
    depth, length = a[:, 4, None, None], np.maximum(a[:, 5, None, None], 1e-6)
    t = along[None] / length
    inside = (t >= 0.0) & (t <= 1.0) & (np.abs(across[None]) <= BLADE_WIDTH_MM / 2.0)
    edge = -4.0 * depth * t * (1.0 - t)
    return np.where(inside, edge, np.inf), inside


BLADE_WIDTH_MM = 6.0  # the measured spatula's rim outline (as drivers/sim/spatula.py)
# The controller's wall check (motions.BLADE_WALL_HALF_LENGTH_M) takes a 6 mm half-length: a margin
# over the measured 11.5 mm outline. The planner must refuse what that check refuses.
BLADE_LENGTH_MM = 12.0


def start_height_mm(height_mm: np.ndarray, valid: np.ndarray, grid: ContainerGrid, xy_mm: np.ndarray) -> np.ndarray:
    """The surface height under each start point (B,), to place A a clearance above it."""
    filled = fill_outside(np.where(valid, height_mm, 0.0), valid)
    xy = np.atleast_2d(xy_mm)
    return np.asarray(bilinear(filled, grid, xy[:, 0], xy[:, 1]), dtype=float)
