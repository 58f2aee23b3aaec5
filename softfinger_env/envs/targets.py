"""Target bend curves: drawn from the reachable set, or moving along scripted trajectories.

Every target is the state of a *shadow* finger -- the same model, with the same
payload and stiffness as the controlled one, but none of its pushes -- driven by
admissible chamber pressures. A target is therefore always reachable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..sim.finger import FingerSim

SETTLE_S = 1.5  # > 40 valve time constants; the first bending mode decays by e^-14
BACKBONE_STATIONS = 20
# A tip payload adds a slow, nearly neutral sideways mode (gravity's moment cancels part
# of the bending stiffness): with 20 g the shape still creeps by millimetres after
# SETTLE_S. Steady states are therefore settled on until the tip moves less than
# REST_TOLERANCE_MM in a REST_CHUNK_S window, for at most MAX_SETTLE_S.
REST_TOLERANCE_MM = 1e-3
REST_CHUNK_S = 0.25
MAX_SETTLE_S = 60.0


@dataclass(frozen=True)
class Target:
    """A target bend: markers (3, 3) relative to the base marker and the backbone (20, 3), mm."""

    markers_mm: np.ndarray
    backbone_mm: np.ndarray
    pressure_kpa: np.ndarray


def net_to_chambers(net: np.ndarray, max_kpa: float) -> np.ndarray:
    """Chamber pressures (up, down, left, right) from a net command (x: right+, y: down+) in [-1, 1]^2."""
    x, y = float(np.clip(net[0], -1, 1)), float(np.clip(net[1], -1, 1))
    return max_kpa * np.array([max(-y, 0.0), max(y, 0.0), max(-x, 0.0), max(x, 0.0)])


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


def steady_state(shadow: FingerSim, pressure_kpa: np.ndarray, settle_s: float = SETTLE_S) -> Target:
    """The finger's rest shape under constant `pressure_kpa` (valves already settled):
    held for `settle_s`, then for as long as the tip still moves (see REST_TOLERANCE_MM)."""
    shadow.reset(seed=0)
    shadow.settle_at(pressure_kpa, settle_s, reset_clock=False)
    tip = shadow.tip_position_mm()
    while True:
        if shadow.has_diverged():
            raise RuntimeError(
                f"the reference finger diverged while settling at {np.round(pressure_kpa, 2).tolist()} kPa "
                f"(payload {shadow.tip_payload_g} g, stiffness scale {shadow.stiffness_scale}); no target can be computed"
            )
        if shadow.time_s >= MAX_SETTLE_S:
            raise RuntimeError(
                f"the reference finger is still moving after {MAX_SETTLE_S} s at {np.round(pressure_kpa, 2).tolist()} kPa "
                f"(payload {shadow.tip_payload_g} g, stiffness scale {shadow.stiffness_scale}); no steady target exists"
            )
        shadow.advance(REST_CHUNK_S)
        nxt = shadow.tip_position_mm()
        moved = float(np.linalg.norm(nxt - tip))
        tip = nxt
        if moved < REST_TOLERANCE_MM:
            break
    shadow.data.time = 0.0
    return _read_target(shadow)


# ---------------------------------------------------------------- scripted trajectories
PressurePath = Callable[[float], np.ndarray]  # time (s) -> chamber pressures (kPa)


def _smooth(u: float) -> float:
    """0 -> 1 with zero slope at both ends."""
    u = min(max(u, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * u)


class SweepPath:
    """Out to each direction (up, down, left, right) and back to rest, in turn."""

    NETS = (np.array([0.0, -1.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([1.0, 0.0]))

    def __init__(self, rng: np.random.Generator, max_kpa: float, leg_s: float = 1.25) -> None:
        self.amplitude = float(rng.uniform(0.5, 1.0))
        self.max_kpa, self.leg_s = max_kpa, leg_s

    def __call__(self, t: float) -> np.ndarray:
        k = int(t // (2 * self.leg_s)) % 4
        phase = (t % (2 * self.leg_s)) / self.leg_s  # 0..2: out, then back
        level = _smooth(phase) if phase < 1 else _smooth(2 - phase)
        return net_to_chambers(self.amplitude * level * self.NETS[k], self.max_kpa)


class CirclePath:
    """The tip circles the rest axis: the net bending command turns at a constant rate."""

    def __init__(self, rng: np.random.Generator, max_kpa: float, period_s: float = 4.0, ramp_s: float = 1.0) -> None:
        self.amplitude = float(rng.uniform(0.3, 0.8))
        self.phase0 = float(rng.uniform(0, 2 * math.pi))
        self.sign = float(rng.choice([-1.0, 1.0]))
        self.max_kpa, self.period_s, self.ramp_s = max_kpa, period_s, ramp_s

    def __call__(self, t: float) -> np.ndarray:
        a = self.amplitude * _smooth(t / self.ramp_s)
        ang = self.phase0 + self.sign * 2 * math.pi * t / self.period_s
        return net_to_chambers(a * np.array([math.cos(ang), math.sin(ang)]), self.max_kpa)


class RandomWalkPath:
    """A slow random walk of the net command (`speed` of full scale per square-root second),
    reflected inside the unit square; knots every `dt` s, linearly interpolated."""

    def __init__(self, rng: np.random.Generator, max_kpa: float, speed: float = 0.25, dt: float = 0.05) -> None:
        self.walker = np.random.default_rng(int(rng.integers(2**63)))
        self.knots: list[np.ndarray] = [np.zeros(2)]
        self.max_kpa, self.speed, self.dt = max_kpa, speed, dt

    def _knot(self, i: int) -> np.ndarray:
        while len(self.knots) <= i:
            nxt = self.knots[-1] + self.walker.normal(0.0, self.speed * math.sqrt(self.dt), 2)
            nxt = np.where(nxt > 1, 2 - nxt, nxt)
            nxt = np.where(nxt < -1, -2 - nxt, nxt)
            self.knots.append(np.clip(nxt, -1, 1))
        return self.knots[i]

    def __call__(self, t: float) -> np.ndarray:
        i = int(t // self.dt)
        w = (t - i * self.dt) / self.dt
        return net_to_chambers((1 - w) * self._knot(i) + w * self._knot(i + 1), self.max_kpa)


TRAJECTORIES: dict[str, Callable[[np.random.Generator, float], PressurePath]] = {
    "sweep": SweepPath,
    "circle": CirclePath,
    "random_walk": RandomWalkPath,
}


class MovingTarget:
    """A shadow finger following a scripted pressure path in lockstep with the controlled one."""

    def __init__(self, shadow: FingerSim, path: PressurePath) -> None:
        self.shadow = shadow
        self.path = path
        shadow.reset(seed=0)
        p0 = path(0.0)
        if np.any(p0 > 0):
            shadow.settle_at(p0, SETTLE_S)
        self.current = _read_target(shadow)

    def advance(self, n_steps: int) -> Target:
        """Advance by `n_steps` physics steps; the command is the path at the start of each frame."""
        self.shadow.set_pressure_command(self.path(self.shadow.time_s))
        self.shadow.step(n_steps)
        self.current = _read_target(self.shadow)
        return self.current
