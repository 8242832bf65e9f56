"""The shipped FLIP policy as the controller sees it: onnxruntime only, no torch."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

if TYPE_CHECKING:  # onnx is only in the test and train extras
    import onnx

from powderbot.models import flip_actions as fa
from powderbot.models.policy import FlipPolicy, PolicyError, shipped_model_path

# A plausible episode: 100 mg on the spoon, a free-flowing powder, the authors' default profile.
CONTEXT = fa.DispenseContext(100.0, 35.0, 1.2, 300.0, 0.25)


@pytest.fixture(scope="module")
def policy() -> FlipPolicy:
    p = FlipPolicy.load()
    p.reset(CONTEXT)
    return p


def context_of(row: np.ndarray) -> tuple[float, float, float, fa.DispenseContext]:
    """The reading, pitch, goal and context an observation row was scaled from (start 0)."""
    w = float(row[0]) / fa.MASS_OBS_SCALE
    context = fa.DispenseContext(
        load_mg=w + float(row[3]) / fa.LOAD_OBS_SCALE,
        angle_of_repose_deg=fa.AOR_OBS_CENTRE_DEG + float(row[4]) * fa.AOR_OBS_SPAN_DEG,
        bulk_density_g_per_cm3=float(row[5]),
        particle_size_um=10.0 ** (float(row[6]) + fa.SIZE_OBS_LOG10_CENTRE),
        velocity=float(row[7]) * fa.VELOCITY_OBS_REFERENCE,
    )
    return w, math.degrees(float(row[1]) / fa.PITCH_OBS_SCALE), float(row[2]) / fa.MASS_OBS_SCALE, context


def test_runtime_does_not_import_torch() -> None:
    code = (
        "import sys; from powderbot.models.policy import FlipPolicy; "
        "from powderbot.models.flip_actions import DispenseContext; p = FlipPolicy.load(); "
        "p.reset(DispenseContext(100.0, 35.0, 1.2, 300.0, 0.25)); p.act(0.0, 10.0, 15.0); "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_shipped_model_has_documented_signature(policy: FlipPolicy) -> None:
    (inp,) = policy.session.get_inputs()
    (out,) = policy.session.get_outputs()
    assert (inp.name, inp.type, inp.shape[1]) == ("obs", "tensor(float)", fa.OBS_DIM) and fa.OBS_DIM == 8
    assert (out.name, out.type, out.shape[1]) == ("action", "tensor(float)", 2)
    assert isinstance(inp.shape[0], str)  # dynamic batch
    for key in ("flip.training_config", "flip.training_command", "flip.model_version"):
        assert policy.metadata[key]
    for key, value in fa.SCALING_METADATA.items():
        assert policy.metadata[key] == value


def test_onnx_matches_torch_reference(policy: FlipPolicy) -> None:
    obs, expected = policy.reference()
    assert obs.shape[1] == fa.OBS_DIM and len(obs) >= 5
    np.testing.assert_allclose(policy.raw_actions(obs), expected, atol=1e-5)
    # act() in physical units, from the reading, pitch, goal and context, agrees with the batch path.
    for row, a in zip(obs, expected, strict=True):
        w, pitch, goal, context = context_of(row)
        np.testing.assert_allclose(fa.observation(w, pitch, goal, context), row, rtol=1e-5, atol=1e-5)
        policy.reset(context)
        action = policy.act(w, pitch, goal)
        np.testing.assert_allclose(action.raw, a, atol=1e-5)
        assert action.incline_deg == pytest.approx(fa.incline_deg(a[0]), abs=1e-3)
        assert action.shake_mm == pytest.approx(fa.shake_mm(a[1]), abs=1e-3)
    policy.reset(CONTEXT)


def test_act_without_a_context_is_refused() -> None:
    """With no load or powder the policy would act on an observation it never trained on."""
    bare = FlipPolicy.load()
    with pytest.raises(PolicyError, match="no dispensing context"):
        bare.act(0.0, 10.0, 15.0)
    bare.reset(CONTEXT)
    bare.act(0.0, 10.0, 15.0)
    bare.reset()  # a reset without one forgets the last episode's context
    with pytest.raises(PolicyError, match="no dispensing context"):
        bare.act(0.0, 10.0, 15.0)


def test_the_action_depends_on_the_context(policy: FlipPolicy) -> None:
    """Load and powder reach the network: the same reading, pitch and goal with another context act otherwise."""
    light = fa.DispenseContext(30.0, 48.0, 0.5, 40.0, 0.1)
    heavy = fa.DispenseContext(250.0, 32.0, 1.5, 500.0, 0.5)
    rows = np.stack([fa.observation(0.0, 20.0, 15.0, c) for c in (light, heavy)])
    raw = policy.raw_actions(rows)
    assert not np.allclose(raw[0], raw[1], atol=1e-4)
    for c, expected in zip((light, heavy), raw, strict=True):
        policy.reset(c)
        np.testing.assert_allclose(policy.act(0.0, 20.0, 15.0).raw, expected, atol=1e-5)
    policy.reset(CONTEXT)


def test_actions_bounded_in_physical_units(policy: FlipPolicy) -> None:
    rng = np.random.default_rng(0)
    states = rng.uniform([0, 0, 5, 15, 30, 0.4, 10, 0.05], [30, 45, 50, 300, 50, 2.2, 800, 0.5], (200, 8))
    obs = np.stack([fa.observation(w, p, g, fa.DispenseContext(*c)) for w, p, g, *c in states])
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
    with pytest.raises(PolicyError, match="must have 8 values"):
        policy.raw_actions(np.zeros((1, 3), dtype=np.float32))  # the authors' observation: refused
    with pytest.raises(PolicyError, match="batch"):
        policy.raw_actions(np.zeros(8, dtype=np.float32))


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


def _save(model: onnx.ModelProto, path: Path) -> Path:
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
    with pytest.raises(PolicyError, match=r"expected tensor\(float\) \[batch, 8\]"):
        FlipPolicy.load(_save(model, tmp_path / "wide.onnx"))


def test_flip_action_scaling() -> None:
    assert fa.incline_deg(-1.0) == -3.0 and fa.incline_deg(1.0) == 3.0 and fa.incline_deg(0.0) == 0.0
    assert fa.shake_mm(1.0) == pytest.approx(1000 / 65)
    assert fa.shake_mm(-1.0) == 0.0 and fa.shake_mm(-0.9) == 0.0  # 0.77 mm: skipped
    assert fa.apply_incline(44.0, 3.0) == 44.0 and fa.apply_incline(1.0, -3.0) == 1.0
    assert fa.apply_incline(10.0, 3.0) == 13.0
    np.testing.assert_allclose(fa.observation(10.0, 45.0, 20.0, CONTEXT)[:3], [5.0, 5 * math.pi / 4, 10.0], rtol=1e-6)
    assert fa.step_reward(15.5, 15.0, 0) == pytest.approx(0.5)
    assert fa.step_reward(10.0, 15.0, 12) == pytest.approx(-5.0 * 1.1**10)
    assert fa.is_done(14.5, 15.0, 1) and fa.is_done(16.5, 15.0, 1) and not fa.is_done(10.0, 15.0, 9)
    assert fa.is_done(10.0, 15.0, 10)


def _memory_model(tmp_path: Path, memory: str = fa.MEMORY_KIND, width: int = fa.MEMORY_INPUT_DIM) -> Path:
    """A hand-built actor with memory: a₁ = tanh(prev a₁ + 0.5), a₂ = tanh(prev w/2)."""
    d = fa.OBS_DIM
    onnx = pytest.importorskip("onnx")
    h = onnx.helper
    weights = np.zeros((width, 2), dtype=np.float32)
    if width == fa.MEMORY_INPUT_DIM:
        weights[2 * d, 0] = 1.0  # previous a₁
        weights[d, 1] = 1.0  # previous w/2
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
    assert (policy.memory, policy.input_dim) == (fa.MEMORY_KIND, 18)
    policy.reset(CONTEXT)
    first = policy.act(4.0, 10.0, 15.0)  # no history: a_{t−1} = no action, o_{t−1} = o_t
    assert first.raw == pytest.approx((math.tanh(0.5), math.tanh(2.0)), abs=1e-6)
    second = policy.act(0.0, 10.0, 15.0)  # remembers a₁ and w = 4 mg from the first step
    assert second.raw == pytest.approx((math.tanh(first.raw[0] + 0.5), math.tanh(2.0)), abs=1e-6)
    policy.reset(CONTEXT)
    assert policy.act(0.0, 10.0, 15.0).raw == pytest.approx((math.tanh(0.5), 0.0), abs=1e-6)


def test_unknown_memory_kind_and_wrong_memory_width_are_refused(tmp_path: Path) -> None:
    with pytest.raises(PolicyError, match="flip.memory: unknown memory kind 'gru'"):
        FlipPolicy.load(_memory_model(tmp_path, memory="gru"))
    # An LSTM kind on a graph without state inputs and outputs cannot carry its state: refused.
    with pytest.raises(PolicyError, match=r"expected \['obs', 'h_in', 'c_in'\]"):
        FlipPolicy.load(_memory_model(tmp_path, memory="lstm", width=fa.OBS_DIM))
    with pytest.raises(PolicyError, match=r"expected tensor\(float\) \[batch, 18\]"):
        FlipPolicy.load(_memory_model(tmp_path, width=fa.OBS_DIM))


def test_the_scripted_policy_takes_a_context_and_ignores_it() -> None:
    """The baseline has the same interface: the controller resets every policy with its context."""
    from powderbot.controller.policies import ScriptedPolicy

    scripted = ScriptedPolicy()
    scripted.reset()
    a = scripted.act(3.0, 12.0, 15.0)
    scripted.reset(CONTEXT)
    assert scripted.act(3.0, 12.0, 15.0) == a
    scripted.reset(fa.DispenseContext(10.0, 50.0, 0.5, 50.0, 0.1))
    assert scripted.act(3.0, 12.0, 15.0) == a
