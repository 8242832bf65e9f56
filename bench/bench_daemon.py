"""API latency of `GET /state` while a job runs, and the daemon's worst event-loop lag.

Run as `python bench/bench_daemon.py [--clients 4] [--rate 200] [--jobs 3] [--speedup 100]`.
It starts a `powderbot daemon` subprocess on the simulated lab with a temporary job store,
queues `--jobs` jobs, and while they run sends `GET /state` at a bounded total rate from
`--clients` concurrent connections (a local operator dashboard's load, not a flood). It reports
the request latency (p50, p99) and the daemon's own loop-lag monitor (`GET /metrics`) over the
same window. The target is p99 ≤ 5 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import aiohttp
import numpy as np


def start_daemon(tmp: Path, speedup: float) -> tuple[subprocess.Popen[bytes], str]:
    cmd = [
        sys.executable,
        "-m",
        "powderbot.controller.cli.main",
        "daemon",
        "--port",
        "0",
        "--db",
        str(tmp / "bench.sqlite"),
        "--speedup",
        str(speedup),
        "--log-level",
        "WARNING",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=open(tmp / "stderr.txt", "wb"))  # noqa: SIM115
    assert proc.stdout is not None
    line = proc.stdout.readline().decode()
    if " on http://" not in line:
        raise SystemExit(f"daemon did not start: {(tmp / 'stderr.txt').read_text()[-2000:]}")
    return proc, line.rsplit(" on ", 1)[1].strip()


async def client(
    session: aiohttp.ClientSession, url: str, period_s: float, until: asyncio.Event, latencies: list[float]
) -> None:
    next_at = time.perf_counter()
    while not until.is_set():
        t0 = time.perf_counter()
        async with session.get(f"{url}/state") as resp:
            await resp.read()
        latencies.append(time.perf_counter() - t0)
        next_at += period_s
        await asyncio.sleep(max(0.0, next_at - time.perf_counter()))


async def run(args: argparse.Namespace, url: str) -> None:
    async with aiohttp.ClientSession() as session:
        async with session.post(f"{url}/metrics/reset"):
            pass
        ids = []
        for i in range(args.jobs):
            async with session.post(
                f"{url}/jobs", json={"material": ["NaCl", "sugar", "flour"][i % 3], "target_mg": 15.0}
            ) as resp:
                ids.append((await resp.json())["id"])
        done = asyncio.Event()
        latencies: list[float] = []
        period = args.clients / args.rate
        tasks = [asyncio.create_task(client(session, url, period, done, latencies)) for _ in range(args.clients)]
        started = time.perf_counter()
        while True:  # until the last job ends; polled through the same API the load uses
            async with session.get(f"{url}/jobs/{ids[-1]}") as resp:
                if (await resp.json())["status"] not in ("queued", "running"):
                    break
            await asyncio.sleep(0.2)
        done.set()
        await asyncio.gather(*tasks)
        wall = time.perf_counter() - started
        async with session.get(f"{url}/metrics") as resp:
            lag = (await resp.json())["loop_lag_ms"]
    ms = np.array(latencies) * 1000.0
    p50, p99 = np.percentile(ms, [50, 99])
    print(
        f"{args.jobs} jobs in {wall:.1f} s wall at speedup {args.speedup:g}; "
        f"{ms.size} GET /state from {args.clients} clients at ≤ {args.rate:g}/s"
    )
    print(f"GET /state latency: p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {ms.max():.2f} ms (target p99 ≤ 5 ms)")
    print(
        f"event-loop lag: p50 {lag['p50']:.2f} ms, p99 {lag['p99']:.2f} ms, worst {lag['max']:.2f} ms "
        f"({lag['samples']} samples)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--rate", type=float, default=200.0, help="total requests per second")
    parser.add_argument("--jobs", type=int, default=3)
    parser.add_argument("--speedup", type=float, default=100.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        proc, url = start_daemon(Path(tmp), args.speedup)
        try:
            asyncio.run(run(args, url))
        finally:
            proc.terminate()
            proc.wait(30)


if __name__ == "__main__":
    main()
