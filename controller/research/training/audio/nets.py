"""The thesis's seven estimators (Clarke 2019, §3.3.3–3.3.6), sized for a CPU and a small data set.

Input: a spectrogram (batch, time, bands) in `features.network_input` scaling; output: the mass
estimate in mg after every frame (batch, time), so every model can be judged in real time, but
trained only on the final mass (weak supervision, as the thesis). Widths are the thesis's 512
scaled down to `HIDDEN` = 64: the data set is 2–3 k clips like the thesis's per-material sets, and
the shared two-core machine trains each in a few minutes. Every net standardises its input bands
and works in a mass unit set from the training set (`Scaled`; the thesis named normalisation as
future work, §3.4.3). The two ridge baselines are closed form (`models/audio/runtime.py`), not torch.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as TF

HIDDEN = 64
NEURAL = ("cnn", "lstm", "gru", "sumfc", "sumgru")
# Initial bias of the summing models' increment unit: softplus(−4) ≈ 0.018 target units per frame,
# small (a silent clip starts near 1.8 units over 100 frames and learns to go lower) but with a
# live gradient everywhere, unlike a ReLU that can die at initialisation (what collapsed the
# first SumGRU to a zero output).
INCREMENT_BIAS_INIT = -4.0
# Gate bias that makes a fresh recurrent cell remember: the GRU's update gate z (h' = (1−z)·n + z·h)
# and the LSTM's forget gate start near σ(3) ≈ 0.95, a memory of ~20 frames instead of ~2. With
# PyTorch's zero-mean default the plain GRU/LSTM trained on the final mass only never got a
# gradient back to the flow frames 1–3 s earlier and sat at the mean (validation RMSE ≈ the
# masses' SD). Cf. Jozefowicz et al. 2015 (forget-gate bias), Tallec & Ollivier 2018 (chrono init).
MEMORY_GATE_BIAS = 3.0


def remember_by_default(rnn: nn.Module) -> None:
    """Set the memory gate's bias (second quarter/third of the LSTM/GRU biases) to MEMORY_GATE_BIAS."""
    h = HIDDEN
    with torch.no_grad():
        for name, param in rnn.named_parameters():
            if name.startswith("bias_"):
                param[h : 2 * h] = MEMORY_GATE_BIAS / 2  # bias_ih + bias_hh: the gate sees their sum


class Scaled(nn.Module):
    """Fixed per-band input standardisation and output mass scale, set from the training set.

    Both are buffers, so they travel inside the ONNX graph: the runtime feeds the plain
    `features.network_input` frames and reads milligrams.
    """

    in_mean: torch.Tensor  # registered buffers (typed here: nn.Module's __getattr__ is untyped)
    in_std: torch.Tensor
    mass_scale_mg: torch.Tensor

    def __init__(self, n_bands: int) -> None:
        super().__init__()
        self.register_buffer("in_mean", torch.zeros(n_bands))
        self.register_buffer("in_std", torch.ones(n_bands))
        self.register_buffer("mass_scale_mg", torch.tensor(10.0))

    def set_scaling(self, x: np.ndarray, y: np.ndarray) -> None:
        """Band mean/std over all training frames; the mass unit is the RMS of the training masses."""
        frames = x.reshape(-1, x.shape[-1]).astype(np.float64)
        self.in_mean.copy_(torch.from_numpy(frames.mean(axis=0)).float())
        self.in_std.copy_(torch.from_numpy(np.maximum(frames.std(axis=0), 1e-3)).float())
        self.mass_scale_mg.fill_(float(max(np.sqrt(np.mean(np.square(y))), 1e-3)))

    def norm(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.in_mean) / self.in_std


