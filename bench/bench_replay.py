"""Wall time to replay each golden session in tests/sessions/ (load + controller run + checks).

Run as `python bench/bench_replay.py [--runs N] [SESSION_DIR ...]`. The target is well under a
second per session: replays run in the test suite on every change. "load" is reading and checking
the folder (JSON, frames); "replay" is the controller run on simulated time against the drivers.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from powderbot.controller.lab.logs import configure_logging
from powderbot.controller.sessions.replay import replay
from powderbot.drivers.replay.session import Session

SESSIONS = Path(__file__).resolve().parents[1] / "tests" / "sessions"


def time_session(folder: Path, runs: int) -> tuple[float, float, int, float]:
    """Median load and replay wall times (s), the calls replayed, and the session's robot time (s)."""
    loads, replays = [], []
    calls, robot_s = 0, 0.0
    for _ in range(runs):
        t0 = time.perf_counter()
        session = Session.load(folder)
        t1 = time.perf_counter()
        report = replay(session)
        t2 = time.perf_counter()
        loads.append(t1 - t0)
        replays.append(t2 - t1)
        calls, robot_s = report.calls_replayed, report.result.total_s
    return statistics.median(loads), statistics.median(replays), calls, robot_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("sessions", nargs="*", type=Path, help="session folders (default: the golden ones)")
    parser.add_argument("--runs", type=int, default=5, help="repetitions per session (median reported)")
    args = parser.parse_args()
    configure_logging(json=False, level="ERROR")
    folders = args.sessions or sorted(p.parent for p in SESSIONS.glob("*/manifest.json"))
    replay(folders[0])  # warm-up: imports, ONNX session creation
    print(f"{'session':<22} {'calls':>5} {'robot s':>8} {'load ms':>8} {'replay ms':>10} {'total ms':>9}")
    for folder in folders:
        load_s, replay_s, calls, robot_s = time_session(folder, args.runs)
        total = (load_s + replay_s) * 1000
        print(
            f"{folder.name:<22} {calls:>5} {robot_s:>8.1f} {load_s * 1000:>8.1f} {replay_s * 1000:>10.1f} {total:>9.1f}"
        )


if __name__ == "__main__":
    main()
