"""Fit the seven estimators and export them: ridge and summed ridge in closed form, the networks
with torch (minibatch 32, Adam, MSE on the final mass in the net's mass unit, learning rate halved
on a validation plateau, early stopping on the validation set and a wall-clock cap, as §3.4).
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from powderbot.models.audio import features as F
from powderbot.models.audio.runtime import HIDDEN_STATE, RidgeEstimator

MODELS = ("ridge", "sum_ridge", "cnn", "lstm", "gru", "sumfc", "sumgru")
RIDGE_LAMBDAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


@dataclass
class TrainConfig:
    max_epochs: int = 60
    patience: int = 10  # epochs without a better validation RMSE before stopping
    batch_size: int = 32
    lr: float = 3e-3
    lr_patience: int = 3  # epochs on a plateau before the learning rate is halved
    max_seconds: float = 300.0  # wall-clock cap per model (the shared two-core machine)
    seed: int = 0


@dataclass
class Fitted:
    """A trained estimator: `series(x)` is the mass estimate after every frame (N, T), mg."""

    name: str
    ridge: RidgeEstimator | None = None
    net: object | None = None
    epochs: int = 0
    seconds: float = 0.0
    history: list[float] = field(default_factory=list)

    def series(self, x: np.ndarray) -> np.ndarray:
        if self.ridge is not None:
            return np.stack([self.ridge.series(clip) for clip in x])
        import torch

        net = self.net
        assert isinstance(net, torch.nn.Module)
        net.eval()
        out = []
        with torch.no_grad():
            for i in range(0, len(x), 256):
                out.append(net(torch.from_numpy(np.ascontiguousarray(x[i : i + 256]))).numpy())
        return np.concatenate(out)

    def final(self, x: np.ndarray) -> np.ndarray:
        if self.ridge is not None:
            return self.ridge.predict(x)
        return self.series(x)[:, -1]


def fit_ridge(name: str, x: np.ndarray, y: np.ndarray, xv: np.ndarray, yv: np.ndarray) -> Fitted:
    """Ridge on the flattened spectrogram, or on band energy summed over time (`sum_ridge`)."""
    t0 = time.perf_counter()
    best: tuple[float, RidgeEstimator] | None = None
    for lam in RIDGE_LAMBDAS:
        est = RidgeEstimator.fit(x, y, lam, summed=name == "sum_ridge")
        err = float(np.sqrt(np.mean((est.predict(xv) - yv) ** 2)))
        if best is None or err < best[0]:
            best = (err, est)
    assert best is not None
    return Fitted(name, ridge=best[1], seconds=time.perf_counter() - t0, history=[best[0]])


def fit_net(name: str, x: np.ndarray, y: np.ndarray, xv: np.ndarray, yv: np.ndarray,
            config: TrainConfig | None = None) -> Fitted:
    """Minibatch Adam on the MSE of the final estimate; keep the epoch with the lowest validation RMSE."""
    import torch

    from powderbot.controller.research.training.audio import nets

    cfg = config or TrainConfig()
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    net = nets.build(name, x.shape[1], x.shape[2])
    net.set_scaling(x, y)
    unit = float(net.mass_scale_mg)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=cfg.lr_patience)
    xt, yt = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(y.astype(np.float32))
    rng = np.random.default_rng(cfg.seed)
    fitted = Fitted(name, net=net)
    best_err, best_state, since = float("inf"), copy.deepcopy(net.state_dict()), 0
    for _ in range(cfg.max_epochs):
        net.train()
        order = rng.permutation(len(x))
        for i in range(0, len(order), cfg.batch_size):
            idx = torch.from_numpy(order[i : i + cfg.batch_size])
            pred = net(xt[idx])[:, -1]
            loss = torch.mean(((pred - yt[idx]) / unit) ** 2)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
        err = float(np.sqrt(np.mean((fitted.final(xv) - yv) ** 2)))
        fitted.history.append(err)
        sched.step(err)
        if err < best_err - 1e-4:
            best_err, best_state, since = err, copy.deepcopy(net.state_dict()), 0
        else:
            since += 1
            if since >= cfg.patience:
                break
        if time.perf_counter() - t0 > cfg.max_seconds:
            break
    net.load_state_dict(best_state)
    fitted.epochs = len(fitted.history)
    fitted.seconds = time.perf_counter() - t0
    return fitted


def fit(name: str, x: np.ndarray, y: np.ndarray, xv: np.ndarray, yv: np.ndarray,
        config: TrainConfig | None = None) -> Fitted:
    if name in ("ridge", "sum_ridge"):
        return fit_ridge(name, x, y, xv, yv)
    return fit_net(name, x, y, xv, yv, config)


def export(fitted: Fitted, out_dir: Path, materials: list[str]) -> Path:
    """Write the estimator for the runtime: ridge as .npz, CNN as a whole-clip ONNX, the rest as a
    one-frame ONNX step with its state as inputs and outputs (`runtime.StreamingEstimator`)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"audio.model": fitted.name, "audio.n_bands": str(F.N_BANDS), "audio.frame_s": str(F.FRAME_S),
            "audio.sample_rate_hz": str(F.SAMPLE_RATE_HZ), "audio.materials": json.dumps(materials),
            "audio.db_offset": str(F.DB_OFFSET), "audio.db_scale": str(F.DB_SCALE)}
    if fitted.ridge is not None:
        path = out_dir / f"audio_{fitted.name}.npz"
        fitted.ridge.save(path)
        return path
    import onnx
    import torch

    from powderbot.controller.research.training.audio import nets

    net = fitted.net
    assert isinstance(net, nets.Scaled)
    net.eval()
    meta["audio.mass_scale_mg"] = repr(float(net.mass_scale_mg))
    meta["audio.epochs"] = str(fitted.epochs)
    if fitted.history:
        meta["audio.validation_rmse_mg"] = f"{min(fitted.history):.3f}"
    path = out_dir / f"audio_{fitted.name}.onnx"
    if fitted.name == "cnn":
        dummy = torch.zeros(1, 100, F.N_BANDS)
        torch.onnx.export(net, (dummy,), str(path), input_names=["spectrogram"], output_names=["mass_mg"],
                          dynamo=False, opset_version=17)
    else:
        step = nets.StepModel(net, fitted.name)
        args = (torch.zeros(1, F.N_BANDS), torch.zeros(1, HIDDEN_STATE), torch.zeros(1, HIDDEN_STATE), torch.zeros(1))
        torch.onnx.export(step, args, str(path), input_names=["frame", "h", "c", "total"],
                          output_names=["mass_mg", "h_out", "c_out", "total_out"], dynamo=False, opset_version=17)
    model = onnx.load(str(path))
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    return path