class CNN(Scaled):
    """Conv 3×3×8, 4×4×16, 4×4×32 with ReLU and 2×2 max-pool, two FC layers with dropout, linear."""

    def __init__(self, n_frames: int, n_bands: int) -> None:
        super().__init__(n_bands)
        self.features = nn.Sequential(
            nn.Conv2d(1, 8, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(8, 16, 4, padding="same"), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 4, padding="same"), nn.ReLU(), nn.MaxPool2d(2),
        )
        flat = 32 * (n_frames // 8) * (n_bands // 8)
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(flat, HIDDEN), nn.ReLU(), nn.Dropout(0.3),
            nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Dropout(0.3), nn.Linear(HIDDEN, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """A CNN sees the whole clip; its 'series' is its final estimate repeated."""
        out = self.head(self.features(self.norm(x)[:, None]))  # (B, 1)
        series: torch.Tensor = (out * self.mass_scale_mg).expand(-1, x.shape[1])
        return series


class Recurrent(Scaled):
    """LSTM or GRU of HIDDEN units → FC HIDDEN with ReLU → linear; dropout on both outputs."""

    def __init__(self, n_bands: int, cell: str) -> None:
        super().__init__(n_bands)
        self.cell = cell
        self.rnn: nn.Module = (nn.LSTM if cell == "lstm" else nn.GRU)(n_bands, HIDDEN, batch_first=True)
        remember_by_default(self.rnn)
        self.head = nn.Sequential(nn.Dropout(0.1), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Dropout(0.1),
                                  nn.Linear(HIDDEN, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, _ = self.rnn(self.norm(x))
        out: torch.Tensor = self.head(h)[..., 0] * self.mass_scale_mg
        return out


class SumFC(Scaled):
    """Per frame FC HIDDEN, FC HIDDEN (ReLU), one softplus unit: a non-negative mass per frame, summed.

    The thesis used ReLU on the last unit too; softplus keeps a gradient on silent frames.
    """

    def __init__(self, n_bands: int) -> None:
        super().__init__(n_bands)
        self.net = nn.Sequential(nn.Linear(n_bands, HIDDEN), nn.ReLU(), nn.Dropout(0.1),
                                 nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Dropout(0.1),
                                 nn.Linear(HIDDEN, 1))
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.constant_(last.bias, INCREMENT_BIAS_INIT)

    def increment(self, x: torch.Tensor) -> torch.Tensor:
        """Mass (mg) landed in each frame, ≥ 0: (B, T, bands) → (B, T)."""
        return TF.softplus(self.net(self.norm(x))[..., 0]) * self.mass_scale_mg

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cumsum(self.increment(x), dim=1)


class SumGRU(Scaled):
    """GRU of HIDDEN units → one softplus unit per frame (non-negative flow), summed over time."""

    def __init__(self, n_bands: int) -> None:
        super().__init__(n_bands)
        self.rnn = nn.GRU(n_bands, HIDDEN, batch_first=True)
        remember_by_default(self.rnn)
        self.flow = nn.Linear(HIDDEN, 1)
        nn.init.constant_(self.flow.bias, INCREMENT_BIAS_INIT)

    def increment(self, out: torch.Tensor) -> torch.Tensor:
        return TF.softplus(self.flow(out)[..., 0]) * self.mass_scale_mg

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, _ = self.rnn(self.norm(x))
        return torch.cumsum(self.increment(h), dim=1)


def build(name: str, n_frames: int, n_bands: int) -> Scaled:
    if name == "cnn":
        return CNN(n_frames, n_bands)
    if name in ("lstm", "gru"):
        return Recurrent(n_bands, name)
    if name == "sumfc":
        return SumFC(n_bands)
    if name == "sumgru":
        return SumGRU(n_bands)
    raise ValueError(f"unknown model {name!r}")


class StepModel(nn.Module):
    """One frame of a streaming model, for ONNX: (frame, state…) → (mass_mg, state…).

    The state is the recurrent state plus, for the summing models, the running sum; onnxruntime
    carries it from frame to frame (`models/audio/runtime.py`).
    """

    def __init__(self, net: nn.Module, name: str) -> None:
        super().__init__()
        self.net, self.name = net, name

    def forward(self, frame: torch.Tensor, h: torch.Tensor, c: torch.Tensor,
                total: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = frame[:, None, :]
        net: Any = self.net
        if self.name == "sumfc":
            total = total + net.increment(x)[:, 0]
            return total, h, c, total
        xn = net.norm(x)
        if self.name == "lstm":
            out, (h2, c2) = net.rnn(xn, (h[None], c[None]))
            return net.head(out)[:, 0, 0] * net.mass_scale_mg, h2[0], c2[0], total
        out, h2 = net.rnn(xn, h[None])
        if self.name == "gru":
            return net.head(out)[:, 0, 0] * net.mass_scale_mg, h2[0], c, total
        total = total + net.increment(out)[:, 0]
        return total, h2[0], c, total
