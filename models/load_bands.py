"""Which spoon load, and which dispensing profile, the shipped policy doses best from.

The scoop loop used to hand the policy whatever Algorithm 2 accepted (100–250 mg), while the policy
doses best from far less. This table is the policy's own measured error against load, per powder,
target and profile (`powderbot policy bands` writes it next to the ONNX model, stamped with the
model's SHA-256); the controller reads from it the load band its scoop aims at and the profile it
dispenses with. Numpy only: the controller imports this at runtime.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from powderbot.drivers.errors import ConfigError
from powderbot.models.flip_actions import PowderFeatures

SHIPPED_BANDS = "flip_load_bands.json"
GOOD_ERROR_MG = 1.0  # a load the policy doses within this (mean |error|) is in the band (E_threshold)
BAND_SLACK_MG = 0.25  # where even the best load is worse: within this of the best ...
BAND_SLACK_SHARE = 0.15  # ... or within this share of it, whichever is larger
PROFILES = ("slow", "fast")


@dataclass(frozen=True)
class LoadBand:
    """Aim the scoop between `lo_mg` and `hi_mg`; dispense at `profile`; expect about `expected_error_mg`."""

    lo_mg: float
    hi_mg: float
    profile: str
    expected_error_mg: float
    powder: str  # the table's powder whose curve was used (the nearest in features for a new powder)

    @property
    def middle_mg(self) -> float:
        return math.sqrt(self.lo_mg * self.hi_mg)


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@dataclass(frozen=True)
class PowderCurves:
    name: str
    angle_of_repose_deg: float
    bulk_density_g_per_cm3: float
    particle_size_um: float
    error_mg: dict[str, np.ndarray]  # profile -> [target, load] mean |error|


class LoadBands:
    """The table: loads × targets × profiles per powder, and the band rule over it."""

    def __init__(self, data: dict[str, Any], source: str) -> None:
        try:
            self.model_sha256 = str(data["model_sha256"])
            self.targets_mg = np.asarray(data["targets_mg"], dtype=float)
            self.loads_mg = np.asarray(data["loads_mg"], dtype=float)
            self.powders = [
                PowderCurves(
                    name,
                    float(p["angle_of_repose_deg"]),
                    float(p["bulk_density_g_per_cm3"]),
                    float(p["particle_size_um"]),
                    {k: np.asarray(p["error_mg"][k], dtype=float) for k in PROFILES},
                )
                for name, p in data["powders"].items()
            ]
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: not a load-band table ({type(exc).__name__}: {exc})") from None
        shape = (len(self.targets_mg), len(self.loads_mg))
        if not self.powders or any(c.error_mg[k].shape != shape for c in self.powders for k in PROFILES):
            raise ConfigError(f"{source}: every powder needs an error table of {shape} per profile")
        self.source = source

    @classmethod
    def load(cls, path: Path) -> LoadBands:
        if not path.is_file():
            raise ConfigError(f"{path}: load-band table not found (powderbot policy bands writes it)")
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: unreadable load-band table ({exc})") from None
        return cls(data, str(path))

    def check_model(self, model_path: Path) -> None:
        """Refuse a table measured on another policy: its bands would aim at the wrong load."""
        actual = sha256_of(model_path)
        if actual != self.model_sha256:
            raise ConfigError(
                f"{self.source} was measured on the policy with SHA-256 {self.model_sha256[:12]}…, "
                f"but {model_path} is {actual[:12]}…: rerun powderbot policy bands"
            )

    def nearest_powder(self, powder: PowderFeatures) -> PowderCurves:
        """The table's powder closest in the policy's own features (AoR /10°, density, log size)."""

        def distance(c: PowderCurves) -> float:
            return (
                ((c.angle_of_repose_deg - powder.angle_of_repose_deg) / 10.0) ** 2
                + (c.bulk_density_g_per_cm3 - powder.bulk_density_g_per_cm3) ** 2
                + (math.log10(c.particle_size_um) - math.log10(max(powder.particle_size_um, 1e-3))) ** 2
            )

        return min(self.powders, key=distance)

    def curve(self, curves: PowderCurves, profile: str, target_mg: float) -> np.ndarray:
        """Mean |error| against load at `target_mg` (linear between the table's targets, clamped)."""
        table = curves.error_mg[profile]
        return np.array([np.interp(target_mg, self.targets_mg, table[:, j]) for j in range(len(self.loads_mg))])

    def band(self, powder: PowderFeatures, target_mg: float, profiles: tuple[str, ...] = PROFILES) -> LoadBand:
        """The widest run of loads the policy doses well from, and the profile that gives it.

        "Well" is within `GOOD_ERROR_MG`, or within the slack of the best load of any profile where even
        that is worse: one limit for every profile, so a profile that doses worse everywhere cannot win
        by being uniformly mediocre over more loads. A wide band is what lets a scoop land in it at the
        first attempt; between equally wide bands the lower best error wins."""
        curves = self.nearest_powder(powder)
        best: tuple[float, float, LoadBand] | None = None
        logs = np.log(self.loads_mg)
        errors = {profile: self.curve(curves, profile, target_mg) for profile in profiles}
        least = min(float(err.min()) for err in errors.values())
        limit = max(GOOD_ERROR_MG, least + max(BAND_SLACK_MG, BAND_SLACK_SHARE * least))
        for profile, err in errors.items():
            good = err <= limit
            if not good.any():
                continue
            lo = hi = int(np.argmin(err))
            start = None
            for j in range(len(err) + 1):  # the widest contiguous run of good loads
                if j < len(err) and good[j]:
                    start = j if start is None else start
                    continue
                if start is not None and logs[j - 1] - logs[start] > logs[hi] - logs[lo]:
                    lo, hi = start, j - 1
                start = None
            run = err[lo : hi + 1]
            band = LoadBand(float(self.loads_mg[lo]), float(self.loads_mg[hi]), profile, float(run.min()), curves.name)
            key = (float(logs[hi] - logs[lo]), -float(run.min()))
            if best is None or key > best[:2]:
                best = (*key, band)
        assert best is not None
        band = best[2]
        if band.lo_mg == band.hi_mg:  # one grid load: aim ±15 % around it
            band = LoadBand(band.lo_mg * 0.85, band.hi_mg * 1.15, band.profile, band.expected_error_mg, band.powder)
        return band


def shipped_bands_path() -> Path:
    return Path(__file__).resolve().with_name(SHIPPED_BANDS)  # the source folder, not an editable link tree
