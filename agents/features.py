"""The perception CNN as a pretrained backbone of an image-observation policy.

    from agents.features import PerceptionExtractor
    model = SAC("MultiInputPolicy", gym.make("SoftFingerReach-v0", obs_mode="image"),
                policy_kwargs={"features_extractor_class": PerceptionExtractor,
                               "features_extractor_kwargs": {"perception_model": "loop-A", "freeze": True}})

`PerceptionExtractor` reads the observation's camera entry (`image` for method-A
models, `boundary` for method-B models: the view each was trained on) through a copy
of the shipped CNN, and gives the policy its marker estimates (9, units of l = 100 mm,
as `obs["markers"]`) and direction probabilities (4), optionally the CNN's shared
features too (`include_features`), concatenated with the other entries flattened
(`target`, `pressure`). `freeze=True` keeps the CNN as trained (the policy learns on
its outputs; the same information as `obs_mode="perception"`), `freeze=False`
fine-tunes it with the policy's loss. `mirror_average` reads each image and its three
mirror images and averages the outputs mapped back, as the perceived observation does
(`perception.inference.mirror_averaged`; None: as the model's metadata says, which is
what `obs_mode="perception"` does by default: on for `loop-AP48k`, `loop-AP72k`, `loop-AP120k-bent` and `loop-AP120k-slim`),
for four times the CNN's work.

SB3 hands the extractor images transposed to channels-first and divided by 255,
which is exactly the paper's method-A input (x / 255, RGB) and the boundary image's
(0/1) for method B: the CNN sees what it was trained on.
"""

from __future__ import annotations

import copy
import os

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from perception.directions import MIRROR_LEFT_RIGHT, MIRROR_UP_DOWN
from perception.inference import MIRRORS


# Per mirror view (perception.inference.MIRRORS): the direction / chamber permutation
# that maps it back, and the signs of the markers' (x, y, z) that undo the flip.
_VIEW_PERMS = [np.arange(4)[MIRROR_LEFT_RIGHT[:4]] if hf else np.arange(4) for hf, _ in MIRRORS]
_VIEW_PERMS = [perm[MIRROR_UP_DOWN[:4]] if vf else perm for perm, (_, vf) in zip(_VIEW_PERMS, MIRRORS)]
_VIEW_SIGNS = np.array([[-1.0 if hf else 1.0, -1.0 if vf else 1.0, 1.0] for hf, vf in MIRRORS])

# The backbone's model unless told: loop-A reads the frame alone (no pressures to pass).
DEFAULT_BACKBONE = "loop-A"


