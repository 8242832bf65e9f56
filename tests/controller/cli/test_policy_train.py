"""`powderbot policy train` is the one entry point of training: every option reaches the run's TrainConfig.

The trainer itself is replaced here (a run takes minutes); test_training_resume.py and
test_policy_randomise.py train for real. Needs the `train` extra; skipped without it.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
pytest.importorskip("sb3_contrib")

from powderbot.controller.cli import policy  # noqa: E402
from powderbot.controller.cli.main import main  # noqa: E402
from powderbot.controller.research.training import train as train_module  # noqa: E402
from powderbot.controller.research.training import worlds  # noqa: E402


@pytest.fixture
def trained(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> dict[str, Any]:
    """What `train` was called with, in place of training."""
    seen: dict[str, Any] = {}

    def fake_train(config: train_module.TrainConfig, runs_dir: Path, command: str | None = None) -> Path:
        seen.update(config=config, runs_dir=runs_dir, command=command)
        return tmp_path / "run"

    monkeypatch.setattr(train_module, "train", fake_train)
    return seen


def test_every_option_reaches_the_runs_config(trained: dict[str, Any], tmp_path: Path) -> None:
    previous = tmp_path / "flip-previous"
    previous.mkdir()
    (previous / "model.zip").write_bytes(b"")
    argv = ["policy", "train", "--algorithm", "recurrent-ppo", "--timesteps", "500", "--seed", "3"]
    argv += ["--loads", "mass", "--dual-share", "0.25", "--net-arch", "64", "32", "--randomise"]
    argv += ["--max-wall-s", "3300", "--max-cpu-s", "120.5", "--resume", str(previous)]
    argv += ["--runs-dir", str(tmp_path / "runs"), "--eval-episodes", "0"]
    assert main(argv) == 0
    config = trained["config"]
    assert (config.algorithm, config.total_timesteps, config.seed) == ("recurrent-ppo", 500, 3)
    assert (config.load_source, config.dual_speed_share, config.net_arch) == ("mass", 0.25, [64, 32])
    assert config.randomise == tuple(sorted(worlds.CATEGORIES))  # --randomise alone: all of them
    assert (config.max_wall_s, config.max_cpu_s, config.resume_from) == (3300.0, 120.5, str(previous))
    assert trained["runs_dir"] == tmp_path / "runs"
    assert trained["command"].startswith("powderbot ")


def test_without_options_the_run_is_the_configs_defaults(trained: dict[str, Any]) -> None:
    assert main(["policy", "train", "--eval-episodes", "0"]) == 0
    config, default = trained["config"], train_module.TrainConfig()
    assert [f.name for f in fields(config) if getattr(config, f.name) != getattr(default, f.name)] == []


def test_memory_reaches_a_sac_run(trained: dict[str, Any]) -> None:
    assert main(["policy", "train", "--memory", "--randomise", "powder", "--eval-episodes", "0"]) == 0
    assert trained["config"].memory and trained["config"].randomise == ("powder",)


def test_the_command_line_offers_the_trainers_algorithms() -> None:
    assert policy.ALGORITHMS == train_module.ALGORITHMS
