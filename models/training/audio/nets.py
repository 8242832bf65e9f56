"""The thesis's seven estimators (Clarke 2019, §3.3.3–3.3.6), sized for a CPU and a small data set.

Input: a spectrogram (batch, time, bands) in `features.network_input` scaling; output: the mass
estimate in mg after every frame (batch, time), so every model can be judged in real time, but
trained only on the final mass (weak supervision, as the thesis). Widths are the thesis's 512
scaled down to `HIDDEN` = 64: the data set is 2–3 k clips like the thesis's per-material sets, and
the shared two-core machine trains each in under a minute. The two ridge baselines are closed
form (`ridge.py`), not torch.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

HIDDEN = 64
MASS_SCALE_MG = 10.0  # the networks work in units of 10 mg (outputs of order 1)
NEURAL = ("cnn", "lstm", "gru", "sumfc", "sumgru")


class CNN(nn.Module):
    """Conv 3×3×8, 4×4×16, 4×4×32 with ReLU and 2×2 max-pool, two FC layers with dropout, linear."""

    def __init__(self, n_frames: int, n_bands: int) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(1, 8, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(8, 16, 4, padding="same"), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 4, padding="same"), nn.ReLU(), nn.MaxPool2d(2),
        )
        flat = 32 * (n_frames // 8) * (n_bands // 8)
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(flat, HIDDEN), nn.ReLU(), nn.Dropout(0.5),
            nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Dropout(0.5), nn.Linear(HIDDEN, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """A CNN sees the whole clip; its 'series' is its final estimate repeated."""
        out = self.head(self.features(x[:, None]))  # (B, 1)
        return (out * MASS_SCALE_MG).expand(-1, x.shape[1])


class Recurrent(nn.Module):
    """LSTM or GRU of HIDDEN units → FC HIDDEN with ReLU → linear; dropout on both outputs."""

    def __init__(self, n_bands: int, cell: str) -> None:
        super().__init__()
        self.cell = cell
        self.rnn: nn.Module = (nn.LSTM if cell == "lstm" else nn.GRU)(n_bands, HIDDEN, batch_first=True)
        self.head = nn.Sequential(nn.Dropout(0.2), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Dropout(0.2),
                                  nn.Linear(HIDDEN, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, _ = self.rnn(x)
        return self.head(h)[..., 0] * MASS_SCALE_MG


class SumFC(nn.Module):
    """Per frame FC HIDDEN, FC HIDDEN, 1 unit, all ReLU: a non-negative mass per frame, summed."""

    def __init__(self, n_bands: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_bands, HIDDEN), nn.ReLU(), nn.Dropout(0.2),
                                 nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Dropout(0.2),
                                 nn.Linear(HIDDEN, 1), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cumsum(self.net(x)[..., 0], dim=1) * (MASS_SCALE_MG / 10.0)


class SumGRU(nn.Module):
    """GRU of HIDDEN units → one ReLU unit per frame (non-negative flow), summed over time."""

    def __init__(self, n_bands: int) -> None:
        super().__init__()
        self.rnn = nn.GRU(n_bands, HIDDEN, batch_first=True)
        self.flow = nn.Sequential(nn.Linear(HIDDEN, 1), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, _ = self.rnn(x)
        return torch.cumsum(self.flow(h)[..., 0], dim=1) * (MASS_SCALE_MG / 10.0)


def build(name: str, n_frames: int, n_bands: int) -> nn.Module:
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
            step = net.net(x)[:, 0, 0] * (MASS_SCALE_MG / 10.0)
            total = total + step
            return total, h, c, total
        if self.name == "lstm":
            out, (h2, c2) = net.rnn(x, (h[None], c[None]))
            return net.head(out)[:, 0, 0] * MASS_SCALE_MG, h2[0], c2[0], total
        out, h2 = net.rnn(x, h[None])
        if self.name == "gru":
            return net.head(out)[:, 0, 0] * MASS_SCALE_MG, h2[0], c, total
        total = total + net.flow(out)[:, 0, 0] * (MASS_SCALE_MG / 10.0)
        return total, h2[0], c, total
