"""Export of a recurrent (RecurrentPPO LSTM) actor and the runtime that carries its state.

Trains a tiny RecurrentPPO for a few dozen steps (seconds), exports it and checks the ONNX runtime
against torch: the state must be carried between `act` calls and zeroed by `reset()`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sb3_contrib")
pytest.importorskip("onnx")

from powderbot.controller.research.training.export import export_run  # noqa: E402
from powderbot.controller.research.training.train import TrainConfig, train  # noqa: E402
from powderbot.models import flip_actions as fa  # noqa: E402
from powderbot.models.policy import FlipPolicy  # noqa: E402


@pytest.fixture(scope="module")
def lstm_policy(tmp_path_factory: pytest.TempPathFactory) -> FlipPolicy:
    tmp = tmp_path_factory.mktemp("rppo")
    config = TrainConfig(
        seed=0,
        total_timesteps=64,
        algorithm="recurrent-ppo",
        randomise_world=True,
        n_envs=2,
        n_steps=16,
        batch_size=16,
        n_epochs=1,
        lstm_hidden_size=8,
        net_arch=[8],
    )
    run = train(config, tmp / "runs", "test")
    out = tmp / "lstm.onnx"
    export_run(run, out)
    return FlipPolicy.load(out)


# One episode: 120 mg of a sugar-like powder at the fast profile, the reading rising towards 15 mg.
CONTEXT = fa.DispenseContext(120.0, 30.9, 0.84, 500.0, 0.4)
STEPS = [(0.0, 10.0), (0.0, 13.0), (2.5, 16.0), (6.0, 19.0), (9.5, 22.0), (12.8, 22.0)]


def _episode_inputs() -> np.ndarray:
    return np.stack([fa.observation(w, pitch, 15.0, CONTEXT) for w, pitch in STEPS])


def test_lstm_policy_loads_with_its_state_inputs(lstm_policy: FlipPolicy) -> None:
    assert lstm_policy.memory == fa.LSTM_MEMORY_KIND and lstm_policy.recurrent
    assert [i.name for i in lstm_policy.session.get_inputs()] == ["obs", "h_in", "c_in"]
    assert lstm_policy.lstm_hidden_size == 8
    assert lstm_policy.metadata["flip.algorithm"] == "RecurrentPPO"


def test_runtime_carries_the_state_and_reset_zeroes_it(lstm_policy: FlipPolicy) -> None:
    obs, expected = lstm_policy.reference()  # torch's actions over the reference rows, state carried
    assert obs.shape[1] == fa.OBS_DIM
    np.testing.assert_allclose(lstm_policy.raw_actions(obs), expected, atol=1e-5)
    # raw_actions (now checked against torch) runs rows as one episode from a zero state: act must agree.
    inputs = _episode_inputs()
    carried = lstm_policy.raw_actions(inputs)
    lstm_policy.reset(CONTEXT)
    first = [lstm_policy.act(w, pitch, 15.0).raw for w, pitch in STEPS]
    np.testing.assert_allclose(first, carried, atol=1e-5)
    # Without a reset the state runs on, so the same observations give other actions …
    again = [lstm_policy.act(w, pitch, 15.0).raw for w, pitch in STEPS]
    assert not np.allclose(again, carried, atol=1e-4)
    # … and a reset starts the next dispense from a zero state.
    lstm_policy.reset(CONTEXT)
    np.testing.assert_allclose(lstm_policy.act(*STEPS[0], 15.0).raw, carried[0], atol=1e-5)
    # A stateless evaluation of step k (from zero) differs from the carried one for k > 0.
    assert not np.allclose(lstm_policy.raw_actions(inputs[3:4])[0], carried[3], atol=1e-4)


def test_recurrent_ppo_refuses_the_one_step_memory_option(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="LSTM"):
        train(TrainConfig(algorithm="recurrent-ppo", memory=True, total_timesteps=1), tmp_path)
