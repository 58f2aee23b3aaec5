"""The multi-task CNN of the paper (§3.2, Fig. 2(j)): a shared convolutional trunk with
ReLU after every convolution, a direction head (softmax over up/down/left/right, Eq. 2)
and a regression head for the three moving markers relative to the reference (Eq. 4),
in 3-D so that diagonal bends are represented. Loss: Eq. 5.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from .directions import DIRECTIONS

N_MARKERS = 3


@dataclass(frozen=True)
class NetConfig:
    """Shape of the network."""

    in_channels: int = 3  # 3 for method A, 1 for method B
    input_hw: tuple[int, int] = (115, 224)  # paper §3.1 (4)
    channels: tuple[int, ...] = (16, 32, 64, 64, 96)
    hidden: int = 256

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


class BendingNet(nn.Module):
    """(N, C, 115, 224) float in [0, 1] -> (direction logits (N, 4), markers (N, 3, 3) in units of l)."""

    def __init__(self, config: NetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or NetConfig()
        layers: list[nn.Module] = []
        c_in = cfg.in_channels
        for i, c in enumerate(cfg.channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, kernel_size=k, stride=2, padding=k // 2), nn.ReLU(inplace=True)]
            c_in = c
        self.trunk = nn.Sequential(*layers)
        with torch.no_grad():
            n_flat = self.trunk(torch.zeros(1, cfg.in_channels, *cfg.input_hw)).numel()
        self.shared = nn.Sequential(nn.Flatten(), nn.Linear(n_flat, cfg.hidden), nn.ReLU(inplace=True))
        self.direction_head = nn.Linear(cfg.hidden, len(DIRECTIONS))
        self.marker_head = nn.Linear(cfg.hidden, N_MARKERS * 3)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.shared(self.trunk(x))
        return self.direction_head(h), self.marker_head(h).view(-1, N_MARKERS, 3)


@dataclass(frozen=True)
class LossWeights:
    """Eq. 5: L = sum_i beta_i L_ri + lambda L_c.

    `beta` is ordered like the markers here, base to tip (40, 70, 100 mm). The paper
    numbers its dots from the tip (its first dot has "the maximum bending range"), so
    its beta = (10, 5, 3) is (3, 5, 10) in this order: the tip weighs most.
    """

    beta: tuple[float, float, float] = (3.0, 5.0, 10.0)
    lam: float = 1.0

    def __post_init__(self) -> None:
        if len(self.beta) != N_MARKERS or any(b < 0 for b in self.beta) or self.lam < 0:
            raise ValueError(f"loss weights must be three beta >= 0 and lambda >= 0, got {self.beta!r}, {self.lam!r}")


def multitask_loss(
    logits: torch.Tensor,
    markers: torch.Tensor,
    direction_target: torch.Tensor,
    marker_target: torch.Tensor,
    weights: LossWeights,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Eq. 5 averaged over the batch. Samples with direction -1 (no defined direction:
    the finger at rest, or bent exactly diagonally) add no classification loss."""
    per_marker = ((markers - marker_target) ** 2).sum(dim=-1).mean(dim=0)  # Eq. 4 per marker
    beta = torch.as_tensor(weights.beta, dtype=markers.dtype, device=markers.device)
    reg = (beta * per_marker).sum()
    has_dir = direction_target >= 0
    if bool(has_dir.any()):
        cls = F.cross_entropy(logits[has_dir], direction_target[has_dir])  # Eq. 3
    else:
        cls = logits.sum() * 0.0
    total = reg + weights.lam * cls
    terms = {"loss": float(total.detach()), "loss_regression": float(reg.detach()), "loss_classification": float(cls.detach())}
    for i, v in enumerate(per_marker.detach().tolist()):
        terms[f"loss_marker{i + 1}"] = v
    return total, terms
