"""Seeds and worker processes shared by the experiments.

Every task carries its own seed, derived from the run's seed and the task's identity, so results do
not depend on the number of workers or the order in which tasks finish.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import TypeVar

import numpy as np
from tqdm import tqdm

from powderbot.controller.lab.logs import configure_logging

T = TypeVar("T")
R = TypeVar("R")


def task_seed(base: int, *keys: int | str) -> int:
    """A 32-bit seed from the run's seed and a task's keys, stable across processes and Python runs."""
    words = [int(base)]
    for key in keys:
        if isinstance(key, str):
            key = int.from_bytes(hashlib.blake2b(key.encode(), digest_size=4).digest(), "little")
        words.append(int(key))
    return int(np.random.SeedSequence(words).generate_state(1)[0])


def quiet_logging() -> None:
    """Workers log warnings only: thousands of simulated jobs would otherwise flood the terminal."""
    configure_logging(level="WARNING")
    logging.getLogger("transitions").setLevel(logging.ERROR)


def run_tasks(
    fn: Callable[[T], R], tasks: Sequence[T], *, workers: int = 1, desc: str = "", progress: bool = True
) -> list[R]:
    """`[fn(t) for t in tasks]`, over `workers` processes (each running its own event loops)."""
    bar = tqdm(total=len(tasks), desc=desc, disable=not progress, unit="task", dynamic_ncols=True)
    try:
        if workers <= 1:  # in this process: its logging is the caller's business
            results = []
            for task in tasks:
                results.append(fn(task))
                bar.update()
            return results
        out: list[R | None] = [None] * len(tasks)
        with ProcessPoolExecutor(max_workers=workers, initializer=quiet_logging) as pool:
            futures = {pool.submit(fn, task): i for i, task in enumerate(tasks)}
            for future in as_completed(futures):
                out[futures[future]] = future.result()
                bar.update()
        return out  # type: ignore[return-value]  # every slot was filled
    finally:
        bar.close()
