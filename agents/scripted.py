"""Scripted controllers for the softfinger environments, with Stable-Baselines3's
`predict(obs, state, episode_start, deterministic)` interface, so benchmarks, demos and
`evaluate_policy` drive them exactly as they drive a trained policy:

- `OpenLoopController`: a calibrated map from target curve to pressures (the nominal
  finger's steady states, inverted), never looking at the sensor;
- `ClosedLoopController`: the same map plus an integral term on the observed markers
  (whatever `obs["markers"]` holds: ground truth in `obs_mode="state"`, the CNN's
  estimate in `obs_mode="perception"`), with look-ahead for moving targets.

    table = SteadyStateTable.build()                       # 21 x 21 steady states, ~10 s
    ctrl = ClosedLoopController(table)
    obs, info = env.reset(seed=0)
    action, state = ctrl.predict(obs)                      # state: the controller's memory
    obs, *_ = env.step(action)
    action, state = ctrl.predict(obs, state)               # episode_start=[True] resets it

`predict` takes one observation (a dict of 1-D arrays) or a batch (a vector env's dict
of (n, ...) arrays) and returns actions of the same batch shape. The controllers hold
no per-episode state themselves: it travels in `state` (an (n, 22) array), as a
recurrent SB3 policy's does.

The controllers command a net bend u in [-1, 1]^2 (x = (right - left) / P_max,
y = (down - up) / P_max, split onto one chamber per axis), the same square the Reach
targets are drawn from.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from .checks import non_negative, positive
from perception.files import atomic_write_bytes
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

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the table as .npz (atomically)."""
        import io

        buf = io.BytesIO()
        np.savez(buf, grid=self.grid, markers=self.markers, max_kpa=np.float64(self.max_kpa))
        return atomic_write_bytes(path, buf.getvalue())

    def to_dict(self) -> dict[str, object]:
        """The table as JSON types (what `from_dict` reads back exactly): how a wrapper
        records it in `env.spec`, which must be JSON."""
        return {"grid": self.grid.tolist(), "markers": self.markers.tolist(), "max_kpa": float(self.max_kpa)}

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> SteadyStateTable:
        """`to_dict`'s inverse, checked as `load` checks a file."""
        try:
            grid = np.asarray(d["grid"], np.float64)
            markers = np.asarray(d["markers"], np.float64)
            max_kpa = float(d["max_kpa"])  # type: ignore[arg-type]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a steady-state table: expected grid, markers and max_kpa ({exc})") from exc
        return cls._checked(grid, markers, max_kpa, "table dict")

    @classmethod
    def _checked(cls, grid: np.ndarray, markers: np.ndarray, max_kpa: float, where: str) -> SteadyStateTable:
        n = len(grid)
        if grid.ndim != 1 or n < 2 or markers.shape != (n, n, 9):
            raise ValueError(f"{where}: not a steady-state table (grid {grid.shape}, markers {markers.shape}; "
                             "expected (n,) and (n, n, 9))")
        if not (np.all(np.isfinite(grid)) and np.all(np.diff(grid) > 0)):
            raise ValueError(f"{where}: a steady-state table needs a finite increasing grid, got {grid.tolist()}")
        if not np.all(np.isfinite(markers)):
            bad = np.argwhere(~np.isfinite(markers))[0].tolist()
            raise ValueError(f"{where}: a steady-state table needs finite markers, got {markers[tuple(bad)]} at "
                             f"[iy, ix, k] = {bad}")
        if not (np.isfinite(max_kpa) and max_kpa > 0):
            raise ValueError(f"{where}: max_kpa must be a finite number > 0 (kPa), got {max_kpa!r}")
        return cls(grid, markers, max_kpa)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SteadyStateTable:
        with np.load(Path(path)) as z:
            grid, markers, max_kpa = z["grid"], z["markers"], float(z["max_kpa"])
        return cls._checked(grid, markers, max_kpa, str(path))

    @classmethod
    def cached(cls, path: str | os.PathLike[str] | None, finger: FingerConfig | None = None) -> SteadyStateTable:
        """Load the table at `path`, or build it (nominal finger) and save it there."""
        if path is not None and Path(path).exists():
            return cls.load(path)
        table = cls.build(finger)
        if path is not None:
            table.save(path)
        return table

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

    def invert(self, target: np.ndarray, iterations: int = 20, u0: np.ndarray | None = None) -> np.ndarray:
        """The net command whose steady state is nearest `target` (9,): Gauss-Newton on
        the interpolated table from `u0` (a previous solution, for a target that moved
        a little) or else from the best grid point."""
        if u0 is not None and np.all(np.isfinite(u0)):
            u = np.clip(np.asarray(u0, float), -1.0, 1.0)
        else:
            d = np.linalg.norm(self.markers - target, axis=-1)
            iy, ix = np.unravel_index(int(np.argmin(d)), d.shape)
            u = np.array([self.grid[ix], self.grid[iy]])
        for _ in range(iterations):
            step = np.linalg.lstsq(self.jacobian(u), target - self(u), rcond=None)[0]
            u = np.clip(u + step, -1.0, 1.0)
            if np.linalg.norm(step) < 1e-6:
                break
        return u


