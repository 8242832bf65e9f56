"""The thesis's geometric baseline (Section 2.5.1): what lies above the blade's leading edge is scooped.

All material within the blade's width above the leading edge along the stroke is taken and nothing
else moves: mass = swept volume × packing density, capped at the spatula's payload for that
powder; H′ = the map carved down to the edge. It ignores what the blade can actually hold at its
pitch and how the trench collapses, which is what the learned model has to add.
"""

from __future__ import annotations

import numpy as np

from powderbot.models.scoopmodel.features import MAP_CELL_MM, edge_heights_mm


def baseline_predict(
    maps_rel_mm: np.ndarray,
    actions: np.ndarray,
    packing_density_mg_per_mm3: float,
    payload_mg: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(mass_mg (B,), H′ (B, 14, 48)) for local maps relative to A and actions (B, 6)."""
    maps = np.asarray(maps_rel_mm, dtype=float).reshape(-1, *np.shape(maps_rel_mm)[-2:])
    edge, inside = edge_heights_mm(actions)
    above = np.where(inside, np.clip(maps - edge, 0.0, None), 0.0)
    volume_mm3 = above.sum(axis=(1, 2)) * MAP_CELL_MM**2
    mass = np.minimum(volume_mm3 * packing_density_mg_per_mm3, payload_mg)
    after = np.where(inside, np.minimum(maps, edge), maps)
    return mass, after.astype(np.float32)
