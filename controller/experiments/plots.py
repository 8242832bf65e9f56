"""Matplotlib without a display: every experiment renders straight to PNG files."""

from __future__ import annotations

from types import ModuleType

DPI = 110


def pyplot() -> ModuleType:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
