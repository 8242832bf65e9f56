"""The learned scoop model at runtime (onnxruntime only): local map + action → mass (mg) and H′ (mm).

The ONNX graph takes `height_map` (B, 1, 14, 48, mm relative to A) and `action` (B, 9, from
`features.action_features`) and returns `mass_mg` (B, 1) and `height_after` (B, 1, 14, 48); the
scaling lives inside the graph, so callers speak physical units only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from powderbot.drivers.errors import PowderbotError
from powderbot.models.scoopmodel.features import ACTION_DIM, MAP_COLS, MAP_ROWS

INPUTS = ("height_map", "action")
OUTPUTS = ("mass_mg", "height_after")


class ScoopModelError(PowderbotError):
    """The scoop model file cannot be used (missing, or not the shapes this code feeds it)."""


class ScoopModel:
    """A loaded scoop-model ONNX file; `predict` is batched, for CEM's hundreds of candidates."""

    def __init__(self, path: Path) -> None:
        if not path.exists():
            raise ScoopModelError(f"scoop model {path} not found (train one: powderbot scoopmodel train)")
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        names = tuple(i.name for i in self.session.get_inputs())
        outs = tuple(o.name for o in self.session.get_outputs())
        if names != INPUTS or outs != OUTPUTS:
            raise ScoopModelError(f"{path}: expected inputs {INPUTS} and outputs {OUTPUTS}, got {names} and {outs}")
        self.path = path

    def predict(self, maps_rel_mm: np.ndarray, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mass_mg (B,), H′ (B, 14, 48)) for local maps (B, 14, 48) and action features (B, 9)."""
        maps = np.asarray(maps_rel_mm, dtype=np.float32).reshape(-1, 1, MAP_ROWS, MAP_COLS)
        feats = np.asarray(features, dtype=np.float32).reshape(-1, ACTION_DIM)
        mass, after = self.session.run(list(OUTPUTS), {"height_map": maps, "action": feats})
        return np.asarray(mass).reshape(-1), np.asarray(after).reshape(-1, MAP_ROWS, MAP_COLS)
