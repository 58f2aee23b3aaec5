"""Stable-Baselines3 vector environments observed through the CNN, batched.

    from agents.vec_env import make_perceived_sb3_vec
    venv = make_perceived_sb3_vec("SoftFingerReach-v0", n_envs=8, seed=0)   # worker processes, one per core
    model = SAC("MultiInputPolicy", venv)

Workers render (`obs_mode="image"`) and step the physics; `VecPerceived` runs the CNN
once per step over all their frames in this process, under `torch.inference_mode()`
(once more, over the ended episodes' last frames, on a step where episodes end),
and gives exactly the observations and infos of `obs_mode="perception"` (including
each `terminal_observation`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv, VecEnv, VecEnvWrapper

from agents.workers import GroupedSubprocVecEnv, subprocess_vec_env
from softfinger_env.envs.perceived import (DEFAULT_PERCEPTION_BACKEND, DEFAULT_PERCEPTION_MIRROR_AVERAGE, DEFAULT_PERCEPTION_MODEL, PERCEPTION_KWARGS, Perceiver,
                                          check_perception_settings)


class VecPerceived(VecEnvWrapper):
    """An SB3 `VecEnv` of softfinger envs in `obs_mode="image"`, observed through the CNN."""

    def __init__(self, venv: VecEnv, perception_model: str | os.PathLike[str] = DEFAULT_PERCEPTION_MODEL,
                 perception_threads: int = 0, perception_backend: str = DEFAULT_PERCEPTION_BACKEND,
                 perception_mirror_average: bool | None = DEFAULT_PERCEPTION_MIRROR_AVERAGE,
                 perception_filter: str | os.PathLike[str] | None = None) -> None:
        self.perceiver = Perceiver(perception_model, perception_threads, perception_backend, perception_mirror_average,
                                   perception_filter)
        super().__init__(venv, observation_space=self.perceiver.perceived_space(venv.observation_space, "VecPerceived"))
        self.perceiver.set_sub_env_max_kpa(venv.get_attr("max_kpa"), "VecPerceived")
        self.perceiver.check_sub_env_rates(venv.get_attr("control_dt_s"), "VecPerceived")

    def _unc(self, unc: np.ndarray, i: int) -> np.ndarray | None:
        return unc[i] if self.perceiver.has_uncertainty else None

    def reset(self) -> dict[str, np.ndarray]:
        obs, *_ = self.perceiver.perceive_batch(self.venv.reset(), reset=np.ones(self.num_envs, dtype=bool))
        return obs

    def step_wait(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[dict[str, Any]]]:
        obs, rewards, dones, infos = self.venv.step_wait()
        p = self.perceiver
        markers, probs, unc, ok, pressure, nov = p.read_batch(obs)
        # After an episode ends, obs is the next episode's first; the info belongs to the
        # last step, whose frame is terminal_observation["image"]: perceive those together.
        ended = [i for i in range(len(infos)) if dones[i] and "terminal_observation" in infos[i]]
        if ended:
            frames = {k: np.stack([infos[i]["terminal_observation"][k] for i in ended]) for k in self.venv.observation_space.spaces}
            l_markers, l_probs, l_unc, l_ok, l_pressure, l_nov = p.read_batch(frames)
        cnn = l_cnn = cnn_unc = l_cnn_unc = None
        if p.marker_filter is not None:
            cnn, l_cnn = markers, (l_markers if ended else None)
            cnn_unc, l_cnn_unc = unc, (l_unc if ended else None)
            # This step of every env's history: the last frame of an ended episode, the
            # next frame of the others; then the ended ones start afresh on their new first frame.
            step = [a.copy() for a in (markers, pressure, probs, ok, unc, nov)]
            if ended:
                for whole, last in zip(step, (l_markers, l_pressure, l_probs, l_ok, l_unc, l_nov)):
                    whole[ended] = last
            step_m, step_ok, step_unc = p.filter_step(*step)
            if ended:
                l_markers, l_ok, l_unc = step_m[ended], step_ok[ended], step_unc[ended]
            new = np.asarray(dones, dtype=bool)
            p.reset_filter(new)
            first_m, first_ok, first_unc = p.filter_step(markers, pressure, probs, ok, unc, nov, active=new)
            markers = np.where(new[:, None, None], first_m, step_m)
            ok = np.where(new, first_ok, step_ok)
            unc = np.where(new[:, None], first_unc, step_unc)
        obs = p.perceived(obs, markers, probs, unc)
        for i, info in enumerate(infos):
            if "markers_true_mm" in info and not dones[i]:
                info.update(Perceiver.info(markers[i], probs[i], info["markers_true_mm"], self._unc(unc, i), bool(ok[i]),
                                           None if cnn is None else cnn[i],
                                           None if cnn_unc is None else self._unc(cnn_unc, i)))
        if ended:
            last_obs = p.perceived(frames, l_markers, l_probs, l_unc)
            for j, i in enumerate(ended):
                infos[i]["terminal_observation"] = {k: v[j] for k, v in last_obs.items()}
                if "markers_true_mm" in infos[i]:
                    infos[i].update(Perceiver.info(l_markers[j], l_probs[j], infos[i]["markers_true_mm"],
                                                   self._unc(l_unc, j), bool(l_ok[j]), None if l_cnn is None else l_cnn[j],
                                                   None if l_cnn_unc is None else self._unc(l_cnn_unc, j)))
        return obs, rewards, dones, infos


class _Default:
    """A keyword's default, told apart from the same value given (`make_perceived_sb3_vec`
    takes perception keywords from its arguments or from env_kwargs)."""

    def __init__(self, value: Any) -> None:
        self.value = value

    def __repr__(self) -> str:
        return repr(self.value)


def _same_setting(key: str, a: Any, b: Any) -> bool:
    """Whether two values of a perception keyword say the same (a path as str or Path, a
    shipped name or its file)."""
    a, b = (os.fspath(v) if isinstance(v, os.PathLike) else v for v in (a, b))
    if a == b:
        return True
    if key in ("perception_model", "perception_filter") and isinstance(a, str) and isinstance(b, str):
        from perception.inference import resolve_weights
        from perception.temporal import same_filter

        try:
            if key == "perception_filter":
                return same_filter(a, b)
            return Path(resolve_weights(a)).resolve() == Path(resolve_weights(b)).resolve()
        except (OSError, ValueError):
            return False
    return False


def make_perceived_sb3_vec(
    env_id: str,
    n_envs: int,
    seed: int | None = None,
    vec_env_cls: type[VecEnv] | None = None,
    perception_model: str | os.PathLike[str] = _Default(DEFAULT_PERCEPTION_MODEL),  # type: ignore[assignment]
    perception_threads: int = _Default(0),  # type: ignore[assignment]
    perception_backend: str = _Default(DEFAULT_PERCEPTION_BACKEND),  # type: ignore[assignment]
    perception_mirror_average: bool | None = _Default(DEFAULT_PERCEPTION_MIRROR_AVERAGE),  # type: ignore[assignment]
    perception_filter: str | os.PathLike[str] | None = _Default(None),  # type: ignore[assignment]
    env_kwargs: dict[str, Any] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    wrapper_class: Any = None,
    num_workers: int | None = None,
) -> VecPerceived:
    """SB3's `make_vec_env` of `n_envs` rendering softfinger envs, wrapped in `VecPerceived`.
    `vec_env_cls` None: worker processes, `num_workers` of them (default one per CPU
    this process may run on, at most one an env), each stepping its share of the envs
    (`agents.workers.GroupedSubprocVecEnv`), or SB3's `SubprocVecEnv` where that is one
    an env (`agents.workers.subprocess_vec_env`). Subprocess workers start by
    "forkserver" (a fork of a process that has rendered would inherit its GL context)
    and import softfinger_env through the "module:id" form.
    `wrapper_class` wraps each worker's env (SB3's make_vec_env keyword; it must keep the
    `image` entry, which is perceived here).

    Perception keywords inside `env_kwargs` (as `gym.make` takes them) configure the
    wrapper, as the named arguments do; one given both ways with two values is refused."""
    given = {"perception_model": perception_model, "perception_threads": perception_threads,
             "perception_backend": perception_backend, "perception_mirror_average": perception_mirror_average,
             "perception_filter": perception_filter}
    for key in PERCEPTION_KWARGS:
        if key in (env_kwargs or {}):
            value = (env_kwargs or {})[key]
            if not isinstance(given[key], _Default) and not _same_setting(key, given[key], value):
                raise ValueError(f"make_perceived_sb3_vec got {key}={given[key]!r} and env_kwargs[{key!r}]={value!r}: "
                                 "give it once")
            given[key] = value
    given = {k: v.value if isinstance(v, _Default) else v for k, v in given.items()}
    (perception_model, perception_threads, perception_backend, perception_mirror_average,
     perception_filter) = (given[k] for k in given)
    env_kwargs = {k: v for k, v in (env_kwargs or {}).items() if k not in PERCEPTION_KWARGS}
    if env_kwargs.get("obs_mode", "image") not in ("image", "perception"):
        raise ValueError(f"make_perceived_sb3_vec makes perceived observations; obs_mode {env_kwargs['obs_mode']!r} is not one")
    check_perception_settings(perception_threads, perception_backend, perception_mirror_average)  # before any worker starts
    env_kwargs["obs_mode"] = "image"
    vec_env_kwargs = dict(vec_env_kwargs or {})
    if vec_env_cls is None:
        if "num_workers" in vec_env_kwargs:
            raise ValueError(f"make_perceived_sb3_vec takes num_workers as its own argument, not in vec_env_kwargs "
                             f"(got vec_env_kwargs['num_workers']={vec_env_kwargs['num_workers']!r})")
        vec_env_cls, defaults = subprocess_vec_env(n_envs, num_workers)
        vec_env_kwargs = {**defaults, **vec_env_kwargs}
    elif num_workers is not None:
        raise ValueError(f"num_workers is for make_perceived_sb3_vec's own worker processes (vec_env_cls=None); got "
                         f"num_workers={num_workers!r} with vec_env_cls={vec_env_cls.__name__}")
    if vec_env_cls in (SubprocVecEnv, GroupedSubprocVecEnv):
        vec_env_kwargs.setdefault("start_method", "forkserver")
    full_id = env_id if ":" in env_id else f"softfinger_env:{env_id}"
    venv = make_vec_env(full_id, n_envs=n_envs, seed=seed, vec_env_cls=vec_env_cls,
                        env_kwargs=env_kwargs, vec_env_kwargs=vec_env_kwargs, wrapper_class=wrapper_class)
    try:
        return VecPerceived(venv, perception_model, perception_threads, perception_backend, perception_mirror_average,
                            perception_filter)
    except Exception:
        venv.close()  # its workers, made here, must not outlive a refusal
        raise
