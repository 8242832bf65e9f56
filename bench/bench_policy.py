"""Single-step latency of the FLIP policy: onnxruntime (what the controller runs) against torch.

Run as `python bench/bench_policy.py [--steps N] [--model FILE]`. The target is p50 ≤ 100 µs per
`FlipPolicy.act` on one thread. The torch comparison rebuilds the same MLP from the ONNX weights
(checked equal first) and runs only when torch and onnx are importable.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from powderbot.models import flip_actions as fa
from powderbot.models.policy import FlipPolicy, shipped_model_path

# The benchmarked state: 7.3 mg of a 15 mg dose poured from a 120 mg salt-like load at the fast profile.
CONTEXT = fa.DispenseContext(120.0, 34.0, 1.2, 300.0, 0.4)


def percentiles_us(fn: Callable[[], object], steps: int) -> tuple[float, float]:
    for _ in range(min(200, steps)):
        fn()
    times = np.empty(steps)
    for i in range(steps):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    p50, p99 = np.percentile(times, [50, 99]) * 1e6
    return float(p50), float(p99)


def torch_actor_from_onnx(path: Path):
    """The exported MLP (Gemm + ReLU, tanh head) as a torch module, or None without torch/onnx."""
    try:
        import onnx
        import torch
        from onnx import numpy_helper
    except ImportError:
        return None
    model = onnx.load(str(path))
    weights = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    layers: list[torch.nn.Module] = []
    for node in model.graph.node:
        if node.op_type == "Gemm":
            w, b = weights[node.input[1]], weights[node.input[2]]
            trans_b = any(a.name == "transB" and a.i == 1 for a in node.attribute)
            w = w if trans_b else w.T
            linear = torch.nn.Linear(w.shape[1], w.shape[0])
            linear.weight.data = torch.from_numpy(w.copy())
            linear.bias.data = torch.from_numpy(b.copy())
            layers.append(linear)
        elif node.op_type == "Relu":
            layers.append(torch.nn.ReLU())
        elif node.op_type == "Tanh":
            layers.append(torch.nn.Tanh())
        else:
            return None  # not the plain MLP this rebuild understands
    torch.set_num_threads(1)
    return torch.nn.Sequential(*layers).eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--model", type=Path, default=None)
    args = parser.parse_args()
    path = args.model or shipped_model_path()
    policy = FlipPolicy.load(path)
    policy.reset(CONTEXT)
    ort_p50, ort_p99 = percentiles_us(lambda: policy.act(7.3, 19.0, 15.0), args.steps)
    print(f"onnxruntime FlipPolicy.act: p50 {ort_p50:.1f} µs  p99 {ort_p99:.1f} µs  ({args.steps} steps)")
    actor = torch_actor_from_onnx(path)
    if actor is None:
        print("torch (or onnx) not importable, or not a plain MLP: no torch comparison")
        return
    import torch

    obs = fa.observation(7.3, 19.0, 15.0, CONTEXT)[None, :]
    x = torch.from_numpy(obs)
    with torch.no_grad():
        ref = actor(x).numpy()
    np.testing.assert_allclose(ref, policy.raw_actions(obs), atol=1e-5)

    def torch_step() -> tuple[float, float]:
        with torch.inference_mode():
            a = actor(torch.from_numpy(fa.observation(7.3, 19.0, 15.0, CONTEXT)[None, :]))[0]
        return fa.incline_deg(float(a[0])), fa.shake_mm(float(a[1]))

    t_p50, t_p99 = percentiles_us(torch_step, args.steps)
    print(f"torch (1 thread) same actor: p50 {t_p50:.1f} µs  p99 {t_p99:.1f} µs")
    print(f"ratio torch/onnxruntime: p50 {t_p50 / ort_p50:.1f}×  p99 {t_p99 / ort_p99:.1f}×")


if __name__ == "__main__":
    main()
