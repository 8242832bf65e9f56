"""The paper's reported numbers, kept as data so every simulated table can sit next to them.

Source: shared/seeds/000_a7220ab414f9e472.txt — "Vision-guided adaptive scooping for powder weighing
in autonomous chemistry laboratories", Section 3.3 (lighting, t_empty) and Section 3.4 (Tables 2–3:
mean absolute error ± sd in mg over 10 real-robot runs).
"""

from __future__ import annotations

POWDERS = ("SiO2", "sugar", "NaCl", "semolina", "NaHCO3", "pectin", "flour")
MODES = ("fixed-high", "fixed-low", "adaptive-high", "adaptive-dual")
MODE_LABELS = {
    "fixed-high": "Baseline (high velocity)",
    "fixed-low": "Baseline (low velocity)",
    "adaptive-high": "Adaptive scooping (high velocity)",
    "adaptive-dual": "Adaptive scooping (dual velocity)",
}

# Table 2 (15 mg target) and Table 3 (20 mg target): (mean, sd) per mode, in POWDERS order.
TABLES: dict[float, dict[str, tuple[tuple[float, float], ...]]] = {
    15.0: {
        "fixed-high": (
            (0.73, 0.76),
            (1.3, 1.36),
            (3.85, 2.90),
            (6.0, 5.28),
            (7.4, 5.48),
            (6.56, 7.83),
            (18.06, 15.05),
        ),
        "fixed-low": (
            (0.97, 0.96),
            (3.19, 2.05),
            (7.30, 5.54),
            (6.64, 4.57),
            (23.86, 15.31),
            (5.63, 6.42),
            (11.68, 5.44),
        ),
        "adaptive-high": (
            (9.71, 2.22),
            (1.84, 1.23),
            (11.80, 3.71),
            (1.52, 1.52),
            (2.21, 2.5),
            (1.36, 0.85),
            (3.85, 2.06),
        ),
        "adaptive-dual": (
            (1.17, 1.08),
            (0.94, 0.82),
            (2.65, 2.51),
            (2.50, 2.82),
            (1.98, 2.20),
            (0.97, 0.96),
            (3.3, 3.1),
        ),
    },
    20.0: {
        "fixed-high": (
            (2.4, 2.0),
            (1.23, 0.65),
            (5.28, 2.93),
            (2.71, 4.14),
            (6.29, 8.34),
            (4.94, 2.71),
            (27.48, 19.40),
        ),
        "fixed-low": (
            (1.5, 1.57),
            (1.25, 0.96),
            (8.54, 5.30),
            (5.00, 5.35),
            (23.83, 13.35),
            (7.59, 6.08),
            (14.43, 5.59),
        ),
        "adaptive-high": (
            (4.31, 1.46),
            (0.63, 0.35),
            (8.80, 3.94),
            (2.48, 2.17),
            (3.97, 4.14),
            (3.03, 3.15),
            (3.55, 3.00),
        ),
        "adaptive-dual": (
            (1.88, 0.97),
            (1.4, 0.85),
            (2.55, 1.57),
            (2.21, 1.60),
            (1.64, 1.11),
            (2.33, 1.58),
            (3.2, 2.42),
        ),
    },
}
# Section 3.4: average error over all trials of both tables.
OVERALL_MEAN_MG = {"adaptive-dual": 1.93, "adaptive-high": 4.61, "fixed-high": 6.11, "fixed-low": 8.19}
ADAPTIVE_DUAL_SD_MG = 2.04  # abstract: 1.93 ± 2.04 mg

T_EMPTY = 16.0  # % fill, Section 3.3
T_CLUMPS = 28.0  # % fill, Section 3.4
LIGHTING_LUX = (40.0, 130.0, 700.0)
LIGHTING_ACCURACY = {"positive": 0.8921, "negative": 0.96}  # over all three illuminances, Section 3.3
L_EFFECT_MG = 10.0  # Section 3.2: L moves the scooped mass by under 10 mg …
NAHCO3_L_DROP_MG = 13.8  # … except NaHCO3, which lost 13.8 mg from L = 21 to 29 mm


def paper_cell(target_mg: float, mode: str, powder: str) -> tuple[float, float] | None:
    """(mean, sd) the paper reports for a cell, or None for a powder outside its seven."""
    if target_mg not in TABLES or powder not in POWDERS:
        return None
    return TABLES[target_mg][mode][POWDERS.index(powder)]
