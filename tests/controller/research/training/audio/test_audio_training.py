"""A tiny estimator trains with torch and its ONNX step model streams the same numbers (needs `train`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training needs the `train` extra (torch); CI installs only `test`")
pytest.importorskip("onnx", reason="export needs onnx")

from powderbot.controller.research.training.audio.train import TrainConfig, export, fit  # noqa: E402
from powderbot.models.audio.runtime import StreamingEstimator  # noqa: E402


def _data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Loudness bursts whose total energy is the label: learnable, as a flow heard over time."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0.8, 0.05, size=(n, 20, 32)).astype(np.float32)
    y = np.zeros(n, np.float32)
    for i in range(n):
        frames = rng.integers(0, 20, size=rng.integers(0, 6))
        x[i, frames] += 1.5
        y[i] = 4.0 * len(np.unique(frames))
    return x, y


@pytest.mark.parametrize("name", ["sumgru", "gru", "lstm", "sumfc"])
def test_tiny_model_trains_and_onnx_stream_matches_torch(name: str, tmp_path: Path) -> None:
    x, y = _data(256, 0)
    xv, yv = _data(64, 1)
    f = fit(name, x, y, xv, yv, TrainConfig(max_epochs=25, patience=25, lr=1e-2))
    base = float(np.sqrt(np.mean((yv - y.mean()) ** 2)))
    assert f.history[-1] < 0.6 * base, f"{name} did not learn: {f.history}"
    path = export(f, tmp_path, ["synthetic"])
    stream = StreamingEstimator(path).series(xv[3])
    np.testing.assert_allclose(stream, f.series(xv[3:4])[0], rtol=1e-4, atol=1e-3)
