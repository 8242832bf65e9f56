"""Train the Random FLIP policy on `FlipDispenseEnv`: SAC (stable-baselines3) with an MLP actor, or
RecurrentPPO (sb3-contrib) with an LSTM actor; either with domain randomisation (`--randomise`).

Writes a run directory: `config.json` (everything needed to reproduce it, the command included),
`model.zip`, `episodes.csv` (return and final error per episode) and `curve.png`.
Why SAC with an MLP actor: docs/decisions/0002-flip-policy-algorithm.md.
Its command line is `powderbot policy train` (controller/cli/policy.py), e.g.
`powderbot policy train --algorithm recurrent-ppo --randomise --timesteps N`.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from powderbot.controller.research.training.env import FlipDispenseEnv
from powderbot.models import flip_actions as fa

if TYPE_CHECKING:
    from stable_baselines3.common.callbacks import BaseCallback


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
    randomise_world: bool = False  # domain randomisation of physics and balance (worlds.sample_world)
    randomise: tuple[str, ...] = ()  # or only these categories of worlds.CATEGORIES (powder, balance, sensor)
    held_out_seed: int | None = None  # the seeded held-out world (worlds.held_out_world) the run is judged in
    algorithm: str = "sac"  # "sac" (MLP actor) or "recurrent-ppo" (sb3-contrib, LSTM actor)
    # RecurrentPPO only: parallel envs, rollout length per env, epochs per update, LSTM width.
    n_envs: int = 8
    n_steps: int = 128
    n_epochs: int = 5
    lstm_hidden_size: int = 64
    # Budget: stop learning (and save) once this much wall or process CPU time has passed (None: no limit).
    max_wall_s: float | None = None
    max_cpu_s: float | None = None
    resume_from: str | None = None  # a run folder: continue its model.zip for total_timesteps more steps


ALGORITHMS = ("sac", "recurrent-ppo")


class _ScaledReward(gym.RewardWrapper):
    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        self.scale = scale

    def reward(self, reward: SupportsFloat) -> float:
        return float(reward) * self.scale


def _progress_callback(
    total: int, log: list[dict[str, float]], max_wall_s: float | None = None, max_cpu_s: float | None = None
) -> BaseCallback:
    from stable_baselines3.common.callbacks import BaseCallback

    class ProgressAndLog(BaseCallback):
        """A tqdm bar plus one row per finished episode (return, |error|) for the curve."""

        def _over_budget(self) -> bool:
            wall = max_wall_s is not None and time.monotonic() - self.wall0 > max_wall_s
            cpu = max_cpu_s is not None and time.process_time() - self.cpu0 > max_cpu_s
            return wall or cpu

        def _on_training_start(self) -> None:
            self.wall0, self.cpu0 = time.monotonic(), time.process_time()
            self.bar = tqdm(total=total, unit="step", desc="train", mininterval=10.0)

        def _on_step(self) -> bool:
            rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
            self.bar.update(len(rewards))
            if not hasattr(self, "rets"):
                self.rets = np.zeros(len(rewards))
            self.rets += np.asarray(rewards, dtype=float)
            for k, done in enumerate(dones):
                if done:
                    error = abs(infos[k]["error_mg"])
                    log.append({"step": self.num_timesteps, "return": float(self.rets[k]), "abs_error_mg": error})
                    self.rets[k] = 0.0
                    if len(log) % 200 == 0:
                        recent = np.mean([r["abs_error_mg"] for r in log[-200:]])
                        self.bar.set_postfix(mae_mg=f"{recent:.2f}", episodes=len(log))
            return not self._over_budget()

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


REPLAY_BUFFER_FILE = "replay_buffer.pkl"


def _restore_replay_buffer(model: Any, previous_run: Path, config: TrainConfig) -> str:
    """Give a resumed SAC run the replay buffer it had, or refill one before it updates.

    model.zip holds no replay buffer. Without one, SB3 would update at once (the step count is past
    `learning_starts`) on batches drawn from the first few transitions. Older runs saved none: then
    the run collects `learning_starts` fresh transitions (random actions, as a new run does) first.
    """
    saved = previous_run / REPLAY_BUFFER_FILE
    if saved.is_file():
        model.load_replay_buffer(saved)
        return f"loaded ({model.replay_buffer.size()} transitions)"
    model.learning_starts = int(model.num_timesteps) + config.learning_starts
    return f"none saved: refilled with {config.learning_starts} transitions before updating"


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

    if config.algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {config.algorithm!r}; expected one of {', '.join(ALGORITHMS)}")
    if config.algorithm == "recurrent-ppo" and config.memory:
        raise ValueError("an LSTM actor carries its own memory: --memory is for the SAC MLP actor only")
    torch.set_num_threads(config.torch_threads)
    run_dir = _new_run_dir(runs_dir, config.seed)
    meta: dict[str, Any] = {
        "config": asdict(config),
        "algorithm": "SAC" if config.algorithm == "sac" else "RecurrentPPO",
        "command": command or " ".join(["powderbot", *sys.argv[1:]]),
        "scaling": fa.SCALING_METADATA,
    }
    (run_dir / "config.json").write_text(json.dumps(meta, indent=2))

    def make_env() -> gym.Env:
        return _ScaledReward(
            FlipDispenseEnv(
                episode_length=config.episode_length,
                load_source=config.load_source,
                dual_speed_share=config.dual_speed_share,
                memory=config.memory,
                randomise_world=config.randomise_world,
                randomise=frozenset(config.randomise),
            ),
            config.reward_scale,
        )

    model: Any
    if config.algorithm == "sac":
        from stable_baselines3 import SAC

        env = make_env()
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
    else:
        from sb3_contrib import RecurrentPPO
        from stable_baselines3.common.vec_env import DummyVecEnv

        vec = DummyVecEnv([make_env for _ in range(config.n_envs)])
        vec.seed(config.seed)
        model = RecurrentPPO(
            "MlpLstmPolicy",
            vec,
            learning_rate=config.learning_rate,
            n_steps=config.n_steps,
            batch_size=config.batch_size,
            n_epochs=config.n_epochs,
            gamma=config.gamma,
            policy_kwargs={
                "lstm_hidden_size": config.lstm_hidden_size,
                "net_arch": {"pi": list(config.net_arch), "vf": list(config.net_arch)},
            },
            seed=config.seed,
            device="cpu",
            verbose=0,
        )
    log: list[dict[str, float]] = []
    started, cpu_started = time.monotonic(), time.process_time()
    callback = _progress_callback(config.total_timesteps, log, config.max_wall_s, config.max_cpu_s)
    if config.resume_from is not None:  # same env and algorithm, the trained weights and step count
        previous = Path(config.resume_from) / "model.zip"
        model = type(model).load(previous, env=model.get_env(), device="cpu")
        meta["resumed_timesteps"] = int(model.num_timesteps)
        if config.algorithm == "sac":
            meta["resumed_replay_buffer"] = _restore_replay_buffer(model, Path(config.resume_from), config)
    fresh = config.resume_from is None
    model.learn(total_timesteps=config.total_timesteps, callback=callback, reset_num_timesteps=fresh)
    meta["wall_time_s"] = round(time.monotonic() - started, 1)
    meta["cpu_time_s"] = round(time.process_time() - cpu_started, 1)
    meta["timesteps_done"] = int(model.num_timesteps)
    meta["episodes"] = len(log)
    (run_dir / "config.json").write_text(json.dumps(meta, indent=2))
    model.save(run_dir / "model.zip")
    if config.algorithm == "sac":  # model.zip leaves SAC's replay buffer out; --resume needs it
        model.save_replay_buffer(run_dir / REPLAY_BUFFER_FILE)
    with (run_dir / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["step", "return", "abs_error_mg"])
        writer.writeheader()
        writer.writerows(log)
    _plot_curve(log, run_dir / "curve.png")
    return run_dir
