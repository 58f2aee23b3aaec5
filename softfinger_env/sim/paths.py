"""Pressure paths: chamber pressures as functions of time, and the net-command mapping.

A path is any callable `t (s) -> pressures (4,) kPa` (up, down, left, right). The
same family serves the environments (Track's scripted targets) and dataset
collection (the paper's bending processes), so both move the finger the same way.

The *net command* (x, y) in [-1, 1]^2 is the bending asked for in units of P_max:
x = (right - left) / P_max, y = (down - up) / P_max, x right and y down as in the
base frame. `net_to_chambers` splits it onto one chamber per axis, never two
opposing ones.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np


class PressurePath(Protocol):
    def __call__(self, t: float) -> np.ndarray: ...


def net_to_chambers(net: np.ndarray, max_kpa: float) -> np.ndarray:
    """Chamber pressures (up, down, left, right) from a net command (x: right+, y: down+) in [-1, 1]^2."""
    x, y = float(np.clip(net[0], -1, 1)), float(np.clip(net[1], -1, 1))
    return max_kpa * np.array([max(-y, 0.0), max(y, 0.0), max(-x, 0.0), max(x, 0.0)])


def rise_and_fall(u: float) -> float:
    """A cosine bump: 0 at u = 0, 1 at u = 1, 0 again at u = 2, with zero slope at all three."""
    u = min(max(u, 0.0), 2.0)
    return 0.5 - 0.5 * math.cos(math.pi * u)


def cosine_ramp(u: float) -> float:
    """0 -> 1 as u goes 0 -> 1, with zero slope at both ends; 1 beyond."""
    return rise_and_fall(min(max(u, 0.0), 1.0))


class RampPath:
    """The chambers `chambers` rise together from 0 to `peak_kpa` over `ramp_s` and fall
    back over the next `ramp_s`: one of the paper's bending processes."""

    def __init__(self, chambers: tuple[int, ...], peak_kpa: float, ramp_s: float) -> None:
        self.chambers, self.peak, self.ramp_s = chambers, peak_kpa, ramp_s

    def __call__(self, t: float) -> np.ndarray:
        p = np.zeros(4)
        p[list(self.chambers)] = self.peak * rise_and_fall(t / self.ramp_s)
        return p


class LissajousPath:
    """net(t) = (a_x sin(2 pi f_x t + p_x), a_y sin(2 pi f_y t + p_y)): a slow, smooth
    curve over the whole command square, amplitudes 0.4-1, frequencies 0.1-0.25 Hz."""

    def __init__(self, rng: np.random.Generator, max_kpa: float) -> None:
        self.amp = rng.uniform(0.4, 1.0, 2)
        self.freq = rng.uniform(0.1, 0.25, 2)
        self.phase = rng.uniform(0.0, 2 * math.pi, 2)
        self.max_kpa = max_kpa

    def __call__(self, t: float) -> np.ndarray:
        net = self.amp * np.sin(2 * math.pi * self.freq * t + self.phase)
        return net_to_chambers(net, self.max_kpa)


class SweepPath:
    """Out to each direction (up, down, left, right) and back to rest, in turn:
    `leg_s` out, `leg_s` back, amplitude 50-100 % of P_max drawn from `rng`."""

    NETS = (np.array([0.0, -1.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([1.0, 0.0]))

    def __init__(self, rng: np.random.Generator, max_kpa: float, leg_s: float = 1.25) -> None:
        self.amplitude = float(rng.uniform(0.5, 1.0))
        self.max_kpa, self.leg_s = max_kpa, leg_s

    def __call__(self, t: float) -> np.ndarray:
        k = int(t // (2 * self.leg_s)) % 4
        level = rise_and_fall((t % (2 * self.leg_s)) / self.leg_s)
        return net_to_chambers(self.amplitude * level * self.NETS[k], self.max_kpa)


class StarPath:
    """Out to each of the eight directions and back to rest, in turn: the four chamber
    directions (up, right, down, left), then the diagonals (up-right, down-right,
    down-left, up-left, two chambers at once); `leg_s` out, `leg_s` back, amplitude 60-100 %
    of P_max drawn from `rng` (a diagonal is the unit direction times it, 71 % per chamber)."""

    _D = math.sqrt(0.5)
    NETS = tuple(np.array(v) for v in ((0.0, -1.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0),
                                       (_D, -_D), (_D, _D), (-_D, _D), (-_D, -_D)))
    NAMES = ("up", "right", "down", "left", "up-right", "down-right", "down-left", "up-left")

    def __init__(self, rng: np.random.Generator, max_kpa: float, leg_s: float = 0.625) -> None:
        self.amplitude = float(rng.uniform(0.6, 1.0))
        self.max_kpa, self.leg_s = max_kpa, leg_s

    def leg(self, t: float) -> str:
        """The direction the path is out to (or coming back from) at time t."""
        return self.NAMES[int(t // (2 * self.leg_s)) % len(self.NETS)]

    def __call__(self, t: float) -> np.ndarray:
        k = int(t // (2 * self.leg_s)) % len(self.NETS)
        level = rise_and_fall((t % (2 * self.leg_s)) / self.leg_s)
        return net_to_chambers(self.amplitude * level * self.NETS[k], self.max_kpa)


class CirclePath:
    """The tip circles the rest axis: the net command turns at a constant rate (one turn
    per `period_s`, either way), amplitude 30-80 % of P_max, ramped in over `ramp_s`."""

    def __init__(self, rng: np.random.Generator, max_kpa: float, period_s: float = 4.0, ramp_s: float = 1.0) -> None:
        self.amplitude = float(rng.uniform(0.3, 0.8))
        self.phase0 = float(rng.uniform(0, 2 * math.pi))
        self.sign = float(rng.choice([-1.0, 1.0]))
        self.max_kpa, self.period_s, self.ramp_s = max_kpa, period_s, ramp_s

    def __call__(self, t: float) -> np.ndarray:
        a = self.amplitude * cosine_ramp(t / self.ramp_s)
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


class StepPath:
    """Random step commands, each held `hold_s` (drawn per step): the valve and bending
    transients a controller makes. A step is, with probability `corner_p`, a corner or
    edge of the command square at full pressure (each axis -1, 0 or +1, not both 0);
    otherwise the four chambers independently uniform in [0, P_max], which co-activates
    opposing chambers as no net command does. After `duration_s` the last command holds."""

    def __init__(self, rng: np.random.Generator, max_kpa: float, hold_s: tuple[float, float] = (0.15, 0.6),
                 corner_p: float = 0.3, duration_s: float = 60.0) -> None:
        switches, commands, t = [], [], 0.0
        while t < duration_s:
            if rng.random() < corner_p:
                net = rng.integers(-1, 2, 2)
                while not net.any():
                    net = rng.integers(-1, 2, 2)
                commands.append(net_to_chambers(net, max_kpa))
            else:
                commands.append(rng.uniform(0.0, max_kpa, 4))
            t += float(rng.uniform(*hold_s))
            switches.append(t)
        self.switch_s = np.array(switches)  # command k holds until switch_s[k]
        self.commands = np.array(commands)

    def __call__(self, t: float) -> np.ndarray:
        i = min(int(np.searchsorted(self.switch_s, t, side="right")), len(self.commands) - 1)
        return self.commands[i].copy()
