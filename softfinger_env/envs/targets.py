"""Target bend curves: drawn from the reachable set, or moving along scripted trajectories.

Every target is the state of a *shadow* finger -- the same model, with the same
payload and stiffness as the controlled one, but none of its pushes -- driven by
admissible chamber pressures. A target is therefore always reachable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..sim.finger import FingerSim
from ..sim.paths import PressurePath, net_to_chambers

BACKBONE_STATIONS = 20


@dataclass(frozen=True)
class Target:
    """A target bend: markers (3, 3) relative to the base marker and the backbone (20, 3), mm."""

    markers_mm: np.ndarray
    backbone_mm: np.ndarray
    pressure_kpa: np.ndarray


def sample_reachable_pressure(rng: np.random.Generator, max_kpa: float) -> np.ndarray:
    """Admissible pressures whose bends cover the workspace: a net command uniform over
    the square [-1, 1]^2 of (right-left, down-up), split onto the chambers."""
    return net_to_chambers(rng.uniform(-1.0, 1.0, 2), max_kpa)


def _read_target(shadow: FingerSim) -> Target:
    markers = shadow.markers_mm()
    return Target(
        markers_mm=markers[1:] - markers[0],
        backbone_mm=shadow.backbone_mm(BACKBONE_STATIONS),
        pressure_kpa=shadow.pressure_kpa(),
    )


def steady_state(shadow: FingerSim, pressure_kpa: np.ndarray) -> Target:
    """The finger's rest shape under constant `pressure_kpa` (valves already settled),
    from rest; `FingerSim.settle_to_rest` raises rather than return a shape still moving."""
    shadow.reset(seed=0)
    shadow.settle_to_rest(pressure_kpa)
    return _read_target(shadow)


class MovingTarget:
    """A shadow finger following a scripted pressure path in lockstep with the controlled one."""

    def __init__(self, shadow: FingerSim, path: PressurePath) -> None:
        self.shadow = shadow
        self.path = path
        shadow.reset(seed=0)
        p0 = path(0.0)
        if np.any(p0 > 0):
            shadow.settle_to_rest(p0)
        self.current = _read_target(shadow)

    def advance(self, n_steps: int) -> Target:
        """Advance by `n_steps` physics steps; the command is the path at the start of each frame."""
        self.shadow.set_pressure_command(self.path(self.shadow.time_s))
        self.shadow.step(n_steps)
        self.current = _read_target(self.shadow)
        return self.current
