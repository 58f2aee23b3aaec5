"""Action parameterisations for learning agents.

    env = RelativePressure(gym.make("SoftFingerReach-v0"), max_step=0.1)

`RelativePressure` makes the action a change of the four pressure commands instead of
the commands themselves: command_t = clip(command_{t-1} + max_step * a_t, -1, 1) in the
environment's own action units (-1 = 0 kPa, +1 = P_max), starting each episode from
the command the environment starts at (0 kPa, or the settled command of
`options={"initial": "random"}`). A policy then holds a bend with a = 0 and removes an
error by pushing against it, the integral action that a finger of unknown stiffness and
payload needs, instead of learning the absolute pressures of every bend under every
disturbance. The observation gains `command` (4,): the current commands in action
units, the policy's own memory of where it is (the measured `pressure` lags the
command through the valve).

It is rl-zoo3's `env_wrapper` (`env_wrapper: agents.wrappers.RelativePressure` in a
hyperparameter YAML); policies trained through it are evaluated through it
(`agents.training.load_agent` records it, `agents.evaluation.make_env` applies it).
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from perception.labels import MARKER_SCALE_MM

from .checks import non_negative, positive


class RelativePressure(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Actions are changes of the chamber commands, `max_step` (action units) per step at most."""

    def __init__(self, env: gym.Env, max_step: float = 0.1) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, max_step=max_step)
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.observation_space, spaces.Dict):
            raise ValueError(f"RelativePressure needs a Dict observation space, got {env.observation_space!r}")
        self.max_step = positive("max_step", max_step, 2.0, "action units per step")
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = spaces.Dict({**env.observation_space.spaces,
                                              "command": spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)})
        self.command = -np.ones(4)

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {**obs, "command": self.command.astype(np.float32)}

    def reset(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        # The command the episode starts from: the env's (zero pressure, or a settled start).
        self.command = np.asarray(getattr(self.env.unwrapped, "_prev_action", -np.ones(4)), np.float64).copy()
        return self._obs(obs), info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, np.float64)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 4 finite changes of the commands, got {action!r}")
        self.command = np.clip(self.command + self.max_step * np.clip(a, -1.0, 1.0), -1.0, 1.0)
        obs, reward, terminated, truncated, info = self.env.step(self.command.astype(np.float32))
        return self._obs(obs), reward, terminated, truncated, info


