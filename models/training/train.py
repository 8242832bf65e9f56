"""Train the Random FLIP policy with SAC (stable-baselines3) on `FlipDispenseEnv`.

Writes a run directory: `config.json` (everything needed to reproduce it, the command included),
`model.zip`, `episodes.csv` (return and final error per episode) and `curve.png`.
Why SAC with an MLP actor: docs/decisions/0002-flip-policy-algorithm.md.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from powderbot.models import flip_actions as fa
from powderbot.models.training.env import FlipDispenseEnv


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    total_timesteps: int = 60_000
    learning_rate: float = 3e-4
    batch_size: int = 256
    buffer_size: int = 200_000
    learning_starts: int = 2_000
    gamma: float = 0.95  # ten-step episodes: a short horizon is enough and learns faster
    tau: float = 0.005
    net_arch: list[int] = field(default_factory=lambda: [128, 128])
    reward_scale: float = 0.1  # returns reach −300; SAC's entropy target prefers O(1–10) rewards
    episode_length: int = fa.EPISODE_LENGTH
    torch_threads: int = 1
    load_source: str = "range"  # "range": uniform over the accepted fill; "scoop-loop": Algorithm 2's loads
    dual_speed_share: float = 0.0  # share of episodes at the dual-velocity pairing, the rest random
    memory: bool = False  # actor input [o_t, o_{t−1}, a_{t−1}] instead of o_t alone


class _ScaledReward(gym.RewardWrapper):
    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        self.scale = scale

    def reward(self, reward: SupportsFloat) -> float:
        return float(reward) * self.scale


def _progress_callback(total: int, log: list[dict[str, float]]):
    from stable_baselines3.common.callbacks import BaseCallback

    class ProgressAndLog(BaseCallback):
        """A tqdm bar plus one row per finished episode (return, |error|) for the curve."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, unit="step", desc="SAC", mininterval=2.0)
            self.ret = 0.0

        def _on_step(self) -> bool:
            self.bar.update(1)
            self.ret += float(self.locals["rewards"][0])
            if self.locals["dones"][0]:
                info = self.locals["infos"][0]
                log.append({"step": self.num_timesteps, "return": self.ret, "abs_error_mg": abs(info["error_mg"])})
                self.ret = 0.0
                if len(log) % 200 == 0:
                    recent = np.mean([r["abs_error_mg"] for r in log[-200:]])
                    self.bar.set_postfix(mae_mg=f"{recent:.2f}", episodes=len(log))
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return ProgressAndLog()


def _plot_curve(log: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["step"] for r in log])
    err = np.array([r["abs_error_mg"] for r in log])
    ret = np.array([r["return"] for r in log])
    window = max(1, min(200, len(log) // 10))
    kernel = np.ones(window) / window
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    ax1.plot(steps, err, ",", alpha=0.3)
    if len(log) >= window:
        ax1.plot(steps[window - 1 :], np.convolve(err, kernel, "valid"), "C1")
    ax1.set_ylabel("|final error| (mg)")
    ax1.set_ylim(0, 20)
    ax2.plot(steps, ret, ",", alpha=0.3)
    if len(log) >= window:
        ax2.plot(steps[window - 1 :], np.convolve(ret, kernel, "valid"), "C1")
    ax2.set_ylabel("episode return (scaled)")
    ax2.set_xlabel("environment step")
    fig.suptitle(f"Random FLIP, SAC (moving mean over {window} episodes)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _new_run_dir(runs_dir: Path, seed: int) -> Path:
    """runs/flip-<time>-s<seed>, with a suffix when two runs start in the same second."""
    stem = f"flip-{datetime.now().strftime('%Y%m%d-%H%M%S')}-s{seed}"
    runs_dir.mkdir(parents=True, exist_ok=True)
    for n in range(1, 100):
        run_dir = runs_dir / (stem if n == 1 else f"{stem}-{n}")
        try:
            run_dir.mkdir()
            return run_dir
        except FileExistsError:
            continue
    raise RuntimeError(f"{runs_dir}: could not create a new run folder for {stem}")


def train(config: TrainConfig, runs_dir: Path = Path("runs"), command: str | None = None) -> Path:
    """Train and return the run directory."""
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(config.torch_threads)
    run_dir = _new_run_dir(runs_dir, config.seed)
    meta: dict[str, Any] = {
        "config": asdict(config),
        "algorithm": "SAC",
        "command": command or " ".join(["powderbot", *sys.argv[1:]]),
        "scaling": fa.SCALING_METADATA,
    }
    (run_dir / "config.json").write_text(json.dumps(meta, indent=2))
    env = _ScaledReward(
        FlipDispenseEnv(
            episode_length=config.episode_length,
            load_source=config.load_source,
            dual_speed_share=config.dual_speed_share,
            memory=config.memory,
        ),
        config.reward_scale,
    )
    env.reset(seed=config.seed)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=config.learning_rate,
        batch_size=config.batch_size,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        gamma=config.gamma,
        tau=config.tau,
        policy_kwargs={"net_arch": list(config.net_arch)},
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    log: list[dict[str, float]] = []
    started = time.monotonic()
    model.learn(total_timesteps=config.total_timesteps, callback=_progress_callback(config.total_timesteps, log))
    meta["wall_time_s"] = round(time.monotonic() - started, 1)
    meta["episodes"] = len(log)
    (run_dir / "config.json").write_text(json.dumps(meta, indent=2))
    model.save(run_dir / "model.zip")
    with (run_dir / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["step", "return", "abs_error_mg"])
        writer.writeheader()
        writer.writerows(log)
    _plot_curve(log, run_dir / "curve.png")
    return run_dir
