"""Domain randomisation of the simulated finger: the disturbances a controller meets.

One `Randomization` is drawn per episode by the environments (`randomize=` keyword:
every `reset(seed=...)` draws a tip payload, a stiffness scale, possibly a lateral
push, and the light in the chamber; the controlled finger and the shadow finger that
makes the target get the same payload and stiffness, so targets stay reachable; the
drawn values are in `info["randomization"]`) and per sequence by the loop dataset
collection (`softfinger_env.datagen.collect`, mode "loop"). The nominal task is solved
by a lookup table with no feedback; under randomisation only a closed loop succeeds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Mapping

import numpy as np

from .config import LIGHTING_LEVELS, LightingConfig, LightingRandomization
from .finger import MAX_TIP_PAYLOAD_G, STIFFNESS_SCALE_RANGE


def _check_range(name: str, r: tuple[float, float], low: float, high: float = math.inf) -> None:
    if len(r) != 2 or not (low <= r[0] <= r[1] <= high) or not all(math.isfinite(v) for v in r):
        raise ValueError(f"randomize {name} must be a range (lo, hi) with {low} <= lo <= hi <= {high}, got {r!r}")


@dataclass(frozen=True)
class Randomization:
    """Ranges drawn uniformly per episode. Units: grams, stiffness relative to nominal,
    newtons (tip force, base frame x-y plane, random direction) and seconds."""

    # 0-50 g: up to half the finger's own mass (the paper's finger lifts light objects).
    tip_payload_g: tuple[float, float] = (0.0, 50.0)
    # +-30 %: the spread of silicone's modulus between casts and over temperature.
    stiffness_scale: tuple[float, float] = (0.7, 1.3)
    push_probability: float = 0.5
    # 0.05 N at the tip moves the straight finger ~10 mm sideways.
    push_force_n: tuple[float, float] = (0.0, 0.05)
    push_start_s: tuple[float, float] = (0.0, 2.0)
    push_duration_s: tuple[float, float] = (0.2, 1.0)
    # Light: a level among these, then LightingRandomization's LED, ambient, colour
    # temperature and sensor-noise ranges; None keeps the env's `lighting`.
    lighting_levels: tuple[str, ...] | None = LIGHTING_LEVELS
    lighting: LightingRandomization = field(default_factory=LightingRandomization)
    # Probability that an episode's finger is the nominal one (0 g, stiffness 1.0, no
    # push; the light is drawn as above). A uniform 0-50 g range puts 10 % of episodes
    # below 5 g, and a policy trained on it may lean on a payload's sag: measured, SAC
    # trained on payload and stiffness failed the nominal finger (benchmarks/results/
    # agents_0.16). 0 draws nothing, so the default draws stay those of earlier versions.
    nominal_probability: float = 0.0

    def __post_init__(self) -> None:
        _check_range("tip_payload_g", self.tip_payload_g, 0.0, MAX_TIP_PAYLOAD_G)
        _check_range("stiffness_scale", self.stiffness_scale, *STIFFNESS_SCALE_RANGE)
        _check_range("push_force_n", self.push_force_n, 0.0, 0.5)
        _check_range("push_start_s", self.push_start_s, 0.0)
        _check_range("push_duration_s", self.push_duration_s, 0.0)
        if not 0.0 <= self.push_probability <= 1.0:
            raise ValueError(f"randomize push_probability must be in [0, 1], got {self.push_probability!r}")
        if (isinstance(self.nominal_probability, bool) or not isinstance(self.nominal_probability, (int, float))
                or not 0.0 <= self.nominal_probability <= 1.0):
            raise ValueError(f"randomize nominal_probability must be in [0, 1], got {self.nominal_probability!r}")
        if self.lighting_levels is not None:
            bad = [lvl for lvl in self.lighting_levels if lvl not in LIGHTING_LEVELS]
            if bad or not self.lighting_levels:
                raise ValueError(f"randomize lighting_levels must be some of {LIGHTING_LEVELS}, got {self.lighting_levels!r}")

    @classmethod
    def parse(cls, value: bool | Mapping[str, Any] | Randomization | None) -> Randomization | None:
        """`randomize=` as given: False/None (off), True (these defaults), a dict of ranges, or a Randomization."""
        if value is None or value is False:
            return None
        if value is True:
            return cls()
        if isinstance(value, Randomization):
            return value
        if isinstance(value, Mapping):
            known = {f.name for f in fields(cls)}
            unknown = sorted(set(value) - known)
            if unknown:
                raise ValueError(f"randomize got unknown keys {unknown}; known: {sorted(known)}")
            kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in value.items()}
            if isinstance(kw.get("lighting"), Mapping):
                kw["lighting"] = LightingRandomization(**{k: tuple(v) for k, v in kw["lighting"].items()})
            return cls(**kw)
        raise ValueError(f"randomize must be True, False, a dict of ranges or a Randomization, got {value!r}")

    def draw(self, rng: np.random.Generator) -> dict[str, Any]:
        """One episode's values (plain data, as they go into info)."""
        push = None
        if rng.random() < self.push_probability:
            force = float(rng.uniform(*self.push_force_n))
            angle = float(rng.uniform(0.0, 2 * math.pi))
            push = {"force_n": (force * math.cos(angle), force * math.sin(angle)),
                    "start_s": float(rng.uniform(*self.push_start_s)),
                    "duration_s": float(max(rng.uniform(*self.push_duration_s), 1e-3))}
        level = None if self.lighting_levels is None else str(self.lighting_levels[int(rng.integers(len(self.lighting_levels)))])
        drawn = {
            "tip_payload_g": float(rng.uniform(*self.tip_payload_g)),
            "stiffness_scale": float(rng.uniform(*self.stiffness_scale)),
            "push": push,
            "lighting_level": level,
        }
        # Drawn last and only when asked for: the other values of a seed's draw do not move,
        # and with the default the generator is left where 0.16.0 left it (with p > 0 what
        # the episode draws after this, its target, differs).
        if self.nominal_probability > 0.0 and rng.random() < self.nominal_probability:
            drawn.update(tip_payload_g=0.0, stiffness_scale=1.0, push=None)
        return drawn

    def lighting_config(self, level: str, noise_std: float) -> LightingConfig:
        return LightingConfig(level=level, noise_std=noise_std, randomization=self.lighting)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
