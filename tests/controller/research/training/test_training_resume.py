"""`--resume` of a SAC run: the replay buffer travels with the run, or is refilled before updating.

model.zip holds no replay buffer; without one SB3 would update at once on the first few transitions.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("stable_baselines3")

from powderbot.controller.research.training.train import REPLAY_BUFFER_FILE, TrainConfig, _restore_replay_buffer, train  # noqa: E402

TINY: dict[str, Any] = dict(
    total_timesteps=150, learning_starts=50, batch_size=16, net_arch=[8], randomise=("balance",)
)


def test_a_resumed_sac_run_loads_the_replay_buffer_it_saved(tmp_path: Path) -> None:
    first = train(TrainConfig(seed=1, **TINY), tmp_path)
    assert (first / REPLAY_BUFFER_FILE).is_file()
    second = train(TrainConfig(seed=2, resume_from=str(first), **TINY), tmp_path)
    meta = json.loads((second / "config.json").read_text())
    assert meta["resumed_timesteps"] == 150
    assert meta["resumed_replay_buffer"] == "loaded (150 transitions)"
    assert meta["timesteps_done"] == 300
    assert meta["config"]["randomise"] == ["balance"]


def test_a_run_without_a_saved_buffer_refills_before_updating(tmp_path: Path) -> None:
    first = train(TrainConfig(seed=1, **TINY), tmp_path)
    (first / REPLAY_BUFFER_FILE).unlink()  # as the runs saved before the buffer was
    second = train(TrainConfig(seed=2, resume_from=str(first), **TINY), tmp_path)
    meta = json.loads((second / "config.json").read_text())
    assert meta["resumed_replay_buffer"] == "none saved: refilled with 50 transitions before updating"
    assert meta["timesteps_done"] == 300
    from stable_baselines3 import SAC

    model = SAC.load(first / "model.zip", device="cpu")
    _restore_replay_buffer(model, first, TrainConfig(**TINY))
    assert model.learning_starts == 150 + 50  # no update until 50 new transitions are in
