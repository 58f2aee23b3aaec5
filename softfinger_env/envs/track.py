"""SoftFingerTrack-v0: track a moving target bend curve."""

from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np

from ..sim.paths import CirclePath, PressurePath, RandomWalkPath, StarPath, SweepPath
from .base import SoftFingerEnv
from .targets import MovingTarget, Target

# Track's scripted trajectories: name -> path factory (episode RNG, P_max in kPa).
TRAJECTORIES: dict[str, Callable[[np.random.Generator, float], PressurePath]] = {
    "sweep": SweepPath,
    "star": StarPath,
    "circle": CirclePath,
    "random_walk": RandomWalkPath,
}


class SoftFingerTrackEnv(SoftFingerEnv):
    """Track a moving target bend curve with the four chamber pressures.

    ## Description

    The target follows a scripted pressure trajectory on a shadow copy of the finger
    (same payload and stiffness, no pushes), advanced in lockstep with the controlled
    finger, so the target is always reachable. `trajectory` picks it:

    | trajectory | motion |
    |------------|--------|
    | `"sweep"` | out to up, down, left and right in turn and back to rest, 2.5 s each, amplitude 50-100 % of P_max |
    | `"star"` | out to the four directions, then the four diagonals, and back, 1.25 s each, amplitude 60-100 % of P_max |
    | `"circle"` | the tip circles the rest axis, 4 s a turn, either way, net command 30-80 % of P_max, ramped in over 1 s |
    | `"random_walk"` | a slow random walk of the net command inside [-1, 1]^2 |

    Amplitudes, phases and walks are drawn from the episode's seed (the paths are
    `softfinger_env.sim.paths`'). Registered with `max_episode_steps=303` (10.0 s at
    30 Hz).

    Action space, observation space, reward, episode end, info and the keywords
    shared by every task: `SoftFingerEnv`'s docstring
    (`help(softfinger_env.SoftFingerEnv)`).

    ## Keywords

    | keyword | default | meaning |
    |---------|---------|---------|
    | `trajectory` | `"sweep"` | `"sweep"`, `"star"`, `"circle"` or `"random_walk"` |

    ## Version history

    - v0: first version; `"star"` added in 0.5.0 (the other trajectories unchanged).
    """

    def __init__(self, trajectory: str = "sweep", **kwargs: Any) -> None:
        if trajectory not in TRAJECTORIES:
            raise ValueError(f"trajectory must be one of {sorted(TRAJECTORIES)}, got {trajectory!r}")
        self.trajectory = trajectory
        self._moving: MovingTarget | None = None
        super().__init__(**kwargs)

    def _reset_target(self, options: Mapping[str, Any]) -> Target:
        path = TRAJECTORIES[self.trajectory](self.np_random, self.max_kpa)
        self._moving = MovingTarget(self.shadow, path)
        return self._moving.current

    def _advance_target(self) -> Target:
        assert self._moving is not None
        return self._moving.advance(self.frame_skip)

    @property
    def path(self) -> PressurePath:
        """The episode's pressure path (after reset): `path(t)` kPa at time t s."""
        if self._moving is None:
            raise RuntimeError("call reset() first: the path is drawn from the episode's seed")
        return self._moving.path
