"""Run every benchmark and print its figures: python bench/run_all.py"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

HERE = Path(__file__).parent
ORDER = [
    "bench_sim.py",
    "bench_fill.py",
    "bench_policy.py",
    "bench_weighing.py",
    "bench_throughput.py",
    "bench_replay.py",
    "bench_daemon.py",
]


def main() -> int:
    sys.path.insert(0, str(HERE))
    for name in ORDER:
        path = HERE / name
        if not path.exists():
            print(f"== {name}: not present")
            continue
        print(f"== {name}")
        runpy.run_path(str(path), run_name="__main__")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
