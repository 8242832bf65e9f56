"""The paper's experiments (Sections 3.2–3.4) as reproducible runs: grid search, fill calibration,
lighting robustness and end-to-end weighing, each writing CSV, figures and a Markdown summary.

Only the CLI (`controller.cli.experiments`) and tests import this package. Measurements go through
`trials.ScoopTrialSource`, so the calibration runs on the simulated lab now and on the robot later.
"""

import os


def default_workers() -> int:
    """Worker processes for the experiments: one per core (the CLI's default, so kept import-light)."""
    return max(1, os.cpu_count() or 1)
