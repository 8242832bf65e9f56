"""Train the scoop net on simulated-bed data and export it to ONNX (`powderbot scoopmodel train`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from powderbot.controller.research.training.scoopmodel.data import ScoopDataset

if TYPE_CHECKING:  # torch is the optional `train` extra
    from powderbot.controller.research.training.scoopmodel.net import ScoopNet

H_WEIGHT = 1.0  # the H′ loss is in (mm / MAP_SCALE)², the mass loss in (mg / MASS_SCALE)²: both order one


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 60
    batch: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-5
    val_fraction: float = 0.15  # early stopping on this held-out share of the training set
    seed: int = 0


def train(data: ScoopDataset, config: TrainConfig = TrainConfig()) -> ScoopNet:
    """Adam on MSE of mass and H′; keeps the weights with the lowest validation loss."""
    import torch

    from powderbot.controller.research.training.scoopmodel.net import MAP_SCALE_MM, MASS_SCALE_MG, ScoopNet

    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    idx = rng.permutation(len(data))
    n_val = max(1, int(len(idx) * config.val_fraction))
    val, tr = idx[:n_val], idx[n_val:]

    def tensors(ix: np.ndarray) -> tuple[torch.Tensor, ...]:
        return (
            torch.from_numpy(data.maps[ix]).unsqueeze(1),
            torch.from_numpy(data.features[ix]),
            torch.from_numpy(data.mass_mg[ix].astype(np.float32)).unsqueeze(1),
            torch.from_numpy(data.after[ix]).unsqueeze(1),
        )

    tm, ta, tmass, tafter = tensors(tr)
    vm, va, vmass, vafter = tensors(val)
    net = ScoopNet()
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.epochs)

    def loss_of(m: torch.Tensor, a: torch.Tensor, y: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        pm, ph = net(m, a)
        mass_loss = ((pm - y) / MASS_SCALE_MG).pow(2).mean()
        loss: torch.Tensor = mass_loss + H_WEIGHT * ((ph - h) / MAP_SCALE_MM).pow(2).mean()
        return loss

    best, best_state = float("inf"), None
    for _ in range(config.epochs):
        net.train()
        perm = torch.randperm(len(tr))
        for s in range(0, len(tr), config.batch):
            b = perm[s : s + config.batch]
            opt.zero_grad()
            loss_of(tm[b], ta[b], tmass[b], tafter[b]).backward()
            opt.step()
        sched.step()
        net.eval()
        with torch.no_grad():
            v = float(loss_of(vm, va, vmass, vafter))
        if v < best:
            best, best_state = v, {k: t.clone() for k, t in net.state_dict().items()}
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    return net


def export_onnx(net: ScoopNet, path: Path) -> Path:
    """Write the net as ONNX with the runtime's input and output names and a dynamic batch."""
    import torch

    from powderbot.models.scoopmodel.features import ACTION_DIM, MAP_COLS, MAP_ROWS
    from powderbot.models.scoopmodel.runtime import INPUTS, OUTPUTS

    path.parent.mkdir(parents=True, exist_ok=True)
    net.eval()
    torch.onnx.export(
        net,
        (torch.zeros(2, 1, MAP_ROWS, MAP_COLS), torch.zeros(2, ACTION_DIM)),
        str(path),
        input_names=list(INPUTS),
        output_names=list(OUTPUTS),
        dynamic_axes={n: {0: "batch"} for n in (*INPUTS, *OUTPUTS)},
        opset_version=17,
        dynamo=False,
    )
    return path
