"""Parametric spatula and heap-test tube as ASCII STL, from measured dimensions (shared/reference/dem.md).

The spatula is built in the tool frame: origin at the tool centre point (TCP) = the lowest point of
the bowl (where it meets the powder first, so eqn (1)'s depth is the bowl's depth below point A and
D = 17 mm still clears the floor), +x towards the tip, +z out of the bowl's opening; the rim is at
z = outer_depth_mm. It is one closed shell (a thin elliptical bowl
with a flat rim, wall 0.3 mm) plus a closed flat handle behind it, so each body is watertight. Poses
follow `ToolPose`: positive pitch tilts the tip down (a right-handed rotation about +y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from powderbot.drivers.sim import spatula

Triangle = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class SpatulaDims:
    """Bowl and handle in mm; defaults measured from the authors' spoon mesh (dem.md), not copied."""

    outer_length_mm: float = spatula.OUTER_LENGTH_MM  # rim outline along the blade
    outer_width_mm: float = spatula.OUTER_WIDTH_MM
    inner_length_mm: float = spatula.CAVITY_LENGTH_MM  # opening of the cavity
    inner_width_mm: float = spatula.CAVITY_WIDTH_MM
    cavity_depth_mm: float = spatula.CAVITY_DEPTH_MM
    outer_depth_mm: float = spatula.OUTER_DEPTH_MM
    handle_length_mm: float = 40.0
    handle_width_mm: float = 4.0
    handle_thickness_mm: float = 1.5
    rings: int = 6
    sectors: int = 24

    def cavity_volume_mm3(self) -> float:
        """Half-ellipsoid cavity, what the bowl holds level-full."""
        a, b = self.inner_length_mm / 2, self.inner_width_mm / 2
        return 2.0 / 3.0 * math.pi * a * b * self.cavity_depth_mm


def _bowl_surface(a: float, b: float, depth: float, rings: int, sectors: int, flip: bool) -> list[Triangle]:
    """Half-ellipsoid z = -depth·sqrt(1 - ρ²) on a polar grid; `flip` reverses the winding."""
    tris: list[Triangle] = []
    bottom = np.array([0.0, 0.0, -depth])

    def point(i: int, j: int) -> np.ndarray:
        rho = math.sin(0.5 * math.pi * i / rings)  # rings denser towards the rim, where the slope is
        phi = 2.0 * math.pi * j / sectors
        return np.array([a * rho * math.cos(phi), b * rho * math.sin(phi), -depth * math.sqrt(max(0.0, 1 - rho**2))])

    for j in range(sectors):
        tris.append((bottom, point(1, j + 1), point(1, j)))
        for i in range(1, rings):
            p00, p01, p10, p11 = point(i, j), point(i, j + 1), point(i + 1, j), point(i + 1, j + 1)
            tris.append((p00, p11, p10))
            tris.append((p00, p01, p11))
    if flip:
        tris = [(t[0], t[2], t[1]) for t in tris]
    return tris


def _rim(dims: SpatulaDims) -> list[Triangle]:
    """Flat annulus between the cavity opening and the outer outline, at z = 0."""
    ai, bi = dims.inner_length_mm / 2, dims.inner_width_mm / 2
    ao, bo = dims.outer_length_mm / 2, dims.outer_width_mm / 2
    tris: list[Triangle] = []
    for j in range(dims.sectors):
        p0, p1 = (2 * math.pi * j / dims.sectors, 2 * math.pi * (j + 1) / dims.sectors)
        i0 = np.array([ai * math.cos(p0), bi * math.sin(p0), 0.0])
        i1 = np.array([ai * math.cos(p1), bi * math.sin(p1), 0.0])
        o0 = np.array([ao * math.cos(p0), bo * math.sin(p0), 0.0])
        o1 = np.array([ao * math.cos(p1), bo * math.sin(p1), 0.0])
        tris.append((i0, o0, o1))
        tris.append((i0, o1, i1))
    return tris


