"""The spatula's measured bowl: one set of dimensions for the physics, the renderer and the DEM mesh.

Source: the vertices of the authors' public spoon mesh (shared/reference/dem.md; not confirmed to
be the paper's spatula, and not copied: only its outline, opening and depths are used). The bowl
is a flat rim around an ellipsoidal cavity; a load is what sits in the cavity plus the heap standing
on the rim's outline.
"""

from __future__ import annotations

import math

OUTER_LENGTH_MM = 11.5  # rim outline along the blade
OUTER_WIDTH_MM = 6.0
CAVITY_LENGTH_MM = 8.5  # opening of the cavity
CAVITY_WIDTH_MM = 5.5
CAVITY_DEPTH_MM = 2.7
OUTER_DEPTH_MM = 3.0  # the bowl's outside, rim to underside


def cavity_volume_mm3() -> float:
    """The cavity as half an ellipsoid under its opening: ⅔·π·(ℓ/2)·(w/2)·d ≈ 66 mm³ (dem.md's figure)."""
    return 2.0 / 3.0 * math.pi * (CAVITY_LENGTH_MM / 2.0) * (CAVITY_WIDTH_MM / 2.0) * CAVITY_DEPTH_MM


def cavity_depth_mm(x_mm: float, y_mm: float) -> float:
    """Depth of the cavity floor below the rim at (x, y) from the bowl's centre; 0 on the rim."""
    r2 = (2.0 * x_mm / CAVITY_LENGTH_MM) ** 2 + (2.0 * y_mm / CAVITY_WIDTH_MM) ** 2
    return CAVITY_DEPTH_MM * math.sqrt(max(0.0, 1.0 - r2))
