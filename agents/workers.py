"""A Stable-Baselines3 `VecEnv` whose worker processes each step several envs.

    from stable_baselines3.common.env_util import make_vec_env
    from agents.workers import GroupedSubprocVecEnv
    venv = make_vec_env("softfinger_env:SoftFingerReach-v0", n_envs=8, seed=0, vec_env_cls=GroupedSubprocVecEnv)

SB3's `SubprocVecEnv` runs one process an env; with more envs than cores the processes
take turns and each turn costs (`softfinger_env.envs.workers`, where the Gymnasium
vector env of the same design is measured). Here each worker runs its share of the
envs as SB3's own `DummyVecEnv`, so the auto-reset, `terminal_observation`,
`TimeLimit.truncated`, `reset_infos`, seeds and options are SB3's; this class splits
the calls between the workers and joins their answers in env order. An exception an
env raises is raised again here (same type, the worker's traceback as a note); a
worker that dies raises a RuntimeError naming it and its envs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import concatenate, create_empty_array
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnvIndices

from softfinger_env.envs.workers import WorkerPool, check_num_workers, serve, split_envs, transportable_error


def _worker(group: range, env_fns: CloudpickleWrapper, pipe: Any, parent_pipe: Any) -> None:
    """Serve the envs `group` (global indices) made by `env_fns`, as one DummyVecEnv."""
    parent_pipe.close()
    try:
        venv = DummyVecEnv(env_fns.var)
    except Exception as exc:  # noqa: BLE001  (sent to the main process, which raises it)
        pipe.send((False, transportable_error(exc)))
        return
    pipe.send((True, (venv.observation_space, venv.action_space)))

    def handle(command: str, data: Any) -> Any:
        if command == "step":
            return _step(venv, data)
        if command == "reset":
            venv._seeds, venv._options = data  # SB3's VecEnv.reset reads (and clears) them
            return venv.reset(), list(venv.reset_infos)
        if command == "render":
            return [env.render() for env in venv.envs]
        if command == "get_attr":
            return venv.get_attr(*data)
        if command == "has_attr":
            return venv.has_attr(data)
        if command == "set_attr":
            return venv.set_attr(*data)
        if command == "env_method":
            name, args, kwargs, indices = data
            return venv.env_method(name, *args, indices=indices, **kwargs)
        if command == "is_wrapped":
            return venv.env_is_wrapped(*data)
        raise ValueError(f"unknown command {command!r}")

    serve(pipe, handle, venv.close)


def _step(venv: DummyVecEnv, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, list[dict[str, Any]], list[dict[str, Any]]]:
    """`DummyVecEnv.step` of the worker's envs without its copies: the auto-reset, the
    `terminal_observation` and `TimeLimit.truncated` as SB3 makes them, and the infos
    the envs made this step (the pipe copies them, so DummyVecEnv's deepcopy of every
    info would be a second copy)."""
    obs_list, rewards, dones, infos = [], [], [], []
    for i, env in enumerate(venv.envs):
        obs, reward, terminated, truncated, info = env.step(actions[i])
        done = terminated or truncated
        info["TimeLimit.truncated"] = truncated and not terminated
        if done:
            info["terminal_observation"] = obs
            obs, venv.reset_infos[i] = env.reset()
        obs_list.append(obs)
        rewards.append(reward)
        dones.append(done)
        infos.append(info)
    # Stacked in the space's dtypes, as DummyVecEnv's buffers hold them.
    obs = concatenate(venv.observation_space, obs_list, create_empty_array(venv.observation_space, len(obs_list)))
    return obs, np.array(rewards, dtype=np.float32), np.array(dones, dtype=bool), infos, list(venv.reset_infos)


def _concat(space: spaces.Space, parts: list[Any]) -> Any:
    """Batched observations of consecutive groups of envs, joined along the env axis."""
    if isinstance(space, spaces.Dict):
        return {k: _concat(space[k], [p[k] for p in parts]) for k in space.spaces}
    if isinstance(space, spaces.Tuple):
        return tuple(_concat(s, [p[i] for p in parts]) for i, s in enumerate(space.spaces))
    return np.concatenate(parts)


class GroupedSubprocVecEnv(VecEnv):
    """`len(env_fns)` envs in `num_workers` processes (default: one per CPU this process
    may run on, at most one an env), contiguous groups, the first ones one env larger
    where the split is uneven. `start_method`: multiprocessing's ("forkserver" by
    default: a fork of a process that has rendered would inherit its GL context).
    After an env raised in a step or reset, the next step is refused until `reset()`
    (the envs before it in that call moved on, the rest did not)."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], num_workers: int | None = None,
                 start_method: str | None = "forkserver") -> None:
        env_fns = list(env_fns)
        if not env_fns:
            raise ValueError("GroupedSubprocVecEnv needs at least one env function, got none")
        n = len(env_fns)
        self.num_workers = check_num_workers(num_workers, n)
        self.groups = split_envs(n, self.num_workers)
        self.waiting = False
        self.closed = False
        self._needs_reset: str | None = None
        self._pool = WorkerPool(_worker, self.groups, lambda g: (CloudpickleWrapper([env_fns[i] for i in g]),),
                                start_method, True, "GroupedSubprocVecEnv", "env")
        observation_space, action_space = self._pool.first_answers[0]
        for w, sp in enumerate(self._pool.first_answers):
            if sp != (observation_space, action_space):
                self._pool.stop(terminate=True)
                raise RuntimeError(f"GroupedSubprocVecEnv: {self._pool.who(w)}'s spaces {sp} are not worker 0's "
                                   f"{(observation_space, action_space)}")
        super().__init__(n, observation_space, action_space)

    @property
    def processes(self) -> list[Any]:
        """The worker processes (`multiprocessing.Process`), one a group of envs."""
        return self._pool.processes

    def _split(self, indices: VecEnvIndices) -> tuple[list[int], dict[int, list[int]]]:
        """The envs `indices` names, in order (negative ones from the end, as a list
        index), and each worker's local indices of them."""
        wanted = []
        for i in self._get_indices(indices):
            i = int(i)
            j = i + self.num_envs if i < 0 else i
            if not 0 <= j < self.num_envs:
                raise IndexError(f"env index {i} is out of range for {self.num_envs} envs")
            wanted.append(j)
        local: dict[int, list[int]] = {}
        for i in wanted:
            w = next(w for w, g in enumerate(self.groups) if i in g)
            local.setdefault(w, []).append(i - self.groups[w].start)
        return wanted, local

    def _per_env(self, command: str, indices: VecEnvIndices, make_data: Callable[[list[int]], Any]) -> list[Any]:
        wanted, local = self._split(indices)
        answers = self._pool.ask(command, {w: make_data(ix) for w, ix in local.items()})
        by_env = {self.groups[w].start + i: v for w, ix in local.items() for i, v in zip(ix, answers[w])}
        return [by_env[i] for i in wanted]

    # ------------------------------------------------------------------ the VecEnv API
    def step_async(self, actions: np.ndarray) -> None:
        if self._needs_reset:
            raise RuntimeError(f"GroupedSubprocVecEnv: {self._needs_reset}, so some envs moved on and others did not; "
                               "reset() before the next step")
        if len(actions) != self.num_envs:
            raise ValueError(f"expected {self.num_envs} actions, got {len(actions)}")
        self._pool.send("step", {w: actions[g.start:g.stop] for w, g in enumerate(self.groups)})
        self.waiting = True

    def step_wait(self) -> tuple[Any, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        self.waiting = False
        try:
            answers = self._pool.collect(list(range(self.num_workers)))
        except Exception:
            self._needs_reset = "an env raised in step"
            raise
        obs, rews, dones, infos, reset_infos = zip(*(answers[w] for w in range(self.num_workers)))
        self.reset_infos = [r for part in reset_infos for r in part]
        return (_concat(self.observation_space, list(obs)), np.concatenate(rews), np.concatenate(dones),
                [i for part in infos for i in part])

    def reset(self) -> Any:
        try:
            answers = self._pool.ask("reset", {w: ([self._seeds[i] for i in g], [self._options[i] for i in g])
                                               for w, g in enumerate(self.groups)})
        except Exception:
            self._needs_reset = "an env raised in reset"
            raise
        self._needs_reset = None
        obs = [answers[w][0] for w in range(self.num_workers)]
        self.reset_infos = [r for w in range(self.num_workers) for r in answers[w][1]]
        self._reset_seeds()
        self._reset_options()
        return _concat(self.observation_space, obs)

    def close(self) -> None:
        if self.closed:
            return
        if self.waiting:
            try:
                self.step_wait()
            except Exception:  # noqa: BLE001  (closing regardless)
                pass
        self._pool.stop()
        self.closed = True

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            return [None] * self.num_envs
        answers = self._pool.ask("render", dict.fromkeys(range(self.num_workers)))
        return [img for w in range(self.num_workers) for img in answers[w]]

    def has_attr(self, attr_name: str) -> bool:
        return all(self._pool.ask("has_attr", dict.fromkeys(range(self.num_workers), attr_name)).values())

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._per_env("get_attr", indices, lambda ix: (attr_name, ix))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        _, local = self._split(indices)
        self._pool.ask("set_attr", {w: (attr_name, value, ix) for w, ix in local.items()})

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any) -> list[Any]:
        return self._per_env("env_method", indices, lambda ix: (method_name, method_args, method_kwargs, ix))

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return self._per_env("is_wrapped", indices, lambda ix: (wrapper_class, ix))

    def __del__(self) -> None:
        if not getattr(self, "closed", True) and hasattr(self, "_pool"):
            try:
                self._pool.stop(terminate=True)
            except Exception:  # noqa: BLE001  (interpreter shutdown)
                pass


def subprocess_vec_env(n_envs: int, num_workers: int | None = None) -> tuple[type[VecEnv], dict[str, Any]]:
    """The VecEnv class and keywords for `n_envs` envs in worker processes (SB3's
    `make_vec_env` takes both): `num_workers` processes (default: one per CPU this
    process may run on, at most one an env); `GroupedSubprocVecEnv` where that is fewer
    than the envs, else SB3's own `SubprocVecEnv`, one process an env. Both start by
    "forkserver"."""
    from stable_baselines3.common.vec_env import SubprocVecEnv

    workers = check_num_workers(num_workers, n_envs)
    if workers < n_envs:
        return GroupedSubprocVecEnv, {"num_workers": workers, "start_method": "forkserver"}
    return SubprocVecEnv, {"start_method": "forkserver"}


__all__ = ["GroupedSubprocVecEnv", "subprocess_vec_env"]