def _box(lo: np.ndarray, hi: np.ndarray) -> list[Triangle]:
    """Closed axis-aligned box, outward normals."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = [np.array(p, dtype=float) for p in [
        (x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
        (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1),
    ]]
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (3, 0, 4, 7)]
    tris: list[Triangle] = []
    for a, b, c, d in quads:
        tris.append((v[a], v[b], v[c]))
        tris.append((v[a], v[c], v[d]))
    return tris


def spatula_triangles(dims: SpatulaDims = SpatulaDims()) -> list[Triangle]:
    """The spatula in the tool frame (mm): bowl shell (rim + cavity + outer hull) and handle."""
    inner = _bowl_surface(dims.inner_length_mm / 2, dims.inner_width_mm / 2, dims.cavity_depth_mm,
                          dims.rings, dims.sectors, flip=False)
    outer = _bowl_surface(dims.outer_length_mm / 2, dims.outer_width_mm / 2, dims.outer_depth_mm,
                          dims.rings, dims.sectors, flip=True)
    x_back = -dims.outer_length_mm / 2
    handle = _box(
        np.array([x_back - dims.handle_length_mm, -dims.handle_width_mm / 2, 0.0]),
        np.array([x_back + 0.5, dims.handle_width_mm / 2, dims.handle_thickness_mm]),
    )
    lift = np.array([0.0, 0.0, dims.outer_depth_mm])
    return [(a + lift, b + lift, c + lift) for a, b, c in _rim(dims) + inner + outer + handle]


def pose_matrix(pitch_deg: float) -> np.ndarray:
    """Rotation of the tool frame for a tip-down pitch: R_y(pitch), so +x goes towards -z."""
    t = math.radians(pitch_deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def transform(tris: list[Triangle], pitch_deg: float, origin_m: tuple[float, float, float]) -> list[Triangle]:
    """Tool-frame mm -> world m at a TCP position and pitch."""
    r = pose_matrix(pitch_deg)
    o = np.array(origin_m)
    return [(r @ (a / 1000.0) + o, r @ (b / 1000.0) + o, r @ (c / 1000.0) + o) for a, b, c in tris]


def tube_triangles(radius_m: float, z0_m: float, z1_m: float, sectors: int = 36) -> list[Triangle]:
    """Open cylinder (zero thickness) for the heap test's lifted tube, in m."""
    tris: list[Triangle] = []
    for j in range(sectors):
        p0, p1 = 2 * math.pi * j / sectors, 2 * math.pi * (j + 1) / sectors
        a0 = np.array([radius_m * math.cos(p0), radius_m * math.sin(p0), z0_m])
        a1 = np.array([radius_m * math.cos(p1), radius_m * math.sin(p1), z0_m])
        b0, b1 = a0.copy(), a1.copy()
        b0[2] = b1[2] = z1_m
        tris.append((a0, a1, b1))
        tris.append((a0, b1, b0))
    return tris


def to_ascii_stl(tris: list[Triangle], name: str = "spatula") -> str:
    """ASCII STL text; normals from the winding."""
    lines = [f"solid {name}"]
    for a, b, c in tris:
        n = np.cross(b - a, c - a)
        norm = float(np.linalg.norm(n))
        n = n / norm if norm > 0 else n
        lines.append(f"  facet normal {n[0]:.6e} {n[1]:.6e} {n[2]:.6e}")
        lines.append("    outer loop")
        for p in (a, b, c):
            lines.append(f"      vertex {p[0]:.9e} {p[1]:.9e} {p[2]:.9e}")
        lines.append("    endloop")
        lines.append("  endfacet")
    lines.append(f"endsolid {name}")
    return "\n".join(lines) + "\n"


def parse_ascii_stl(text: str) -> list[Triangle]:
    """Read back what `to_ascii_stl` writes (tests and checks)."""
    verts = [np.array([float(v) for v in line.split()[1:4]]) for line in text.splitlines()
             if line.strip().startswith("vertex")]
    return [(verts[i], verts[i + 1], verts[i + 2]) for i in range(0, len(verts), 3)]


def open_edges(tris: list[Triangle], decimals: int = 9) -> int:
    """Edges not shared by exactly two triangles (0 for a watertight mesh)."""
    count: dict[tuple[tuple[float, ...], ...], int] = {}
    for t in tris:
        keys = [tuple(float(v) for v in np.round(p, decimals)) for p in t]
        for i in range(3):
            e = tuple(sorted((keys[i], keys[(i + 1) % 3])))
            count[e] = count.get(e, 0) + 1
    return sum(1 for c in count.values() if c != 2)


def disk_triangles(radius_m: float, z_m: float, sectors: int = 36) -> list[Triangle]:
    """Flat disk (triangle fan) for the pour test's fixed base, in m."""
    c = np.array([0.0, 0.0, z_m])
    tris: list[Triangle] = []
    for j in range(sectors):
        p0, p1 = 2 * math.pi * j / sectors, 2 * math.pi * (j + 1) / sectors
        tris.append((c, np.array([radius_m * math.cos(p0), radius_m * math.sin(p0), z_m]),
                     np.array([radius_m * math.cos(p1), radius_m * math.sin(p1), z_m])))
    return tris
