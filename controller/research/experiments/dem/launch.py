"""Run the DEM commands as a script: `python controller/research/experiments/dem/launch.py sweep ...`.

Why: an editable install built as a link tree only knows the modules that existed when it was
installed; this adds the source folder to the package paths so that every module here is found
(and the sweep, once started, does not depend on the rest of the tree staying put).
"""

import sys
from pathlib import Path

import powderbot.controller.research.experiments as _experiments

_DEM = Path(__file__).resolve().parent
if str(_DEM.parent) not in _experiments.__path__:
    _experiments.__path__.append(str(_DEM.parent))
import powderbot.controller.research.experiments.dem as _dem  # noqa: E402

if str(_DEM) not in _dem.__path__:
    _dem.__path__.append(str(_DEM))

from powderbot.controller.research.experiments.dem.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
