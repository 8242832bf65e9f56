"""Offline DEM (LIGGGHTS) ground truth for the simulated lab's powder physics (issue 14).

Inputs for the heap test, scoop and tilt/shake are generated from Python (`templates`, with the
spatula from `mesh` and the stroke from the controller's eqn (1) via `paths`), run one rank per job
(`runner`), swept resumably (`sweep`) and calibrated per powder on Table 1's angle of repose and
the library's typical public bulk density only (`calibrate`). Results are small JSONL/CSV under drivers/sim/dem_data/.
"""

PITCHES_DEG = (20.0, 30.0, 40.0, 50.0, 60.0)  # Section 3.2 grid (10° step)
DEPTHS_MM = (13.0, 14.0, 15.0, 16.0, 17.0)
LENGTHS_MM = (21.0, 23.0, 25.0, 27.0, 29.0)
CENTRE = (40.0, 15.0, 25.0)
