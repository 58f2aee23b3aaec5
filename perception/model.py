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
# The chambers in the pressure input's order: each is named after the direction it bends.
CHAMBERS = DIRECTIONS
N_CHAMBERS = len(CHAMBERS)
# A pressure input is the measured chamber pressure in kPa divided by this (the
# finger's maximum command, so that inputs lie in [0, 1]).
PRESSURE_SCALE_KPA = 100.0


@dataclass(frozen=True)
class NetConfig:
    """Shape of the network."""

    in_channels: int = 3  # 3 for method A, 1 for method B
    input_hw: tuple[int, int] = (115, 224)  # paper §3.1 (4)
    channels: tuple[int, ...] = (16, 32, 64, 64, 96)
    hidden: int = 256
    # A third head that predicts each marker's squared error (its log), read from the
    # shared features with their gradient stopped: it learns how wrong the marker head
    # is on a frame without changing what the marker head learns (Eq. 5 stays the loss
    # of the trunk and both paper heads). Off for the paper-scale models.
    uncertainty: bool = False
    # Read the four measured chamber pressures (kPa / PRESSURE_SCALE_KPA, N x 4) beside the
    # frame: the shared features pass through one more layer that also sees them. At large
    # bends the blue section hides the tip from the base camera; what the chambers push
    # tells the CNN how the hidden part bends. Off for the paper-scale models (the paper's
    # CNN reads the frame alone).
    pressure_input: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(self.channels))
        object.__setattr__(self, "input_hw", tuple(self.input_hw))
        if not (self.channels and all(isinstance(c, int) and c > 0 for c in self.channels)):
            raise ValueError(f"channels must be one or more positive integers (one stride-2 convolution each), got {self.channels!r}")
        if not (isinstance(self.hidden, int) and self.hidden > 0):
            raise ValueError(f"hidden must be a positive integer, got {self.hidden!r}")

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


