"""The thesis's two-branch network (Fig. 2.4), sized for a < 1 MB ONNX file.

Map branch: conv 3×3×16, 2×2×32, 2×2×64, each ReLU + 2×2 max-pool. Action branch: two dense layers
of 64. Joined by two dense layers (128 units here, the thesis's 384 would make a 1.4 MB file), then
a mass head and an H′ head of three transposed convolutions (64, 32, 16), a bilinear resize to
14 × 48 and a 3×3 convolution to one channel. H′ is predicted as the input map plus a change (the
thesis predicts H′ outright; a residual makes "nothing moved" the starting point of training).
Units stay physical at the graph's edges: mm in, mg and mm out.
"""

from __future__ import annotations

import torch
from torch import nn

from powderbot.models.scoopmodel.features import ACTION_DIM, MAP_COLS, MAP_ROWS

MAP_SCALE_MM = 10.0
MASS_SCALE_MG = 50.0
HIDDEN = 128


class ScoopNet(nn.Module):
    def __init__(self, hidden: int = HIDDEN) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(1, 16, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 2, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Conv2d(32, 64, 2, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2),
        )
        with torch.no_grad():
            n_map = int(self.conv(torch.zeros(1, 1, MAP_ROWS, MAP_COLS)).numel())
        self.act = nn.Sequential(nn.Linear(ACTION_DIM, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU())
        self.joint = nn.Sequential(nn.Linear(n_map + 64, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mass = nn.Linear(hidden, 1)
        self.seed = nn.Linear(hidden, 64 * 1 * 6)
        self.deconv = nn.Sequential(
            nn.ConvTranspose2d(64, 32, 2, stride=2),
            nn.ReLU(),
            nn.ConvTranspose2d(32, 16, 2, stride=2),
            nn.ReLU(),
            nn.ConvTranspose2d(16, 16, 2, stride=2),
            nn.ReLU(),
        )
        self.out = nn.Conv2d(16, 1, 3, padding=1)

    def forward(self, height_map: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = height_map / MAP_SCALE_MM
        z = self.joint(torch.cat([self.conv(h).flatten(1), self.act(action)], dim=1))
        mass = torch.relu(self.mass(z)) * MASS_SCALE_MG
        d = self.deconv(self.seed(z).view(-1, 64, 1, 6))  # → (B, 16, 8, 48)
        d = nn.functional.interpolate(d, size=(MAP_ROWS, MAP_COLS), mode="bilinear", align_corners=False)
        after = height_map + self.out(d) * MAP_SCALE_MM
        return mass, after
