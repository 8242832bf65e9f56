"""Offline DEM (LIGGGHTS) ground truth for the simulated lab's powder physics (issue 14).

Inputs for the heap test, scoop and tilt/shake are generated from Python (`templates`, with the
spatula from `mesh` and the stroke from the controller's eqn (1) via `paths`), run one rank per job
(`runner`), swept resumably (`sweep`) and calibrated per powder on Table 1's angle of repose and
bulk density only (`calibrate`). Results are small JSONL/CSV under drivers/sim/dem_data/.
"""