class BendingNet(nn.Module):
    """(N, C, 115, 224) float in [0, 1] -> (direction logits (N, 4), markers (N, 3, 3) in units of l).

    With `NetConfig.pressure_input`, every forward also takes the chamber pressures
    (N, 4) in units of PRESSURE_SCALE_KPA."""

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
        # Starts as the identity on the image features (they are >= 0 after the ReLU) with
        # the pressures weighted 0, so a network fine-tuned from one without the input
        # starts exactly where that one ended (`init_pressure_fusion`).
        self.fusion = nn.Linear(cfg.hidden + N_CHAMBERS, cfg.hidden) if cfg.pressure_input else None
        if self.fusion is not None:
            self.init_pressure_fusion()
        self.direction_head = nn.Linear(cfg.hidden, len(DIRECTIONS))
        self.marker_head = nn.Linear(cfg.hidden, N_MARKERS * 3)
        self.uncertainty_head = nn.Linear(cfg.hidden, N_MARKERS) if cfg.uncertainty else None
        if self.uncertainty_head is not None:
            # Start at a predicted error of 1 mm (log of (1/100)^2 in units of l^2), not 100 mm.
            nn.init.constant_(self.uncertainty_head.bias, -9.2)
            # The training frames' shared features as a Gaussian (`fit_novelty`): a frame whose
            # features lie far outside it is unlike the training data, whatever the head says
            # (a learnt error predicts well only on frames like those it learnt from).
            self.register_buffer("feature_mean", torch.zeros(cfg.hidden))
            self.register_buffer("feature_precision", torch.zeros(cfg.hidden, cfg.hidden))
            self.register_buffer("novelty_scale", torch.zeros(()))
            # Each marker's RMS distance from its mean over the training frames (units of l):
            # the error of a guess that read nothing from the frame.
            self.register_buffer("marker_spread", torch.zeros(N_MARKERS))

    @torch.no_grad()
    def init_pressure_fusion(self) -> None:
        """Set the fusion layer to pass the image features unchanged and ignore the pressures."""
        if self.fusion is None:
            raise ValueError("init_pressure_fusion needs a network with the pressure input (NetConfig(pressure_input=True))")
        hidden = self.config.hidden
        self.fusion.weight.zero_()
        self.fusion.weight[:, :hidden].copy_(torch.eye(hidden))
        self.fusion.bias.zero_()

    def forward(self, x: torch.Tensor, pressure: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        logits, markers, _ = self.forward_all(x, pressure)
        return logits, markers

    def features(self, x: torch.Tensor, pressure: torch.Tensor | None = None) -> torch.Tensor:
        """The shared features (N, hidden) that all heads read. `pressure` (N, 4), in
        units of PRESSURE_SCALE_KPA: required with the pressure input, refused without."""
        h = self.shared(self.trunk(x))
        if self.fusion is None:
            if pressure is not None:
                raise ValueError("this network reads the frame alone (no pressure input); pressure must be None")
            return h
        if pressure is None or tuple(pressure.shape) != (x.shape[0], N_CHAMBERS):
            raise ValueError(f"this network reads the chamber pressures beside the frame: expected pressure of shape "
                             f"({x.shape[0]}, {N_CHAMBERS}), got {None if pressure is None else tuple(pressure.shape)}")
        return F.relu(self.fusion(torch.cat([h, pressure.to(h.dtype)], dim=1)))

    def forward_all(self, x: torch.Tensor, pressure: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Direction logits, markers and, with the uncertainty head, the predicted log
        squared error of each marker (N, 3) in units of l^2 (None without the head)."""
        return self.heads(self.features(x, pressure))

    def heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """`forward_all` from the shared features `h`."""
        log_var = None if self.uncertainty_head is None else self.uncertainty_head(h.detach())
        return self.direction_head(h), self.marker_head(h).view(-1, N_MARKERS, 3), log_var

    @property
    def novelty_fitted(self) -> bool:
        """Whether `novelty` measures anything: the head exists and `fit_novelty` has run."""
        return self.uncertainty_head is not None and float(self.novelty_scale) > 0

    def novelty(self, h: torch.Tensor, fitted: bool | None = None) -> torch.Tensor:
        """(N,) Mahalanobis distance of features `h` from the training frames', in units
        of its 99th percentile over them: <= 1 for 99 % of training frames, far above 1 for
        frames unlike any. NaN until `fit_novelty` has run (or without the head).
        `fitted`: `novelty_fitted`, decided beforehand (an exporter cannot branch on a
        buffer's value); None reads it now."""
        if not (self.novelty_fitted if fitted is None else fitted):
            return torch.full_like(h[:, 0], float("nan"))  # (N,), N traced from h (an export keeps it dynamic)
        d = h - self.feature_mean
        return torch.sqrt(((d @ self.feature_precision) * d).sum(dim=1).clamp_min(0.0)) / self.novelty_scale

    def uncertainty(self, h: torch.Tensor, log_var: torch.Tensor,
                    fitted: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Each marker's uncertainty (N, 3) in units of l and the novelty (N,) from the
        features `h` and the head's `log_var`: the predicted RMS error plus, where the
        novelty exceeds 1, (novelty - 1) times the marker's training spread (nothing is
        added while the novelty model is unfitted, its novelty NaN)."""
        novelty = self.novelty(h, fitted)
        excess = torch.nan_to_num(novelty - 1.0, nan=0.0).clamp_min(0.0)
        return torch.exp(0.5 * log_var) + excess[:, None] * self.marker_spread[None, :], novelty

    @torch.no_grad()
    def fit_novelty(self, features: torch.Tensor, markers: torch.Tensor, shrinkage: float = 1e-3) -> None:
        """Fit the training features' mean and (shrunk) covariance and the 99th percentile
        of their own distances, from `features` (N, hidden) of training frames, and the
        spread of their `markers` (N, 3, 3) (units of l)."""
        if self.uncertainty_head is None:
            raise ValueError("fit_novelty needs the uncertainty head (NetConfig(uncertainty=True))")
        f = features.double()
        mean = f.mean(dim=0)
        cov = torch.cov((f - mean).T)
        # Ridge on the diagonal: dead ReLU units have zero variance.
        cov = cov + (shrinkage * torch.trace(cov) / len(cov) + 1e-12) * torch.eye(len(cov), dtype=cov.dtype)
        prec = torch.linalg.inv(cov)
        d = f - mean
        dist = torch.sqrt(((d @ prec) * d).sum(dim=1).clamp_min(0.0))
        self.feature_mean.copy_(mean.float())
        self.feature_precision.copy_(prec.float())
        self.novelty_scale.copy_(torch.quantile(dist, 0.99).float())
        m = markers.double()
        self.marker_spread.copy_(((m - m.mean(dim=0)) ** 2).sum(dim=-1).mean(dim=0).sqrt().float())


@torch.no_grad()
def prune_channels(net: BendingNet, channels: tuple[int, ...] | list[int]) -> BendingNet:
    """A narrower copy of `net`: each convolution keeps its `channels[i]` filters of the
    largest L1 norm (in their original order) and the next layer the input channels that
    read them; the shared layer keeps the columns of the last convolution's kept filters.
    Every other weight and buffer is copied unchanged, except that a narrowed network's
    novelty model is left unfitted (its features are not those the model was fitted to;
    training fits it again at the end), so pruning to `net`'s own channels gives the same
    network. A start for fine-tuning a cheaper CNN from a trained one
    (`TrainConfig.prune`): a filter of small weights contributes little to what the next
    layer sees (Li et al., "Pruning Filters for Efficient ConvNets", ICLR 2017)."""
    channels = tuple(channels)
    old = net.config.channels
    if len(channels) != len(old) or any(not (isinstance(c, int) and 0 < c <= o) for c, o in zip(channels, old)):
        raise ValueError(f"prune_channels keeps some of each convolution's filters: expected {len(old)} channel counts, "
                         f"each from 1 to the network's {old}, got {channels}")
    device = net.trunk[0].weight.device
    pruned = BendingNet(NetConfig(**{**net.config.as_dict(), "channels": channels})).to(device)
    convs = [m for m in net.trunk if isinstance(m, nn.Conv2d)]
    new_convs = [m for m in pruned.trunk if isinstance(m, nn.Conv2d)]
    keep_in = torch.arange(net.config.in_channels, device=device)
    for conv, new, c in zip(convs, new_convs, channels):
        norms = conv.weight.abs().sum(dim=(1, 2, 3))
        keep = torch.sort(torch.topk(norms, c).indices).values
        new.weight.copy_(conv.weight[keep][:, keep_in])
        new.bias.copy_(conv.bias[keep])
        keep_in = keep
    # The shared layer reads the last convolution's output flattened channel by channel.
    first = net.shared[1]
    spatial = first.in_features // old[-1]
    cols = (keep_in[:, None] * spatial + torch.arange(spatial, device=device)[None, :]).reshape(-1)
    pruned.shared[1].weight.copy_(first.weight[:, cols])
    pruned.shared[1].bias.copy_(first.bias)
    rest = {k: v for k, v in net.state_dict().items() if not (k.startswith("trunk.") or k.startswith("shared."))}
    missing, unexpected = pruned.load_state_dict(rest, strict=False)
    if unexpected or any(not (k.startswith("trunk.") or k.startswith("shared.")) for k in missing):
        raise ValueError(f"prune_channels: the networks' heads differ (missing {missing}, unexpected {unexpected})")
    if channels != old and pruned.uncertainty_head is not None:
        pruned.feature_mean.zero_()
        pruned.feature_precision.zero_()
        pruned.novelty_scale.zero_()  # novelty_fitted False: NaN novelty, no excess uncertainty
    return pruned


def uncertainty_loss(log_var: torch.Tensor, markers: torch.Tensor, marker_target: torch.Tensor) -> torch.Tensor:
    """Gaussian negative log-likelihood of each marker's squared error under the
    predicted variance, batch mean: log s2 + e2 / s2 (e2 with its gradient stopped, so
    only the uncertainty head learns from it). Minimised by s2 = E[e2 | frame]."""
    e2 = ((markers.detach() - marker_target) ** 2).sum(dim=-1)
    return (log_var + e2 / torch.exp(log_var).clamp_min(1e-12)).mean()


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
