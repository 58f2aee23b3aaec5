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

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class RelativePressure(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Actions are changes of the chamber commands, `max_step` (action units) per step at most."""

    def __init__(self, env: gym.Env, max_step: float = 0.1) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, max_step=max_step)
        gym.Wrapper.__init__(self, env)
        if not (np.isfinite(max_step) and 0.0 < max_step <= 2.0):
            raise ValueError(f"max_step must be in (0, 2] (action units per step), got {max_step!r}")
        if not isinstance(env.observation_space, spaces.Dict):
            raise ValueError(f"RelativePressure needs a Dict observation space, got {env.observation_space!r}")
        self.max_step = float(max_step)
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
