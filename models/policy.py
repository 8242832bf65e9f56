"""The FLIP dispensing policy at runtime: an ONNX actor behind physical units (onnxruntime only).

The model is checked on load against `flip_actions` (shapes, names, scaling metadata) because a
mismatched scaling would not crash, it would just pour the wrong amount. Single steps reuse one
input buffer and a one-thread session: this sits in the dispense loop between scale readings.

Three actor kinds (`flip.memory`): stateless (`none`), one step of history (`prev_obs_action`), and
an LSTM (`lstm`, RecurrentPPO) whose (h, c) state the runtime carries between steps and zeroes on
`reset()`, which the controller calls at the start of each dispense.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import onnxruntime as ort

from powderbot.drivers.errors import PowderbotError
from powderbot.models import flip_actions as fa

SHIPPED_MODEL = "flip_random.onnx"
INPUT_NAME = "obs"
OUTPUT_NAME = "action"
STATE_INPUTS = ("h_in", "c_in")  # an LSTM actor's recurrent state, [1, batch, H] each
STATE_OUTPUTS = ("h_out", "c_out")
REQUIRED_METADATA = ("flip.model_version", "flip.reference_obs", "flip.reference_action")


class PolicyError(PowderbotError):
    """The policy cannot be used: bad file, mismatched model, or an observation it must not act on."""


def shipped_model_path(name: str = SHIPPED_MODEL) -> Path:
    """A model file shipped inside `powderbot.models` (default: the lab's default policy)."""
    return Path(str(resources.files("powderbot.models").joinpath(name)))


def input_dim_for(memory: str) -> int:
    """Width of the network input for a `flip.memory` kind ("none", `fa.MEMORY_KIND` or "lstm")."""
    if memory in ("none", fa.LSTM_MEMORY_KIND):
        return fa.OBS_DIM
    if memory == fa.MEMORY_KIND:
        return fa.MEMORY_INPUT_DIM
    raise ValueError(
        f"unknown memory kind {memory!r} (this runtime knows 'none', {fa.MEMORY_KIND!r} and {fa.LSTM_MEMORY_KIND!r})"
    )


def _lstm_hidden_size(meta: dict[str, str], source: str) -> int:
    try:
        hidden = int(meta["flip.lstm_hidden_size"])
    except (KeyError, ValueError):
        raise PolicyError(f"{source}: an LSTM policy needs an integer flip.lstm_hidden_size in its metadata") from None
    if hidden < 1:
        raise PolicyError(f"{source}: flip.lstm_hidden_size must be ≥ 1, got {hidden}")
    return hidden


def _check_signature(session: ort.InferenceSession, source: str) -> None:
    problems = []
    inputs, outputs = session.get_inputs(), session.get_outputs()
    meta = session.get_modelmeta().custom_metadata_map
    memory = meta.get("flip.memory", "none")
    try:
        dim = input_dim_for(memory)
    except ValueError as exc:
        raise PolicyError(f"{source}: not a usable FLIP policy: metadata flip.memory: {exc}") from None
    lstm = memory == fa.LSTM_MEMORY_KIND
    in_names = [INPUT_NAME, *STATE_INPUTS] if lstm else [INPUT_NAME]
    out_names = [OUTPUT_NAME, *STATE_OUTPUTS] if lstm else [OUTPUT_NAME]
    if [i.name for i in inputs] != in_names:
        problems.append(f"inputs {[i.name for i in inputs]} (expected {in_names})")
    elif inputs[0].type != "tensor(float)" or len(inputs[0].shape) != 2 or inputs[0].shape[1] != dim:
        problems.append(f"input {inputs[0].type} {inputs[0].shape} (expected tensor(float) [batch, {dim}])")
    if [o.name for o in outputs] != out_names:
        problems.append(f"outputs {[o.name for o in outputs]} (expected {out_names})")
    elif outputs[0].type != "tensor(float)" or len(outputs[0].shape) != 2 or outputs[0].shape[1] != fa.ACT_DIM:
        problems.append(f"output {outputs[0].type} {outputs[0].shape} (expected tensor(float) [batch, {fa.ACT_DIM}])")
    if lstm and not problems:
        hidden = _lstm_hidden_size(meta, source)
        for tensor in (*inputs[1:], *outputs[1:]):
            if len(tensor.shape) != 3 or tensor.shape[0] != 1 or tensor.shape[2] != hidden:
                problems.append(f"state {tensor.name} {tensor.shape} (expected [1, batch, {hidden}])")
    for key, expected in fa.SCALING_METADATA.items():
        if meta.get(key) != expected:
            problems.append(f"metadata {key}={meta.get(key)!r} (this runtime uses {expected!r})")
    problems += [f"metadata {key} missing" for key in REQUIRED_METADATA if key not in meta]
    if problems:
        raise PolicyError(f"{source}: not a usable FLIP policy: " + "; ".join(problems))


class FlipPolicy:
    """An MLP actor, stateless or with one step of memory ([o_t, o_{t−1}, a_{t−1}], `flip.memory`),
    or an LSTM actor (`flip.memory = lstm`).

    With memory, `act` remembers its last observation and action (or the LSTM's (h, c)) until
    `reset()`, which the controller calls at the start of every dispensing episode.
    """

    def __init__(self, session: ort.InferenceSession, source: str) -> None:
        _check_signature(session, source)
        self.session = session
        self.source = source
        self.metadata: dict[str, str] = dict(session.get_modelmeta().custom_metadata_map)
        self.memory = self.metadata.get("flip.memory", "none")
        self.input_dim = input_dim_for(self.memory)
        self._obs = np.zeros((1, self.input_dim), dtype=np.float32)
        self._prev_obs: np.ndarray | None = None
        self._prev_action: tuple[float, float] | None = None
        self._context: fa.DispenseContext | None = None
        self.lstm_hidden_size = (
            _lstm_hidden_size(self.metadata, source) if self.memory == fa.LSTM_MEMORY_KIND else 0
        )
        self._h = np.zeros((1, 1, self.lstm_hidden_size), dtype=np.float32)
        self._c = np.zeros((1, 1, self.lstm_hidden_size), dtype=np.float32)

    @classmethod
    def load(cls, path: Path | None = None) -> FlipPolicy:
        """The model at `path`, or the shipped `flip_random.onnx`."""
        target = shipped_model_path() if path is None else Path(path)
        if not target.is_file():
            raise PolicyError(f"{target}: policy model not found")
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            session = ort.InferenceSession(str(target), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises several unrelated types for a bad file
            raise PolicyError(f"{target}: not a readable ONNX model ({type(exc).__name__}: {exc})") from None
        return cls(session, str(target))

    def reset(self, context: fa.DispenseContext | None = None) -> None:
        """Start of a dispensing episode: take its context (load, powder, profile), forget the previous
        observation and action (and zero (h, c))."""
        self._context = context
        self._prev_obs = None
        self._prev_action = None
        self._h = np.zeros_like(self._h)
        self._c = np.zeros_like(self._c)

    @property
    def recurrent(self) -> bool:
        return self.memory == fa.LSTM_MEMORY_KIND

    def raw_actions(self, inputs: np.ndarray) -> np.ndarray:
        """Normalised actions for a batch of network inputs [n, input_dim] (already scaled).

        For an LSTM actor the rows are one episode's steps in order, from a zero state (each row is
        one step, the state carried to the next); the policy's own state is left untouched.
        """
        inputs = np.asarray(inputs, dtype=np.float32)
        if inputs.ndim != 2:
            raise PolicyError(f"inputs must be [batch, {self.input_dim}], got shape {inputs.shape}")
        try:
            fa.check_observation(inputs, self.input_dim)
        except ValueError as exc:
            raise PolicyError(str(exc)) from None
        if not self.recurrent:
            out: np.ndarray = self.session.run([OUTPUT_NAME], {INPUT_NAME: inputs})[0]
            return out
        h, c = np.zeros_like(self._h), np.zeros_like(self._c)
        rows = []
        for row in inputs:
            a, h, c = self._run_lstm(row[None, :], h, c)
            rows.append(a[0])
        return np.stack(rows) if rows else np.zeros((0, fa.ACT_DIM), dtype=np.float32)

    def _run_lstm(self, obs: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, h_out, c_out = self.session.run(
            [OUTPUT_NAME, *STATE_OUTPUTS], {INPUT_NAME: obs, STATE_INPUTS[0]: h, STATE_INPUTS[1]: c}
        )
        return a, h_out, c_out

    def act(self, w_current_mg: float, pitch_deg: float, w_goal_mg: float) -> fa.DispenseAction:
        """One step in physical units; NaN/inf inputs raise PolicyError, never give an action."""
        if self._context is None:
            raise PolicyError(f"{self.source}: no dispensing context; call reset(context) at the episode's start")
        obs = fa.observation(w_current_mg, pitch_deg, w_goal_mg, self._context)
        if not np.isfinite(obs).all():
            raise PolicyError(
                f"non-finite observation: w={w_current_mg!r} mg, pitch={pitch_deg!r}°, goal={w_goal_mg!r} mg, "
                f"context {self._context}"
            )
        buf = self._obs
        buf[0, :] = fa.memory_input(obs, self._prev_obs, self._prev_action) if self.memory == fa.MEMORY_KIND else obs
        if self.recurrent:
            out, h, c = self._run_lstm(buf, self._h, self._c)
            a = out[0]
        else:
            a = self.session.run([OUTPUT_NAME], {INPUT_NAME: buf})[0][0]
        a1, a2 = float(a[0]), float(a[1])
        if not (np.isfinite(a1) and np.isfinite(a2)):
            raise PolicyError(f"{self.source}: model produced a non-finite action {a.tolist()}")
        if self.recurrent:
            self._h, self._c = h, c  # only a good step moves the state on
        self._prev_obs, self._prev_action = obs, (a1, a2)
        return fa.to_physical(a1, a2)

    def reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The exporter's fixed network inputs and the torch actions for them."""
        obs = np.asarray(json.loads(self.metadata["flip.reference_obs"]), dtype=np.float32)
        act = np.asarray(json.loads(self.metadata["flip.reference_action"]), dtype=np.float32)
        return obs, act
