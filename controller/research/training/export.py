"""Export a run's deterministic SAC actor to ONNX, with everything the runtime checks on load.

The graph is obs float32 [batch, 3] (or [batch, 8] for an actor with memory: `flip.memory`) →
action float32 [batch, 2] with tanh inside, so the runtime never needs to know SAC's squashing.
A RecurrentPPO run exports its LSTM actor (`flip.memory = lstm`): inputs obs [batch, 3], h_in and
c_in [1, batch, H]; outputs action [batch, 2] (the Gaussian mean clipped to [−1, 1], as SB3's
deterministic predict does), h_out, c_out; the runtime carries (h, c) between steps and zeroes it
per dispense, as RecurrentPPO does at an episode start.
Reference actions computed here by torch go into the metadata, letting a torch-free test prove
ONNX == torch (for the LSTM: one episode over the reference observations, state carried).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from powderbot.models import flip_actions as fa

if TYPE_CHECKING:  # torch, onnx and stable-baselines3 are the optional `train` extra
    import onnx
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3 import SAC

OPSET = 17
MODEL_VERSION = "flip-random-1"


def reference_inputs(memory: bool) -> np.ndarray:
    """Reference network inputs: the states below, as first steps for an actor with memory
    (o_{t−1} = o_t, a_{t−1} = no action), plus, for it, a few later steps with a real history."""
    obs = reference_observations()
    if not memory:
        return obs
    first = [fa.memory_input(o, None, None) for o in obs]
    later = [
        fa.memory_input(obs[3], obs[2], (0.6, 0.4)),
        fa.memory_input(obs[4], obs[3], (-0.2, -0.5)),
        fa.memory_input(obs[2], obs[2], (1.0, 1.0)),
    ]
    return np.stack(first + later).astype(np.float32)


# Contexts of the reference states: (load mg, AoR °, bulk density g/cm³, particle size µm, velocity).
_SUGAR_FAST = fa.DispenseContext(60.0, 30.93, 0.84, 500.0, 0.4)
_FLOUR_SLOW = fa.DispenseContext(180.0, 51.21, 0.585, 60.0, 0.25)
_SAND_FAST = fa.DispenseContext(30.0, 27.69, 1.6, 250.0, 0.4)


def reference_observations() -> np.ndarray:
    """A fixed spread of (w, θ, goal, context) states across the operating range, in observation units."""
    states = [
        (0.0, 10.0, 15.0, _SUGAR_FAST),
        (0.0, 10.0, 20.0, _FLOUR_SLOW),
        (5.0, 19.0, 15.0, _SAND_FAST),
        (12.0, 28.0, 15.0, _SUGAR_FAST),
        (14.3, 31.0, 15.0, _FLOUR_SLOW),
        (18.7, 40.0, 20.0, _SAND_FAST),
        (2.0, 0.0, 10.0, _FLOUR_SLOW),
        (25.0, 45.0, 20.0, _SUGAR_FAST),
    ]
    return np.stack([fa.observation(*s) for s in states]).astype(np.float32)


def _actor_module(model_zip: Path) -> tuple[torch.nn.Module, SAC]:
    import torch
    from stable_baselines3 import SAC

    sac = SAC.load(model_zip, device="cpu")
    actor = sac.policy.actor

    class DeterministicActor(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.latent = actor.latent_pi
            self.mu = actor.mu

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return torch.tanh(self.mu(self.latent(obs)))

    return DeterministicActor().eval(), sac


def _lstm_actor_module(model_zip: Path) -> tuple[torch.nn.Module, RecurrentPPO]:
    import torch
    from sb3_contrib import RecurrentPPO

    ppo = RecurrentPPO.load(model_zip, device="cpu")
    policy = ppo.policy

    class LstmActor(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.features = policy.pi_features_extractor
            self.lstm = cast(torch.nn.LSTM, policy.lstm_actor)
            self.mlp = policy.mlp_extractor.policy_net
            self.action_net = policy.action_net

        def forward(
            self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor
        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            features = self.features(obs)
            out, (h_out, c_out) = self.lstm(features.unsqueeze(0), (h, c))
            action = torch.clamp(self.action_net(self.mlp(out.squeeze(0))), -1.0, 1.0)
            return action, h_out, c_out

    return LstmActor().eval(), ppo


def _export_lstm(run_dir: Path, out: Path) -> None:
    import onnx
    import torch

    module, ppo = _lstm_actor_module(run_dir / "model.zip")
    shape = ppo.observation_space.shape
    if shape is None or int(shape[0]) != fa.OBS_DIM:
        raise RuntimeError(f"{run_dir}: LSTM actor input has shape {shape}, expected ({fa.OBS_DIM},)")
    hidden = int(cast(torch.nn.LSTM, ppo.policy.lstm_actor).hidden_size)
    refs_obs = reference_observations()
    h = torch.zeros(1, 1, hidden)
    c = torch.zeros(1, 1, hidden)
    state = None
    acts = []
    with torch.no_grad():
        for i, o in enumerate(refs_obs):
            a, h, c = module(torch.from_numpy(o[None, :]), h, c)
            acts.append(a.numpy()[0])
            sb3_act, state = ppo.predict(o[None, :], state=state, episode_start=np.array([i == 0]), deterministic=True)
            if not np.allclose(a.numpy(), sb3_act, atol=1e-5):
                raise RuntimeError("exported LSTM actor disagrees with RecurrentPPO's deterministic prediction")
    refs_act = np.stack(acts).astype(np.float32)
    out.parent.mkdir(parents=True, exist_ok=True)
    zeros = torch.zeros(1, 1, hidden)
    torch.onnx.export(
        module,
        (torch.from_numpy(refs_obs[:1]), zeros, zeros),
        str(out),
        input_names=["obs", "h_in", "c_in"],
        output_names=["action", "h_out", "c_out"],
        dynamic_axes={
            "obs": {0: "batch"},
            "action": {0: "batch"},
            "h_in": {1: "batch"},
            "c_in": {1: "batch"},
            "h_out": {1: "batch"},
            "c_out": {1: "batch"},
        },
        opset_version=OPSET,
        dynamo=False,
    )
    _write_metadata(
        run_dir,
        out,
        onnx.load(str(out)),
        refs_obs,
        refs_act,
        memory=fa.LSTM_MEMORY_KIND,
        extra={"flip.lstm_hidden_size": str(hidden)},
        doc="Random FLIP dispensing policy (deterministic RecurrentPPO LSTM actor, state in h/c, clip inside)",
    )


def _write_metadata(
    run_dir: Path,
    out: Path,
    proto: onnx.ModelProto,
    refs_obs: np.ndarray,
    refs_act: np.ndarray,
    memory: str,
    extra: dict[str, str],
    doc: str,
) -> None:
    import onnx

    run_meta = json.loads((run_dir / "config.json").read_text())
    meta = {
        **fa.SCALING_METADATA,
        "flip.model_version": MODEL_VERSION,
        "flip.memory": memory,
        "flip.algorithm": run_meta.get("algorithm", "SAC"),
        "flip.training_config": json.dumps(run_meta.get("config", {}), sort_keys=True),
        "flip.training_command": run_meta.get("command", ""),
        "flip.reference_obs": json.dumps(refs_obs.tolist()),
        "flip.reference_action": json.dumps(refs_act.tolist()),
        **extra,
    }
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.doc_string = doc
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))


def export_run(run_dir: Path, out: Path) -> None:
    import onnx
    import torch

    if json.loads((run_dir / "config.json").read_text()).get("algorithm") == "RecurrentPPO":
        _export_lstm(run_dir, out)
        return
    module, sac = _actor_module(run_dir / "model.zip")
    shape = sac.observation_space.shape
    input_dim = 0 if shape is None else int(shape[0])  # a space without a shape fails the check below
    if input_dim not in (fa.OBS_DIM, fa.MEMORY_INPUT_DIM):
        raise RuntimeError(
            f"{run_dir}: actor input has {input_dim} values, expected {fa.OBS_DIM} or {fa.MEMORY_INPUT_DIM}"
        )
    memory = input_dim == fa.MEMORY_INPUT_DIM
    refs_obs = reference_inputs(memory)
    with torch.no_grad():
        refs_act = module(torch.from_numpy(refs_obs)).numpy()
        # Same actor through SB3's own deterministic path: the export must not change behaviour.
        sb3_act, _ = sac.predict(refs_obs, deterministic=True)
    if not np.allclose(refs_act, sb3_act, atol=1e-5):
        raise RuntimeError("exported actor disagrees with SB3's deterministic prediction")
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        module,
        (torch.from_numpy(refs_obs[:1]),),
        str(out),
        input_names=["obs"],
        output_names=["action"],
        dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
        opset_version=OPSET,
        dynamo=False,
    )
    _write_metadata(
        run_dir,
        out,
        onnx.load(str(out)),
        refs_obs,
        refs_act,
        memory=fa.MEMORY_KIND if memory else "none",
        extra={},
        doc="Random FLIP dispensing policy (deterministic SAC actor, tanh inside)",
    )
