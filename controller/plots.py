"""Matplotlib without a display: every experiment renders straight to PNG files."""

from __future__ import annotations

from collections.abc import Iterable
from types import ModuleType

DPI = 110


def pyplot() -> ModuleType:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def clipped_sd(means: Iterable[float], sds: Iterable[float], floor: float = 0.0) -> list[list[float]]:
    """Asymmetric ±sd bars whose lower arm stops at `floor` (a mass or |error| is never negative):
    the `yerr=[lower, upper]` matplotlib takes."""
    pairs = [(float(mean), float(sd)) for mean, sd in zip(means, sds, strict=True)]
    return [[min(sd, max(mean - floor, 0.0)) for mean, sd in pairs], [sd for _, sd in pairs]]
