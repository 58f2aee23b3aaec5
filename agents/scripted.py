"""Scripted controllers for the softfinger environments: a steady-state lookup table
(feedforward, no feedback) and the same table with an integral term on the observed
markers (a closed loop: it acts on whatever `obs["markers"]` holds, ground truth in
`obs_mode="state"`, the CNN's estimate in `obs_mode="perception"`).

    table = SteadyStateTable.build()                       # 21 x 21 steady states, ~10 s
    ctrl = LookupIntegralController(table)
    obs, info = env.reset(seed=0); ctrl.reset(obs)
    obs, *_ = env.step(ctrl.act(obs))

The controllers command a net bend u in [-1, 1]^2 (x = (right - left) / P_max,
y = (down - up) / P_max, split onto one chamber per axis), the same square the Reach
targets are drawn from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.labels import MARKER_SCALE_MM
from softfinger_env.envs import pressure_to_action
from softfinger_env.sim.config import FingerConfig
from softfinger_env.sim.finger import FingerSim
from softfinger_env.sim.paths import net_to_chambers


@dataclass
class SteadyStateTable:
    """Steady-state markers over a grid of net commands: `markers[iy, ix]` (9,) in the
    observation's units (mm / 100) at u = (grid[ix], grid[iy])."""

    grid: np.ndarray  # (n,)
    markers: np.ndarray  # (n, n, 9)
    max_kpa: float = 100.0  # P_max of the finger the table was built on

    @classmethod
    def build(cls, finger: FingerConfig | None = None, n: int = 21) -> SteadyStateTable:
        """Simulate the nominal finger to rest at every grid command."""
        grid = np.linspace(-1.0, 1.0, n)
        out = np.zeros((n, n, 9))
        with FingerSim(finger) as sim:
            max_kpa = sim.max_pressure_kpa
            for iy, y in enumerate(grid):
                for ix, x in enumerate(grid):
                    sim.reset(seed=0)
                    sim.settle_to_rest(net_to_chambers(np.array([x, y]), sim.max_pressure_kpa))
                    m = sim.markers_mm()
                    out[iy, ix] = ((m[1:] - m[0]) / MARKER_SCALE_MM).ravel()
        return cls(grid, out, max_kpa)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of the markers at net command u."""
        g, n = self.grid, len(self.grid)
        x, y = np.clip(u, -1.0, 1.0)
        fx = (x - g[0]) / (g[1] - g[0])
        fy = (y - g[0]) / (g[1] - g[0])
        ix, iy = min(int(fx), n - 2), min(int(fy), n - 2)
        tx, ty = fx - ix, fy - iy
        m = self.markers
        return ((1 - tx) * (1 - ty) * m[iy, ix] + tx * (1 - ty) * m[iy, ix + 1]
                + (1 - tx) * ty * m[iy + 1, ix] + tx * ty * m[iy + 1, ix + 1])

    def jacobian(self, u: np.ndarray, h: float = 0.02) -> np.ndarray:
        """d markers / d u (9, 2) by central differences, one-sided at the square's edges."""
        cols = []
        for k in range(2):
            lo, hi = np.array(u, float), np.array(u, float)
            lo[k], hi[k] = max(u[k] - h, -1.0), min(u[k] + h, 1.0)
            cols.append((self(hi) - self(lo)) / max(hi[k] - lo[k], 1e-9))
        return np.stack(cols, axis=1)

    def invert(self, target: np.ndarray, iterations: int = 20) -> np.ndarray:
        """The net command whose steady state is nearest `target` (9,): the best grid
        point, refined by Gauss-Newton on the interpolated table."""
        d = np.linalg.norm(self.markers - target, axis=-1)
        iy, ix = np.unravel_index(int(np.argmin(d)), d.shape)
        u = np.array([self.grid[ix], self.grid[iy]])
        for _ in range(iterations):
            step = np.linalg.lstsq(self.jacobian(u), target - self(u), rcond=None)[0]
            u = np.clip(u + step, -1.0, 1.0)
            if np.linalg.norm(step) < 1e-6:
                break
        return u


class LookupController:
    """Feedforward only: command the table's inverse of the target and hold it."""

    def __init__(self, table: SteadyStateTable) -> None:
        self.table, self.max_kpa = table, table.max_kpa
        self.u = np.zeros(2)

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        self.u = self.table.invert(np.asarray(obs["target"], float))

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return pressure_to_action(net_to_chambers(self.u, self.max_kpa), self.max_kpa)


class LookupIntegralController(LookupController):
    """Feedforward from the table plus an integral term on the observed marker error,
    mapped to the command through the table's local Jacobian (least squares):
    u += gain * w * J(u)^+ (target - markers) every step.

    `trust_mm` (None: off) weighs each step by the sensor's own predicted error, where
    the observation has one (`obs["uncertainty"]`, perception models with an
    uncertainty head): w = trust^2 / (trust^2 + s^2), s the predicted RMS error of the
    tip marker in mm. A frame the CNN says it cannot read moves the command little,
    so the loop holds what feedforward and the integral have reached; w = 1 without it."""

    def __init__(self, table: SteadyStateTable, gain: float = 0.15, trust_mm: float | None = None) -> None:
        super().__init__(table)
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain must be in (0, 1], got {gain!r}")
        if trust_mm is not None and not (np.isfinite(trust_mm) and trust_mm > 0):
            raise ValueError(f"trust_mm must be a finite number > 0 or None, got {trust_mm!r}")
        self.gain = gain
        self.trust_mm = trust_mm

    def weight(self, obs: dict[str, np.ndarray]) -> float:
        """The weight w of this step's correction (1 without `trust_mm` or an uncertainty entry)."""
        if self.trust_mm is None or "uncertainty" not in obs:
            return 1.0
        s = float(np.asarray(obs["uncertainty"])[-1]) * MARKER_SCALE_MM
        return self.trust_mm**2 / (self.trust_mm**2 + s**2)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        error = np.asarray(obs["target"], float) - np.asarray(obs["markers"], float)
        w = self.weight(obs)
        if np.all(np.isfinite(error)) and np.isfinite(w):  # a non-finite reading moves nothing
            du = np.linalg.lstsq(self.table.jacobian(self.u), error, rcond=None)[0]
            self.u = np.clip(self.u + self.gain * w * du, -1.0, 1.0)
        return super().act(obs)
