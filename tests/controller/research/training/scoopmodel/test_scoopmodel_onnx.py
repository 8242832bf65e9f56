"""The exported scoop net answers as torch does (needs the `train` extra; skipped without torch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is the optional `train` extra; runtime tests run without it")


def test_onnx_export_matches_torch(tmp_path: Path) -> None:
    from powderbot.controller.research.training.scoopmodel.net import ScoopNet
    from powderbot.controller.research.training.scoopmodel.train import export_onnx
    from powderbot.models.scoopmodel.features import ACTION_DIM, MAP_COLS, MAP_ROWS
    from powderbot.models.scoopmodel.runtime import ScoopModel

    torch.manual_seed(0)
    net = ScoopNet()
    with torch.no_grad():
        net.mass.bias.fill_(0.5)  # keep the ReLU'd mass head positive so the comparison means something
    path = export_onnx(net, tmp_path / "scoop.onnx")
    assert path.stat().st_size < 1_000_000
    rng = np.random.default_rng(0)
    maps = rng.normal(-3.0, 2.0, size=(5, MAP_ROWS, MAP_COLS)).astype(np.float32)
    feats = rng.normal(0.0, 1.0, size=(5, ACTION_DIM)).astype(np.float32)
    mass, after = ScoopModel(path).predict(maps, feats)
    with torch.no_grad():
        tm, ta = net(torch.from_numpy(maps).unsqueeze(1), torch.from_numpy(feats))
    assert mass.shape == (5,) and after.shape == (5, MAP_ROWS, MAP_COLS)
    assert (tm.numpy().reshape(-1) > 0).any()
    np.testing.assert_allclose(mass, tm.numpy().reshape(-1), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(after, ta.numpy()[:, 0], rtol=1e-4, atol=1e-4)
