"""SoftFingerReach-v0: reach and hold a target bend curve."""

from __future__ import annotations

from typing import Any, Mapping

from .base import SoftFingerEnv
from .targets import Target, sample_reachable_pressure, steady_state


class SoftFingerReachEnv(SoftFingerEnv):
    """Reach and hold a target bend curve with the four chamber pressures.

    ## Description

    Each episode draws a target bend from the reachable set: admissible pressures
    (a net command uniform over (right - left, down - up) in [-1, 1]^2 of P_max) are
    held on a shadow copy of the finger with the same payload and stiffness until it
    is at rest, so every target can be reached. The finger starts at rest
    (`reset(options={"initial": "random"})` starts it settled at another reachable
    bend). The target curve is the paper's Bezier curve (Eq. 6) through the base
    marker and the three target markers. Registered with `max_episode_steps=91`
    (3.0 s at 30 Hz).

    Action space, observation space, reward, episode end, info and the keywords
    shared by every task: `SoftFingerEnv`'s docstring
    (`help(softfinger_env.SoftFingerEnv)`). This task adds no keyword.

    ## Reset options

    | option | default | meaning |
    |--------|---------|---------|
    | `initial` | `"rest"` | `"rest"`, or `"random"`: start settled at a reachable bend drawn from the seed |

    ## Version history

    - v0: first version.
    """

    def _reset_target(self, options: Mapping[str, Any]) -> Target:
        initial = options.get("initial", "rest")
        if initial not in ("rest", "random"):
            raise ValueError(f"options['initial'] must be 'rest' or 'random', got {initial!r}")
        target = steady_state(self.shadow, sample_reachable_pressure(self.np_random, self.max_kpa))
        if initial == "random":
            self._start_at(sample_reachable_pressure(self.np_random, self.max_kpa))
        return target