# The controller's memory, one row per environment: the feedforward command (2; NaN
# before the first step), the integral's offset to it (2), the previous target (9; NaN
# before the first step), the previous observed markers (9; NaN before the first step).
_U, _D, _PREV, _PREV_M = slice(0, 2), slice(2, 4), slice(4, 13), slice(13, 22)
STATE_SIZE = 22


def _batch(obs: dict[str, np.ndarray], key: str) -> np.ndarray:
    return np.atleast_2d(np.asarray(obs[key], np.float64))


class OpenLoopController:
    """Feedforward only: the calibrated map's inverse of the target (or, with
    `lookahead_steps` > 0, of where a moving target will be that many control steps
    ahead, extrapolated from its last two observations), never looking at the sensor.

    The map is the nominal finger's steady states (`SteadyStateTable`), so the open
    loop is exact on the nominal finger at rest and wrong wherever the finger differs
    from its model (payload, stiffness, pushes): the baseline the closed loops beat."""

    uses_sensor = False

    def __init__(self, table: SteadyStateTable, lookahead_steps: float = 0.0) -> None:
        self.lookahead_steps = non_negative("lookahead_steps", lookahead_steps, "control steps")
        self.table, self.max_kpa = table, table.max_kpa

    def initial_state(self, n: int = 1) -> np.ndarray:
        state = np.zeros((n, STATE_SIZE))
        state[:, _U] = np.nan
        state[:, _PREV] = np.nan
        state[:, _PREV_M] = np.nan
        return state

    def predict(self, obs: dict[str, np.ndarray], state: np.ndarray | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """SB3's interface: (actions, state). `state` None or `episode_start` True
        starts a row afresh."""
        single = np.asarray(obs["target"]).ndim == 1
        target = _batch(obs, "target")
        n = len(target)
        state = self.initial_state(n) if state is None else np.array(state, np.float64, copy=True).reshape(n, STATE_SIZE)
        if episode_start is not None:
            state[np.asarray(episode_start, bool).reshape(n)] = self.initial_state(1)
        actions = np.zeros((n, 4), np.float32)
        for i in range(n):
            prev = state[i, _PREV]
            held = np.array_equal(target[i], prev) and np.all(np.isfinite(state[i, _U]))
            if not held:  # a held target keeps its inverse: Reach inverts once an episode
                aim = target[i] + self.lookahead_steps * (target[i] - prev) if np.all(np.isfinite(prev)) else target[i]
                state[i, _U] = self.table.invert(aim, u0=state[i, _U])
            previous = state[i, _PREV_M].copy()
            self._feedback(obs, i, state[i])
            state[i, _PREV] = target[i]
            u = np.clip(state[i, _U] + state[i, _D] + self._damping(obs, i, state[i], previous), -1.0, 1.0)
            actions[i] = pressure_to_action(net_to_chambers(u, self.max_kpa), self.max_kpa)
        return (actions[0] if single else actions), state

    def _feedback(self, obs: dict[str, np.ndarray], i: int, row: np.ndarray) -> None:
        """The open loop has none."""

    def _damping(self, obs: dict[str, np.ndarray], i: int, row: np.ndarray, previous: np.ndarray) -> np.ndarray | float:
        """The open loop has none."""
        return 0.0

    # One environment, no state to carry by hand.
    def reset(self, obs: dict[str, np.ndarray] | None = None) -> None:
        self._state: np.ndarray | None = None

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        action, self._state = self.predict(obs, getattr(self, "_state", None))
        return action

    @property
    def u(self) -> np.ndarray:
        """The net command of the last `act` (one environment): feedforward plus integral, without
        `ClosedLoopController`'s damping term, which acts on that step's output only."""
        s = getattr(self, "_state", None)
        return np.zeros(2) if s is None else np.clip(s[0, _U] + s[0, _D], -1.0, 1.0)


class ClosedLoopController(OpenLoopController):
    """The calibrated map plus an integral term on the observed marker error, mapped to
    the command through the map's local Jacobian (least squares):
    d += gain * w * J(u)^+ (target - markers) every step, command = map^-1(target) + d
    (clipped to the command square, the integral with it: no wind-up).

    `moving_mm` (None: off) integrates mostly once the finger has settled: the step is
    weighed by 1 / (1 + (s / moving_mm)^2), s the observed markers' change since the
    previous step (norm over the three, mm). Integrating the error of a finger still on
    its way overshoots, and a finger slowed by a payload is on its way for long: with
    the gate the loop takes a gain of 0.4 where without it 0.3 already diverged under
    20 g (measured on 30 episodes, true markers: 100 % vs 0 %; the ungated 0.15 that
    stays stable reached 53 %). Default 0.66 mm a step = 20 mm/s at 30 Hz, chosen on
    seeds 0-29 among 5, 10, 20 and 50 mm/s.

    `lookahead_steps` aims the feedforward at where a moving target will be (see
    `OpenLoopController`); the integral then removes what the map gets wrong.

    `trust_mm` (None: off) weighs each step by the sensor's own predicted error, where
    the observation has one (`obs["uncertainty"]`, perception models with an
    uncertainty head): w = trust^2 / (trust^2 + s^2), s the predicted RMS error of the
    tip marker in mm. A frame the CNN says it cannot read moves the command little,
    so the loop holds what feedforward and the integral have reached; w = 1 without it.
    A non-finite reading moves nothing.

    The least squares of the integral and of the damping term weighs each marker
    (`row_weights`): `marker_weights` (default equal) and, where the observation predicts
    each marker's error (perception models with an uncertainty head), by
    floor^2 / (floor^2 + s_k^2), s_k marker k's predicted RMS error in mm and floor
    `uncertainty_floor_mm` (None: equal weights). Where the tip section leaves the
    camera's sight at large bends the CNN's tip estimate is the most wrong and its
    predicted error the largest (README, Perception); weighed down, the markers it reads
    well set where the loop settles. Chosen on Reach seeds 300000-300029 with loop-A, all
    seven benchmark conditions (benchmarks/marker_weights.py): summed success 466 %
    with equal weights, 537 / 537 / 526 % at floors 0.1 / 0.25 / 0.5 mm (nominal 70 ->
    87 %, stiffness -30 % 40 -> 53 %, push 63 -> 80 % at 0.25). True markers (no
    uncertainty entry) keep equal weights.

    `damping` (0: off) adds a derivative term to the command, not to the integral:
    command -= damping * J(u)^+ (markers - previous markers), the command that would
    have made the markers' change over the last control step, against the motion. A
    tip payload makes the finger a lightly damped pendulum (measured: 31 g swings at
    2 Hz, still 2.3 mm wide 3 s after a step; without a payload the tip is within
    0.1 mm of rest after 0.65 s), and
    neither the integral nor the map damps it: under `randomize=True` (payload 0-50 g,
    stiffness 0.7-1.3, pushes, light) the loop on true markers reaches 63 % of Reach
    targets with damping 0 and 96 % with 1.25 (seeds 0-99); 1.25 keeps the nominal
    finger and stiffness 0.7 and 1.3 at 100 % (40 seeds each), 1.5 already loses
    stiffness 0.7 (75 %) and 2.0 the nominal finger (42 %). On perceived markers the
    CNN's frame-to-frame error is differentiated too: see the README's benchmark."""

    uses_sensor = True

    def __init__(self, table: SteadyStateTable, gain: float = 0.4, trust_mm: float | None = None,
                 lookahead_steps: float = 0.0, moving_mm: float | None = 0.66, damping: float = 0.0,
                 marker_weights: tuple[float, float, float] | None = None,
                 uncertainty_floor_mm: float | None = 0.25) -> None:
        super().__init__(table, lookahead_steps)
        if marker_weights is None:
            marker_weights = (1.0, 1.0, 1.0)
        want = f"marker_weights must be three finite numbers >= 0, not all 0, got {marker_weights!r}"
        if isinstance(marker_weights, (str, bytes)) or not hasattr(marker_weights, "__len__") or len(marker_weights) != 3:
            raise ValueError(want)
        try:
            mw = [non_negative(f"marker_weights[{k}]", v) for k, v in enumerate(marker_weights)]
        except ValueError as exc:
            raise ValueError(f"{want} ({exc})") from None
        if not any(v > 0 for v in mw):
            raise ValueError(want)
        self.marker_weights = tuple(mw)
        self.uncertainty_floor_mm = (None if uncertainty_floor_mm is None
                                     else positive("uncertainty_floor_mm", uncertainty_floor_mm, unit="mm; None: equal weights"))
        self.damping = non_negative("damping", damping)
        self.gain = positive("gain", gain, 1.0)
        self.trust_mm = None if trust_mm is None else positive("trust_mm", trust_mm, unit="mm; None: off")
        self.moving_mm = None if moving_mm is None else positive("moving_mm", moving_mm, unit="mm a step; None: off")

    def weight(self, obs: dict[str, np.ndarray], i: int = 0) -> float:
        """The weight w of this step's correction (1 without `trust_mm` or an uncertainty entry)."""
        if self.trust_mm is None or "uncertainty" not in obs:
            return 1.0
        s = float(_batch(obs, "uncertainty")[i, -1]) * MARKER_SCALE_MM
        return self.trust_mm**2 / (self.trust_mm**2 + s**2)

    def row_weights(self, obs: dict[str, np.ndarray], i: int = 0) -> np.ndarray:
        """The least squares' weight of each of the 9 marker coordinates: `marker_weights`,
        and with `uncertainty_floor_mm` each marker's multiplied by floor^2 / (floor^2 + s^2),
        s its predicted RMS error in mm (where the observation has an uncertainty entry;
        NaN everywhere if any s is not finite, and the step then moves nothing). Only the
        weights' ratios matter: equal uncertainties give the unweighted least squares."""
        w = np.asarray(self.marker_weights, np.float64)
        if self.uncertainty_floor_mm is not None and "uncertainty" in obs:
            s = _batch(obs, "uncertainty")[i] * MARKER_SCALE_MM
            if s.shape != (3,):
                raise ValueError(f"obs['uncertainty'] must hold one value per marker (3,), got {s.shape}")
            if not np.all(np.isfinite(s)):
                return np.full(9, np.nan)
            w = w * self.uncertainty_floor_mm**2 / (self.uncertainty_floor_mm**2 + s**2)
        return np.repeat(w, 3)

    def _solve(self, obs: dict[str, np.ndarray], i: int, u: np.ndarray, markers_change: np.ndarray) -> np.ndarray:
        """The command change (2,) whose markers' change best matches `markers_change`
        (9,), by least squares on the map's Jacobian at u with `row_weights`."""
        r = np.sqrt(self.row_weights(obs, i))
        if not np.all(np.isfinite(r)):
            return np.zeros(2)
        return np.linalg.lstsq(self.table.jacobian(u) * r[:, None], markers_change * r, rcond=None)[0]

    def settle_weight(self, markers: np.ndarray, previous: np.ndarray) -> float:
        """The gate 1 / (1 + (s / moving_mm)^2) of markers (9,) after `previous` (9,; NaN: none yet)."""
        if self.moving_mm is None or not np.all(np.isfinite(previous)) or not np.all(np.isfinite(markers)):
            return 1.0
        s = float(np.linalg.norm(markers - previous)) * MARKER_SCALE_MM
        return 1.0 / (1.0 + (s / self.moving_mm) ** 2)

    def _feedback(self, obs: dict[str, np.ndarray], i: int, row: np.ndarray) -> None:
        markers = _batch(obs, "markers")[i]
        error = _batch(obs, "target")[i] - markers
        w = self.weight(obs, i) * self.settle_weight(markers, row[_PREV_M])
        row[_PREV_M] = markers
        if not (np.all(np.isfinite(error)) and np.isfinite(w)):
            return
        u = np.clip(row[_U] + row[_D], -1.0, 1.0)
        du = self._solve(obs, i, u, error)
        row[_D] = np.clip(row[_U] + row[_D] + self.gain * w * du, -1.0, 1.0) - row[_U]

    def _damping(self, obs: dict[str, np.ndarray], i: int, row: np.ndarray, previous: np.ndarray) -> np.ndarray | float:
        if not self.damping:
            return 0.0
        markers = _batch(obs, "markers")[i]
        if not (np.all(np.isfinite(previous)) and np.all(np.isfinite(markers))):
            return 0.0
        u = np.clip(row[_U] + row[_D], -1.0, 1.0)
        return -self.damping * self._solve(obs, i, u, markers - previous)
