"""The shipped FLIP policy as the controller sees it: onnxruntime only, no torch."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from powderbot.models import flip_actions as fa
from powderbot.models.policy import FlipPolicy, PolicyError, shipped_model_path


@pytest.fixture(scope="module")
def policy() -> FlipPolicy:
    return FlipPolicy.load()


def test_runtime_does_not_import_torch() -> None:
    code = (
        "import sys; from powderbot.models.policy import FlipPolicy; "
        "FlipPolicy.load().act(0.0, 10.0, 15.0); assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_shipped_model_has_documented_signature(policy: FlipPolicy) -> None:
    (inp,) = policy.session.get_inputs()
    (out,) = policy.session.get_outputs()
    assert (inp.name, inp.type, inp.shape[1]) == ("obs", "tensor(float)", 3)
    assert (out.name, out.type, out.shape[1]) == ("action", "tensor(float)", 2)
    assert isinstance(inp.shape[0], str)  # dynamic batch
    for key in ("flip.training_config", "flip.training_command", "flip.model_version"):
        assert policy.metadata[key]
    for key, value in fa.SCALING_METADATA.items():
        assert policy.metadata[key] == value


def test_onnx_matches_torch_reference(policy: FlipPolicy) -> None:
    obs, expected = policy.reference()
    assert obs.shape[1] == 3 and len(obs) >= 5
    np.testing.assert_allclose(policy.raw_actions(obs), expected, atol=1e-5)
    # act() in physical units agrees with the batch path on the same states.
    for row, a in zip(obs, expected, strict=True):
        w, pitch, goal = row[0] / 0.5, math.degrees(row[1] / 5.0), row[2] / 0.5
        action = policy.act(float(w), float(pitch), float(goal))
        np.testing.assert_allclose(action.raw, a, atol=1e-5)
        assert action.incline_deg == pytest.approx(fa.incline_deg(a[0]), abs=1e-3)
        assert action.shake_mm == pytest.approx(fa.shake_mm(a[1]), abs=1e-3)


def test_actions_bounded_in_physical_units(policy: FlipPolicy) -> None:
    rng = np.random.default_rng(0)
    obs = np.stack([fa.observation(w, p, g) for w, p, g in rng.uniform([0, 0, 5], [30, 45, 25], (200, 3))])
    raw = policy.raw_actions(obs)
    assert raw.shape == (200, 2) and np.all(np.abs(raw) <= 1.0)
    a = policy.act(3.0, 12.0, 15.0)
    assert -3.0 <= a.incline_deg <= 3.0
    assert a.shake_mm == 0.0 or 0.9 <= a.shake_mm <= 1000 / 65 + 1e-9


@pytest.mark.parametrize("bad", [(math.nan, 10.0, 15.0), (1.0, math.inf, 15.0), (1.0, 10.0, -math.inf)])
def test_non_finite_observation_rejected(policy: FlipPolicy, bad: tuple[float, float, float]) -> None:
    with pytest.raises(PolicyError, match="non-finite"):
        policy.act(*bad)


def test_wrong_batch_shape_rejected(policy: FlipPolicy) -> None:
    with pytest.raises(PolicyError, match="3"):
        policy.raw_actions(np.zeros((1, 4), dtype=np.float32))
    with pytest.raises(PolicyError, match="batch"):
        policy.raw_actions(np.zeros(3, dtype=np.float32))


def test_missing_and_corrupt_files(tmp_path: Path) -> None:
    with pytest.raises(PolicyError, match="not found"):
        FlipPolicy.load(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is not a protobuf")
    with pytest.raises(PolicyError, match="not a readable ONNX model"):
        FlipPolicy.load(junk)


def test_opset_at_least_17() -> None:
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(shipped_model_path()))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17


def _save(model, path: Path) -> Path:
    import onnx

    onnx.save(model, str(path))
    return path


def test_wrong_scaling_metadata_rejected(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(shipped_model_path()))
    for entry in model.metadata_props:
        if entry.key == "flip.observation":
            entry.value = "[w_current_mg, pitch_deg, w_goal_mg]"
    with pytest.raises(PolicyError, match="flip.observation"):
        FlipPolicy.load(_save(model, tmp_path / "scaled.onnx"))


def test_missing_reference_metadata_rejected(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(shipped_model_path()))
    kept = [(e.key, e.value) for e in model.metadata_props if e.key != "flip.reference_action"]
    del model.metadata_props[:]
    for key, value in kept:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    with pytest.raises(PolicyError, match="flip.reference_action missing"):
        FlipPolicy.load(_save(model, tmp_path / "noref.onnx"))


def test_wrong_io_rejected(tmp_path: Path) -> None:
    """A model with other names and widths is refused, and the message says what differs."""
    onnx = pytest.importorskip("onnx")
    x = onnx.helper.make_tensor_value_info("state", onnx.TensorProto.FLOAT, ["batch", 4])
    y = onnx.helper.make_tensor_value_info("out", onnx.TensorProto.FLOAT, ["batch", 4])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Tanh", ["state"], ["out"])], "g", [x], [y])
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    with pytest.raises(PolicyError) as info:
        FlipPolicy.load(_save(model, tmp_path / "other.onnx"))
    message = str(info.value)
    assert "inputs ['state']" in message and "outputs ['out']" in message
    assert "flip.scaling_version" in message


def test_wrong_width_rejected(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    x = onnx.helper.make_tensor_value_info("obs", onnx.TensorProto.FLOAT, ["batch", 4])
    y = onnx.helper.make_tensor_value_info("action", onnx.TensorProto.FLOAT, ["batch", 4])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Tanh", ["obs"], ["action"])], "g", [x], [y])
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    with pytest.raises(PolicyError, match=r"expected tensor\(float\) \[batch, 3\]"):
        FlipPolicy.load(_save(model, tmp_path / "wide.onnx"))


def test_flip_action_scaling() -> None:
    assert fa.incline_deg(-1.0) == -3.0 and fa.incline_deg(1.0) == 3.0 and fa.incline_deg(0.0) == 0.0
    assert fa.shake_mm(1.0) == pytest.approx(1000 / 65)
    assert fa.shake_mm(-1.0) == 0.0 and fa.shake_mm(-0.9) == 0.0  # 0.77 mm: skipped
    assert fa.apply_incline(44.0, 3.0) == 44.0 and fa.apply_incline(1.0, -3.0) == 1.0
    assert fa.apply_incline(10.0, 3.0) == 13.0
    np.testing.assert_allclose(fa.observation(10.0, 45.0, 20.0), [5.0, 5 * math.pi / 4, 10.0], rtol=1e-6)
    assert fa.step_reward(15.5, 15.0, 0) == pytest.approx(0.5)
    assert fa.step_reward(10.0, 15.0, 12) == pytest.approx(-5.0 * 1.1**10)
    assert fa.is_done(14.5, 15.0, 1) and fa.is_done(16.5, 15.0, 1) and not fa.is_done(10.0, 15.0, 9)
    assert fa.is_done(10.0, 15.0, 10)


def _memory_model(tmp_path: Path, memory: str = fa.MEMORY_KIND, width: int = fa.MEMORY_INPUT_DIM) -> Path:
    """A hand-built actor with memory: a₁ = tanh(prev a₁ + 0.5), a₂ = tanh(prev w/2)."""
    onnx = pytest.importorskip("onnx")
    h = onnx.helper
    weights = np.zeros((width, 2), dtype=np.float32)
    if width == fa.MEMORY_INPUT_DIM:
        weights[6, 0] = 1.0  # previous a₁
        weights[3, 1] = 1.0  # previous w/2
    bias = np.array([0.5, 0.0], dtype=np.float32)
    graph = h.make_graph(
        [
            h.make_node("MatMul", ["obs", "W"], ["z"]),
            h.make_node("Add", ["z", "b"], ["zb"]),
            h.make_node("Tanh", ["zb"], ["action"]),
        ],
        "memory",
        [h.make_tensor_value_info("obs", onnx.TensorProto.FLOAT, ["batch", width])],
        [h.make_tensor_value_info("action", onnx.TensorProto.FLOAT, ["batch", 2])],
        [onnx.numpy_helper.from_array(weights, "W"), onnx.numpy_helper.from_array(bias, "b")],
    )
    model = h.make_model(graph, opset_imports=[h.make_opsetid("", 17)])
    meta = {**fa.SCALING_METADATA, "flip.memory": memory, "flip.model_version": "test"}
    meta |= {"flip.reference_obs": "[]", "flip.reference_action": "[]"}
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    return _save(model, tmp_path / "memory.onnx")


def test_actor_with_memory_sees_its_last_observation_and_action_until_reset(tmp_path: Path) -> None:
    policy = FlipPolicy.load(_memory_model(tmp_path))
    assert (policy.memory, policy.input_dim) == (fa.MEMORY_KIND, 8)
    first = policy.act(4.0, 10.0, 15.0)  # no history: a_{t−1} = no action, o_{t−1} = o_t
    assert first.raw == pytest.approx((math.tanh(0.5), math.tanh(2.0)), abs=1e-6)
    second = policy.act(0.0, 10.0, 15.0)  # remembers a₁ and w = 4 mg from the first step
    assert second.raw == pytest.approx((math.tanh(first.raw[0] + 0.5), math.tanh(2.0)), abs=1e-6)
    policy.reset()
    assert policy.act(0.0, 10.0, 15.0).raw == pytest.approx((math.tanh(0.5), 0.0), abs=1e-6)


def test_unknown_memory_kind_and_wrong_memory_width_are_refused(tmp_path: Path) -> None:
    with pytest.raises(PolicyError, match="flip.memory: unknown memory kind 'gru'"):
        FlipPolicy.load(_memory_model(tmp_path, memory="gru"))
    # An LSTM kind on a graph without state inputs and outputs cannot carry its state: refused.
    with pytest.raises(PolicyError, match=r"expected \['obs', 'h_in', 'c_in'\]"):
        FlipPolicy.load(_memory_model(tmp_path, memory="lstm", width=fa.OBS_DIM))
    with pytest.raises(PolicyError, match=r"expected tensor\(float\) \[batch, 8\]"):
        FlipPolicy.load(_memory_model(tmp_path, width=fa.OBS_DIM))