class PerceptionExtractor(BaseFeaturesExtractor):
    """Features = [CNN markers (9), CNN direction probabilities (4), (CNN features),
    the other observation entries, flattened]."""

    def __init__(self, observation_space: gym.spaces.Dict, perception_model: str | os.PathLike[str] = DEFAULT_BACKBONE,
                 freeze: bool = True, include_features: bool = False, max_kpa: float | None = None,
                 mirror_average: bool | None = None) -> None:
        """`max_kpa`: the envs' maximum pressure (kPa), of which `obs["pressure"]` is a
        fraction (`env.unwrapped.max_kpa`). A model that reads the pressures (`loop-AP`,
        `loop-AP72k`, `loop-AP120k-bent`) needs it: the observation space does not say it, and a wrong value
        would scale every pressure the CNN reads without any error. `softfinger
        train-agent` passes the training envs' own value; frame-only models ignore it."""
        from perception.inference import BendingPerception
        from perception.model import PRESSURE_SCALE_KPA

        if not isinstance(observation_space, gym.spaces.Dict):
            raise ValueError(f"PerceptionExtractor needs a Dict observation space, got {observation_space!r}")
        model = BendingPerception.load(perception_model)
        key = "image" if model.method == "A" else "boundary"
        if key not in observation_space.spaces:
            raise ValueError(f"perception model {str(perception_model)!r} (method {model.method}) reads obs[{key!r}]; "
                             f"the observation has {list(observation_space.spaces)} (use obs_mode="
                             f"{'image' if key == 'image' else 'boundary'!r})")
        shape = tuple(observation_space[key].shape)
        want = (model.net.config.in_channels, *model.net.config.input_hw)
        if shape != want:
            raise ValueError(f"obs[{key!r}] has shape {shape} after SB3's transpose; the CNN reads {want}")
        # A model that reads the chamber pressures gets obs["pressure"] in its own units.
        self.pressure_gain: float | None = None
        if model.reads_pressure:
            if "pressure" not in observation_space.spaces:
                raise ValueError(f"perception model {str(perception_model)!r} reads the chamber pressures: it needs "
                                 f"obs['pressure'], got keys {list(observation_space.spaces)}")
            if max_kpa is None:
                raise ValueError(f"perception model {str(perception_model)!r} reads the chamber pressures, and "
                                 "obs['pressure'] is a fraction of the envs' maximum pressure, which the observation "
                                 "space does not carry: pass features_extractor_kwargs={'max_kpa': env.unwrapped.max_kpa} "
                                 "(softfinger train-agent does)")
            if isinstance(max_kpa, bool) or not isinstance(max_kpa, (int, float, np.number)) or not (np.isfinite(max_kpa) and max_kpa > 0):
                raise ValueError(f"max_kpa must be the envs' maximum pressure, a finite number of kPa > 0, got {max_kpa!r}")
            model.check_max_kpa(max_kpa, "PerceptionExtractor", repr(str(perception_model)))
            self.pressure_gain = float(max_kpa) / PRESSURE_SCALE_KPA
        others = [k for k in sorted(observation_space.spaces) if k != key]
        other_dim = sum(gym.spaces.flatdim(observation_space[k]) for k in others)
        hidden = model.net.config.hidden if include_features else 0
        super().__init__(observation_space, features_dim=9 + 4 + hidden + other_dim)
        self.key, self.others = key, others
        self.freeze, self.include_features = bool(freeze), bool(include_features)
        if mirror_average is not None and not isinstance(mirror_average, (bool, np.bool_)):
            raise ValueError(f"mirror_average must be True, False or None (the model's own), got {mirror_average!r}")
        self.mirror_average = model.mirror_average_default if mirror_average is None else bool(mirror_average)
        self.net = copy.deepcopy(model.net).train(not freeze)
        if freeze:
            self.net.requires_grad_(False)

    def train(self, mode: bool = True) -> PerceptionExtractor:
        super().train(mode)
        if self.freeze:
            self.net.eval()  # a frozen backbone stays in inference mode
        return self

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        x = observations[self.key].float()
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            p = None if self.pressure_gain is None else observations["pressure"].float() * self.pressure_gain
            if self.mirror_average:
                h, probs, markers = self._mirror_averaged(x, p)
            else:
                h = self.net.features(x, p)
                logits, markers, _ = self.net.heads(h)
                probs = torch.softmax(logits, dim=1)
        parts = [markers.flatten(1), probs]
        if self.include_features:
            parts.append(h)
        parts += [observations[k].flatten(1).float() for k in self.others]
        return torch.cat(parts, dim=1)

    def _mirror_averaged(self, x: torch.Tensor, p: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`perception.inference.mirror_averaged` in torch (differentiable, one CNN call
        of 4N): the features of the image itself, and the direction probabilities and
        markers (units of l) averaged over the four views mapped back."""
        n = x.shape[0]
        views = [x if not (hf or vf) else torch.flip(x, [d for d, f in ((3, hf), (2, vf)) if f]) for hf, vf in MIRRORS]
        perms = [torch.as_tensor(perm, device=x.device) for perm in _VIEW_PERMS]
        pv = None if p is None else torch.cat([p[:, perm] for perm in perms])
        h = self.net.features(torch.cat(views), pv)
        logits, markers, _ = self.net.heads(h)
        probs_all, markers_all = torch.softmax(logits, dim=1), markers.reshape(len(markers), 3, 3)
        probs, points = [], []
        signs = torch.as_tensor(_VIEW_SIGNS, device=x.device, dtype=markers.dtype)
        for k, perm in enumerate(perms):
            points.append(markers_all[k * n:(k + 1) * n] * signs[k])
            probs.append(probs_all[k * n:(k + 1) * n][:, perm])
        return h[:n], torch.stack(probs).mean(0), torch.stack(points).mean(0).reshape(markers.shape[0] // 4, -1)


class MarkerErrorExtractor(BaseFeaturesExtractor):
    """Features = every observation entry flattened (as SB3's `CombinedExtractor` does
    for vectors) plus the marker error `(target - markers) * error_gain`.

    The observation holds both curves in units of l = 100 mm, so the 2 mm that decide
    success are a difference of 0.02 between two inputs; an MLP learns to read it, but
    slowly. Handing the policy the difference, scaled so that 1 mm is `error_gain`/100
    (0.2 by default), is the error a feedback controller acts on. It reads whatever
    `markers` holds (true in `obs_mode="state"`, the CNN's in `"perception"`)."""

    def __init__(self, observation_space: gym.spaces.Dict, error_gain: float = 20.0) -> None:
        if not isinstance(observation_space, gym.spaces.Dict) or not {"target", "markers"} <= set(observation_space.spaces):
            raise ValueError("MarkerErrorExtractor needs a Dict observation with 'target' and 'markers' "
                             f"(obs_mode 'state' or 'perception'), got {observation_space!r}")
        keys = sorted(observation_space.spaces)
        dim = sum(gym.spaces.flatdim(observation_space[k]) for k in keys)
        super().__init__(observation_space, features_dim=dim + observation_space["target"].shape[0])
        self.keys, self.error_gain = keys, float(error_gain)

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        error = (observations["target"] - observations["markers"]) * self.error_gain
        return torch.cat([observations[k].flatten(1).float() for k in self.keys] + [error.float()], dim=1)