class NetCommand(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """The action is the net command (x, y) in [-1, 1]^2 instead of four chamber
    commands: x = (right - left) / P_max, y = (down - up) / P_max, split onto one chamber
    per axis as the Reach targets, the Track paths and the scripted controllers split it
    (`softfinger_env.sim.paths.net_to_chambers`), never two opposing ones.

    Every Reach target is the rest shape of a net command in that square, so no target
    is out of reach; what goes is the redundancy of four commands for a two-dimensional
    bend (opposing chambers pressurised together bend the simulated finger exactly as
    their difference does), which halves what a policy must explore and keeps it in the regime the
    scripted controllers and the targets use.

        env = NetCommand(gym.make("SoftFingerReach-v0"))

    rl-zoo3's `env_wrapper: agents.wrappers.NetCommand`, alone or with the others."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ActionWrapper.__init__(self, env)
        space = env.action_space
        if not (isinstance(space, spaces.Box) and space.shape == (4,)
                and np.all(space.low == -1.0) and np.all(space.high == 1.0)):
            raise ValueError(f"NetCommand needs the environments' four chamber commands Box(-1, 1, (4,)), got {space!r}")
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def action(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be a net command of 2 finite numbers (x: right - left, y: down - up, "
                             f"in [-1, 1], values outside clipped), got {action!r}")
        from softfinger_env.sim.paths import net_to_chambers

        return (2.0 * net_to_chambers(a, 1.0) - 1.0).astype(np.float32)  # fractions of P_max; -1 = 0 kPa, +1 = P_max


class MarkerVelocity(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The observation gains `markers_velocity` (9,): the observed markers' change since
    the previous step times `scale` (observation units per step; 0 at reset), clipped to
    [-1, 1]. The environments' observation holds positions only, so a policy cannot tell
    a finger at rest from one swinging through the same pose: a tip payload makes the
    finger a lightly damped 2 Hz pendulum (31 g: still 2.3 mm wide 3 s after a step), which only a
    controller that sees the motion can damp (`ClosedLoopController(damping=...)`, the
    scripted counterpart). The default scale 5 maps 20 mm a step (600 mm/s at 30 Hz) to 1.

        env = MarkerVelocity(gym.make("SoftFingerReach-v0", randomize=True))

    rl-zoo3's `env_wrapper: agents.wrappers.MarkerVelocity`, alone or in a list with
    `RelativePressure`."""

    def __init__(self, env: gym.Env, scale: float = 5.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, scale=scale)
        gym.Wrapper.__init__(self, env)
        self.scale = positive("scale", scale)
        space = env.observation_space
        if not (isinstance(space, spaces.Dict) and "markers" in space.spaces):
            raise ValueError(f"MarkerVelocity needs a Dict observation with 'markers', got {space!r}")
        shape = space.spaces["markers"].shape
        velocity = spaces.Box(-1.0, 1.0, shape=shape, dtype=np.float32)
        self.observation_space = spaces.Dict({**space.spaces, "markers_velocity": velocity})
        self._previous: np.ndarray | None = None

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        markers = np.asarray(obs["markers"], np.float64)
        if self._previous is None or not (np.all(np.isfinite(markers)) and np.all(np.isfinite(self._previous))):
            velocity = np.zeros_like(markers)
        else:
            velocity = np.clip(self.scale * (markers - self._previous), -1.0, 1.0)
        self._previous = markers.copy()
        return {**obs, "markers_velocity": velocity.astype(np.float32)}

    def reset(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._previous = None
        return self._obs(obs), info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._obs(obs), reward, terminated, truncated, info


class ErrorIntegral(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The observation gains `error_integral` (9,): the running sum of the observed
    marker error (target - markers, each coordinate clipped to +-`clip_mm`) times
    `gain` per step, clipped to [-1, 1], restarted at each reset (whose observation
    holds its first error's term already). A memoryless policy cannot hold the
    integral a softer finger or a payload needs (the scripted loop's d +=
    gain * J^+ (target - markers)); handed it, it can act as a PI controller:
    feedforward from the target plus this integral. The clip keeps the large errors of
    the first steps, when the finger is still on its way, from winding it up: with the
    defaults a 1 mm error fills it in 50 steps (1.7 s at 30 Hz), 2 mm or more in 25.

        env = ErrorIntegral(gym.make("SoftFingerReach-v0", randomize=True))

    rl-zoo3's `env_wrapper: agents.wrappers.ErrorIntegral`, alone or with the others."""

    def __init__(self, env: gym.Env, gain: float = 2.0, clip_mm: float = 2.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, gain=gain, clip_mm=clip_mm)
        gym.Wrapper.__init__(self, env)
        self.gain = positive("gain", gain, 100.0, "per step, of the error in units of l = 100 mm")
        self.clip = positive("clip_mm", clip_mm, 100.0, "mm") / MARKER_SCALE_MM
        space = env.observation_space
        if not (isinstance(space, spaces.Dict) and {"markers", "target"} <= set(space.spaces)):
            raise ValueError(f"ErrorIntegral needs a Dict observation with 'markers' and 'target', got {space!r}")
        shape = space.spaces["markers"].shape
        self.observation_space = spaces.Dict({**space.spaces, "error_integral": spaces.Box(-1.0, 1.0, shape=shape,
                                                                                            dtype=np.float32)})
        self._sum = np.zeros(shape)

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        error = np.asarray(obs["target"], np.float64) - np.asarray(obs["markers"], np.float64)
        if np.all(np.isfinite(error)):  # a frame the sensor cannot read adds nothing
            self._sum = np.clip(self._sum + self.gain * np.clip(error, -self.clip, self.clip), -1.0, 1.0)
        return {**obs, "error_integral": self._sum.astype(np.float32)}

    def reset(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._sum = np.zeros_like(self._sum)
        return self._obs(obs), info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._obs(obs), reward, terminated, truncated, info


class PrecisionReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds `reward_precision = weight * exp(-marker_error_mm / scale_mm)` to the reward
    (and to `info`): a term that is flat far from the target and steep within a few
    `scale_mm` of it. The environments' reward, -marker_error_mm / 10 mm, pays the same
    0.1 a step for the last millimetre as for the first, so a policy that stops 3 mm
    short of a target (outside the 2 mm success threshold) loses little; measured on
    `sac-reach-net-command`'s nominal misses: 7 of 8 held the finger 2.4-5.0 mm from the
    perceived target while the CNN read it to within 0.9 mm. With the defaults the term
    is worth 0.37 a step at 2 mm, 0.61 at 1 mm and 1 on the target. It reads the true
    marker error in `info` (the reward's own input), never the observation.

        env = PrecisionReward(gym.make("SoftFingerReach-v0"), weight=1.0, scale_mm=2.0)

    rl-zoo3's `env_wrapper: agents.wrappers.PrecisionReward` (or with keywords,
    `{agents.wrappers.PrecisionReward: {scale_mm: 1.0}}`), alone or with the others."""

    def __init__(self, env: gym.Env, weight: float = 1.0, scale_mm: float = 2.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, weight=weight, scale_mm=scale_mm)
        gym.Wrapper.__init__(self, env)
        self.weight = positive("weight", weight, 100.0, "reward a step on the target")
        self.scale_mm = positive("scale_mm", scale_mm, 100.0, "mm")

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        error = info.get("marker_error_mm")
        if error is None or not np.isfinite(error):
            raise ValueError(f"PrecisionReward needs a finite info['marker_error_mm'] from the environment, got {error!r}")
        bonus = self.weight * float(np.exp(-float(error) / self.scale_mm))
        return obs, float(reward) + bonus, terminated, truncated, {**info, "reward_precision": bonus}


_TABLES: dict[str, Any] = {}


def _table(table: Any) -> Any:
    """A `SteadyStateTable` as given, or the nominal finger's, loaded from the path
    `table` (built and saved there if missing) or, for None, built once per process
    (about 10 s)."""
    from .scripted import SteadyStateTable

    if isinstance(table, SteadyStateTable):
        return table
    if isinstance(table, Mapping):
        return SteadyStateTable.from_dict(table)
    if table is not None and not isinstance(table, (str, os.PathLike)):
        raise ValueError(f"table must be a SteadyStateTable, its to_dict(), a path or None, got {table!r}")
    path = None if table is None else os.fspath(table)
    key = str(path)
    if key not in _TABLES:
        _TABLES[key] = SteadyStateTable.cached(path)
    return _TABLES[key]


def _spec_table(table: Any) -> Any:
    """`table` as `env.spec` records it, in JSON types (`EnvSpec.to_json`): a path as a
    string, a table object as its `to_dict()`, from which `_table` rebuilds it exactly."""
    from .scripted import SteadyStateTable

    if isinstance(table, SteadyStateTable):
        return table.to_dict()
    if isinstance(table, os.PathLike):
        return os.fspath(table)
    return table


class ResidualControl(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Residual policy learning on the scripted controllers: `agents.scripted.ClosedLoopController`
    (the calibrated map, the integral on the observed markers and the derivative
    `damping`) or, in mode `"feedforward"`, the map alone: the action corrects what the
    controller does instead of replacing it, and a = 0 is the controller exactly. Four
    ways to correct it (`mode`):

    - `"command"`: the environment receives clip(base + `scale` * a, -1, 1), `base` the
      controller's command (4,) for this step, which the observation gains as
      `base_action`. The controller's integral sees only the observed markers, so it
      removes any steady correction (measured: a constant a = (0.5, 0.5, -0.5, 0.5)
      ends an episode 0.001 mm from the target, as a = 0 does): this mode shapes the
      transients only, and cannot move where the loop settles.
    - `"target"`: the action (9,) moves the target the controller aims at by
      `target_mm` * a (mm, each marker coordinate), and the integral then drives the
      observed markers there. Where the perceived markers are biased, this is the
      correction the reward (the true marker error) asks for: aim off by the bias.
    - `"feedforward"`: as `"command"`, but `base` is the calibrated map's command alone
      (`agents.scripted.OpenLoopController`: no integral, no damping), so the policy's
      correction is what moves where the finger settles. With `agents.wrappers.ErrorIntegral`
      in the observation the policy can be the integral the controller leaves out: a = 0
      is the open loop, exact on the nominal finger, and the policy learns only what a
      payload, a stiffness or the sensor's bias changes (`scale` 0.75: 37.5 kPa a chamber,
      the correction a 30 % softer finger needs at a full bend with room to spare).
    - `"gains"`: the action (2,) schedules the controller's own gains at each step:
      gain * 2^a0 (half to twice `gain`, at most 1) on the integral and
      damping * (1 + a1) (0 to twice `damping`) on the derivative, so a = 0 is the
      controller as given. No fixed damping suits every finger (the benchmark: damping
      1.25 stills a payload's swing but differentiates the CNN's frame-to-frame error on
      the nominal finger and destabilises a 30 % softer one); a policy that reads the
      finger's response can choose it. `info` gains `gain` and `damping`.

    The controller is what already works (the map is exact on the nominal finger, the
    integral removes a payload's or a softer finger's error, the damping stills a
    payload's swing); the policy learns only what it gets wrong.

        env = ResidualControl(gym.make("SoftFingerReach-v0", randomize=True), mode="target")

    rl-zoo3's `env_wrapper: agents.wrappers.ResidualControl` (or with keywords,
    `{agents.wrappers.ResidualControl: {mode: target, table: runs/table.npz}}`). Wrap
    the environment's own absolute action (not `RelativePressure`). `table`: the
    controller's `SteadyStateTable` (or its `to_dict()`, as `env.spec` records it: about
    80 KB of JSON for the 21 x 21 table, so a path keeps the spec short), or a cache file
    of it, which vector-env workers
    share (None: built in each process, about 10 s). `uncertainty_floor_mm`: the
    controller's per-marker weighting (`ClosedLoopController`; None: equal weights, the
    controller of 0.8.0's residual runs). `action_cost` (reward per unit of mean squared
    correction, default 0: the environment's reward unchanged): adds
    `reward_residual = -action_cost * mean(a^2)` to the reward (and to `info`), so that a
    correction must earn its place; without it SAC's first updates move the policy off
    a = 0 before its critic has learnt what a correction is worth (measured in 0.8.0's
    and 0.11.0's runs, README "Agents")."""

    MODES = ("command", "feedforward", "target", "gains")
    # The modes whose action is added to a base command that the observation shows.
    _COMMAND_MODES = ("command", "feedforward")

    def __init__(self, env: gym.Env, mode: str = "command", scale: float = 0.2, target_mm: float = 5.0,
                 damping: float = 1.25, gain: float = 0.4, table: Any = None,
                 uncertainty_floor_mm: float | None = 0.25, action_cost: float = 0.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, mode=mode, scale=scale, target_mm=target_mm, damping=damping,
                                                 gain=gain, table=_spec_table(table),
                                                 uncertainty_floor_mm=uncertainty_floor_mm, action_cost=action_cost)
        gym.Wrapper.__init__(self, env)
        if mode not in self.MODES:
            raise ValueError(f"mode must be one of {list(self.MODES)}, got {mode!r}")
        self.scale = positive("scale", scale, 2.0, "action units")
        self.target_mm = positive("target_mm", target_mm, 100.0, "mm")
        self.action_cost = non_negative("action_cost", action_cost, "reward per unit of mean a^2")
        space = env.observation_space
        if not (isinstance(space, spaces.Dict) and {"markers", "target"} <= set(space.spaces)):
            raise ValueError(f"ResidualControl needs a Dict observation with 'markers' and 'target', got {space!r}")
        if "command" in space.spaces or env.action_space != env.unwrapped.action_space:
            raise ValueError("ResidualControl corrects the environment's own absolute command: wrap it inside "
                             f"action wrappers such as RelativePressure, not outside them "
                             f"(action space {env.action_space!r})")
        from .scripted import ClosedLoopController, OpenLoopController

        self.mode = mode
        # Built in every mode, so that its keywords are checked even where the open loop acts.
        closed = ClosedLoopController(_table(table), gain=gain, damping=damping, uncertainty_floor_mm=uncertainty_floor_mm)
        self.controller = OpenLoopController(closed.table) if mode == "feedforward" else closed
        if mode in self._COMMAND_MODES:
            self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
            self.observation_space = spaces.Dict({**space.spaces,
                                                  "base_action": spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)})
        else:
            self.action_space = spaces.Box(-1.0, 1.0, shape=(9 if mode == "target" else 2,), dtype=np.float32)
        self._gain, self._damping = closed.gain, closed.damping
        self._base = -np.ones(4)
        self._obs_in: dict[str, np.ndarray] | None = None  # the last observation; None until reset

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self._obs_in = obs
        if self.mode not in self._COMMAND_MODES:
            return obs
        self._base = np.asarray(self.controller.act(obs), np.float64)
        return {**obs, "base_action": self._base.astype(np.float32)}

    def reset(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.controller.reset(obs)
        return self._obs(obs), info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._obs_in is None:
            raise RuntimeError("ResidualControl: call reset() before step()")
        a = np.asarray(action, np.float64)
        n = self.action_space.shape[0]
        if a.shape != (n,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be {n} finite corrections in [-1, 1] (mode {self.mode!r}), got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        if self.mode in self._COMMAND_MODES:
            base = self._base
            command = np.clip(base + self.scale * a, -1.0, 1.0)
        elif self.mode == "target":
            target = np.asarray(self._obs_in["target"], np.float64) + a * self.target_mm / MARKER_SCALE_MM
            aim = {**self._obs_in, "target": target}
            base = command = np.asarray(self.controller.act(aim), np.float64)
        else:
            self.controller.gain = min(self._gain * 2.0 ** a[0], 1.0)
            self.controller.damping = self._damping * (1.0 + a[1])
            base = command = np.asarray(self.controller.act(self._obs_in), np.float64)
        obs, reward, terminated, truncated, info = self.env.step(command.astype(np.float32))
        info["base_action"] = base.copy()
        if self.mode == "gains":
            info["gain"], info["damping"] = self.controller.gain, self.controller.damping
        info["reward_residual"] = -self.action_cost * float(np.mean(a ** 2))
        return self._obs(obs), float(reward) + info["reward_residual"], terminated, truncated, info
