"""Training Stable-Baselines3 agents (SAC, TD3, PPO) on the softfinger environments.

    from agents.training import train_agent, load_agent
    model_zip = train_agent("runs/sac", algo="sac", env_id="SoftFingerReach-v0")   # resumes if interrupted
    model = load_agent("runs/sac")            # or a shipped name: load_agent("sac-reach-perception")

Hyperparameters live in rl-zoo3's YAML format, one file per algorithm, shipped with
the package (`agents/hyperparams/{sac,td3,ppo}.yml`, `hyperparams_file(algo)`), so
`python -m rl_zoo3.train --gym-packages softfinger_env --env SoftFingerReach-v0 --algo sac
--conf-file <that file>` trains the same agent with rl-zoo3's own loop.

A run folder holds:

| file | content |
|------|---------|
| `run.json` | the resolved configuration (algorithm, env id and keywords, hyperparameters, seed, budget); a rerun into the folder must match it |
| `checkpoints/` | `CheckpointCallback`'s model and replay buffer every `checkpoint_freq` steps: an interrupted run resumes from the newest |
| `eval.csv` | every `eval_freq` steps: timesteps, training wall-clock seconds (evaluations excluded), success rate and final errors on held-out seeds |
| `best_model.zip` | the model of the best held-out success (ties: lower median error) |
| `tb/` | TensorBoard logs (with `tensorboard` installed) |
| `model.zip`, `model.json` | the final model and what it measured; their presence means the run is finished |

Perceived observations with `n_envs` > 1 use `agents.vec_env.make_perceived_sb3_vec`
(subprocess workers render, one batched CNN forward per step here); other modes use
SB3's `make_vec_env` (`DummyVecEnv` for one env; for more, one worker process per core,
each stepping its share of the envs: `agents.workers.subprocess_vec_env`).
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import yaml

from perception.files import atomic_write_bytes, atomic_write_json, atomic_write_text, remove_stale_temporaries

from softfinger_env.envs.perceived import (DEFAULT_PERCEPTION_MIRROR_AVERAGE, DEFAULT_PERCEPTION_MODEL,
                                          EARLIER_DEFAULT_PERCEPTION_MODELS, resolve_mirror_average)

from .evaluation import TRAINING_EVAL_SEEDS_FROM, make_env, run_episodes, summarize, wrapper_from_spec

ALGOS = ("sac", "td3", "ppo")
HYPERPARAMS_DIR = Path(__file__).with_name("hyperparams")
POLICIES_DIR = Path(__file__).with_name("policies")
OBS_MODES = ("perception", "state", "image", "boundary")
# Keys of an rl-zoo3 entry that configure the run rather than the algorithm.
_RUN_KEYS = ("n_timesteps", "n_envs", "env_kwargs", "policy", "normalize", "frame_stack", "env_wrapper", "callback")
# Keys of the rl-zoo3 entry that become the run's own fields.
_MOVED_KEYS = ("n_timesteps", "n_envs", "env_kwargs", "env_wrapper")
EVAL_CSV_FIELDS = ("timesteps", "wall_s", "success_rate", "marker_error_median_mm", "marker_error_mean_mm",
                   "tip_error_mean_mm")


def _algo_class(algo: str) -> Any:
    from stable_baselines3 import PPO, SAC, TD3

    classes = {"sac": SAC, "td3": TD3, "ppo": PPO}
    if algo not in classes:
        raise ValueError(f"algo must be one of {list(ALGOS)}, got {algo!r}")
    return classes[algo]


def hyperparams_file(algo: str) -> Path:
    """The shipped rl-zoo3 YAML of `algo`."""
    _algo_class(algo)
    return HYPERPARAMS_DIR / f"{algo}.yml"


def load_hyperparams(algo: str, env_id: str, conf_file: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The rl-zoo3 entry of `env_id` in `conf_file` (default: the shipped YAML of `algo`)."""
    path = Path(conf_file) if conf_file is not None else hyperparams_file(algo)
    if not path.is_file():
        raise ValueError(f"hyperparameter file {str(path)!r} does not exist")
    entries = yaml.safe_load(path.read_text()) or {}
    if env_id not in entries:
        raise ValueError(f"{path} has no entry for {env_id!r}; it has {sorted(entries)}")
    return dict(entries[env_id])


def _eval_kwargs(text: str) -> dict[str, Any]:
    """rl-zoo3 writes policy_kwargs as a Python expression ("dict(net_arch=[64, 64])"):
    evaluate it with nothing but dict, torch.nn and imports from `agents` in reach. A
    features extractor is named as rl-zoo3 can evaluate it too:
    `features_extractor_class=__import__('agents.features', fromlist=['_']).MarkerErrorExtractor`."""
    import torch.nn as nn

    import importlib

    def only_agents(name: str, *args: Any, **kwargs: Any) -> Any:
        if not (name == "agents" or name.startswith("agents.")):
            raise ValueError(f"policy_kwargs may import only from this package's agents modules, not {name!r}")
        importlib.import_module(name)
        return importlib.import_module(name if kwargs.get("fromlist") or (len(args) > 2 and args[2]) else "agents")

    names = {"dict": dict, "nn": nn, "__import__": only_agents}
    value = eval(text, {"__builtins__": {"__import__": only_agents}}, names)  # noqa: S307 (trusted config)
    if not isinstance(value, dict):
        raise ValueError(f"policy_kwargs must evaluate to a dict, got {text!r}")
    return value


def _schedule(value: Any) -> Any:
    """rl-zoo3's "lin_0.001": a learning rate falling linearly to 0 (SB3's LinearSchedule,
    a class, so the saved model holds no pickled code: agents.policy_files)."""
    if isinstance(value, str) and (m := re.fullmatch(r"lin_([0-9.eE+-]+)", value)):
        from stable_baselines3.common.utils import LinearSchedule

        return LinearSchedule(float(m.group(1)), 0.0, 1.0)
    return value


def algo_kwargs(algo: str, hyperparams: Mapping[str, Any], n_actions: int = 4) -> dict[str, Any]:
    """SB3 constructor keywords from an rl-zoo3 entry (noise_type/noise_std -> action_noise,
    string policy_kwargs and schedules evaluated)."""
    kw = {k: v for k, v in hyperparams.items() if k not in _RUN_KEYS}
    unsupported = [k for k in ("normalize", "frame_stack", "callback") if hyperparams.get(k)]
    if unsupported:
        raise ValueError(f"rl-zoo3 keys {unsupported} are not supported by softfinger train-agent (use rl_zoo3.train)")
    if isinstance(kw.get("policy_kwargs"), str):
        kw["policy_kwargs"] = _eval_kwargs(kw["policy_kwargs"])
    noise_type, noise_std = kw.pop("noise_type", None), kw.pop("noise_std", None)
    if noise_type is not None:
        from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

        cls = {"normal": NormalActionNoise, "ornstein-uhlenbeck": OrnsteinUhlenbeckActionNoise}.get(noise_type)
        if cls is None:
            raise ValueError(f"noise_type must be 'normal' or 'ornstein-uhlenbeck', got {noise_type!r}")
        kw["action_noise"] = cls(mean=np.zeros(n_actions), sigma=float(0.1 if noise_std is None else noise_std) * np.ones(n_actions))
    for key in ("learning_rate", "clip_range", "clip_range_vf"):
        if key in kw:
            kw[key] = _schedule(kw[key])
    return kw


def resolve_config(
    algo: str = "sac",
    env_id: str = "SoftFingerReach-v0",
    *,
    obs_mode: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    n_timesteps: int | None = None,
    n_envs: int | None = None,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
    conf_file: str | os.PathLike[str] | None = None,
    eval_freq: int = 5000,
    eval_episodes: int = 20,
    checkpoint_freq: int = 10_000,
    max_wall_s: float | None = None,
    stop_at_steps: int | None = None,
) -> dict[str, Any]:
    """The run's whole configuration as JSON-able data: the YAML entry, then the
    keywords on top of it (`overrides` for hyperparameters, `env_kwargs` merged into the
    entry's, `obs_mode` last).

    `stop_at_steps`: stop at this step count the way `max_wall_s` stops, so that a run a
    wall-clock budget stopped at N steps is retrained exactly by `stop_at_steps=N` (SB3
    ends a run its callback stops before that step's transition is stored and its
    gradient update made, which a run that reaches `n_timesteps` makes); recorded only
    when given."""
    _algo_class(algo)
    hp = load_hyperparams(algo, env_id, conf_file)
    hp.update(dict(overrides or {}))
    kwargs = {**dict(hp.get("env_kwargs") or {}), **dict(env_kwargs or {})}
    if obs_mode is not None:
        kwargs["obs_mode"] = obs_mode
    if kwargs.get("obs_mode", "perception") not in OBS_MODES:
        raise ValueError(f"obs_mode must be one of {list(OBS_MODES)}, got {kwargs['obs_mode']!r}")
    if kwargs.get("obs_mode", "perception") == "perception":
        # Recorded, so that the policy is evaluated, resumed and demonstrated on the
        # perception it was trained on even after the environments' default changes.
        kwargs.setdefault("perception_model", DEFAULT_PERCEPTION_MODEL)
        # Recorded as the bool it resolves to (None: the model's own default), for the same reason.
        kwargs["perception_mirror_average"] = resolve_mirror_average(
            kwargs["perception_model"], kwargs.get("perception_mirror_average", DEFAULT_PERCEPTION_MIRROR_AVERAGE))
    steps = int(n_timesteps if n_timesteps is not None else hp.get("n_timesteps", 100_000))
    envs = int(n_envs if n_envs is not None else hp.get("n_envs", 1))
    for name, value, low in (("n_timesteps", steps, 1), ("n_envs", envs, 1), ("eval_freq", eval_freq, 1),
                             ("eval_episodes", eval_episodes, 1), ("checkpoint_freq", checkpoint_freq, 1)):
        if value < low:
            raise ValueError(f"{name} must be >= {low}, got {value!r}")
    if max_wall_s is not None and not (np.isfinite(max_wall_s) and max_wall_s > 0):
        raise ValueError(f"max_wall_s must be a positive number of seconds or None, got {max_wall_s!r}")
    if stop_at_steps is not None and (isinstance(stop_at_steps, bool) or not isinstance(stop_at_steps, int)
                                      or not 1 <= stop_at_steps <= steps):
        raise ValueError(f"stop_at_steps must be a whole number of steps from 1 to n_timesteps ({steps}) or None, "
                         f"got {stop_at_steps!r}")
    wrapper = hp.get("env_wrapper")
    wrapper_from_spec(wrapper)  # importable, or a clear error now
    hp = {k: v for k, v in hp.items() if k not in _MOVED_KEYS}
    import inspect

    reserved = {"self", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model"}
    accepted = (set(inspect.signature(_algo_class(algo).__init__).parameters) | {"noise_type", "noise_std"}) - reserved
    for key in hp:
        if key in reserved:
            raise ValueError(f"hyperparameter {key!r} is set by the run itself (seed: --seed; device: CPU); remove it")
        if key not in accepted and key not in _RUN_KEYS:
            raise ValueError(f"hyperparameter {key!r} is not a {algo.upper()} keyword; "
                             f"{algo.upper()} takes {sorted(accepted - {'policy'})}")
    algo_kwargs(algo, hp)  # policy_kwargs, schedules and noise evaluate, or a clear error now
    return {"algo": algo, "env_id": env_id, "env_kwargs": kwargs, "env_wrapper": wrapper, "hyperparams": hp, "n_timesteps": steps,
            "n_envs": envs, "seed": int(seed), "eval_freq": int(eval_freq), "eval_episodes": int(eval_episodes),
            "checkpoint_freq": int(checkpoint_freq), "max_wall_s": max_wall_s} | (
                {} if stop_at_steps is None else {"stop_at_steps": stop_at_steps})


def make_train_env(cfg: Mapping[str, Any], seed_offset: int = 0) -> Any:
    """The training VecEnv of a resolved config (env i seeded cfg["seed"] + seed_offset + i)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    from .workers import subprocess_vec_env

    kwargs = dict(cfg["env_kwargs"])
    wrap = wrapper_from_spec(cfg.get("env_wrapper"))
    seed = cfg["seed"] + seed_offset
    full_id = cfg["env_id"] if ":" in cfg["env_id"] else f"softfinger_env:{cfg['env_id']}"
    if kwargs.get("obs_mode", "perception") == "perception" and cfg["n_envs"] > 1:
        from .vec_env import make_perceived_sb3_vec

        # The perception keywords in kwargs configure the wrapper (make_perceived_sb3_vec takes
        # them from env_kwargs); its CNN runs on one thread unless the config says otherwise.
        return make_perceived_sb3_vec(cfg["env_id"], cfg["n_envs"], seed=seed,
                                      perception_threads=kwargs.get("perception_threads", 1),
                                      env_kwargs=kwargs, wrapper_class=wrap)
    if cfg["n_envs"] == 1:
        return make_vec_env(full_id, n_envs=1, seed=seed, vec_env_cls=DummyVecEnv, env_kwargs=kwargs,
                            wrapper_class=wrap)
    cls, vec_kwargs = subprocess_vec_env(cfg["n_envs"])  # one worker process per core
    return make_vec_env(full_id, n_envs=cfg["n_envs"], seed=seed, vec_env_cls=cls,
                        env_kwargs=kwargs, vec_env_kwargs=vec_kwargs, wrapper_class=wrap)


def _read_eval_csv(path: Path) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    try:
        with path.open() as f:
            rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
        for r in rows:
            if set(r) != set(EVAL_CSV_FIELDS) or not all(np.isfinite(v) for v in r.values()):
                raise ValueError(f"a row {r}")
    except (ValueError, TypeError, OSError, csv.Error) as exc:
        raise ValueError(f"{path} must be train-agent's evaluation log, the columns {list(EVAL_CSV_FIELDS)} "
                         f"with finite values ({exc.__class__.__name__}: {exc})") from exc
    return rows


def _write_eval_csv(path: Path, rows: list[dict[str, float]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=EVAL_CSV_FIELDS)
    w.writeheader()
    for r in rows:
        w.writerow({k: r[k] for k in EVAL_CSV_FIELDS})
    atomic_write_text(path, buf.getvalue())


def _callbacks(cfg: Mapping[str, Any], out: Path, wall_before: float, say: Callable[[str], None],
               on_eval: Callable[[dict[str, float]], None] | None = None) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback

    import softfinger_env  # noqa: F401

    seeds = range(TRAINING_EVAL_SEEDS_FROM, TRAINING_EVAL_SEEDS_FROM + cfg["eval_episodes"])

    class HeldOutEval(BaseCallback):
        """`EvalCallback`'s job on the environments' own measure: every `eval_freq` env
        steps, deterministic episodes on fixed held-out seeds; appends a row to
        `eval.csv` (with the run's wall-clock seconds, carried across resumes), logs
        `eval/*` to TensorBoard, keeps `best_model.zip`, and stops at `max_wall_s`."""

        def __init__(self) -> None:
            super().__init__()
            self.t0 = time.perf_counter()
            self.eval_s = 0.0  # time spent evaluating: not training time
            self.rows = _read_eval_csv(out / "eval.csv")
            self.best = max(((r["success_rate"], -r["marker_error_median_mm"]) for r in self.rows), default=None)
            self.next_eval = (int(self.rows[-1]["timesteps"]) if self.rows else 0) + cfg["eval_freq"]
            self.env: Any = None

        def wall_s(self) -> float:
            return wall_before + time.perf_counter() - self.t0 - self.eval_s

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                self.evaluate()
                self.next_eval = _next_multiple(self.num_timesteps, cfg["eval_freq"])
            if cfg["max_wall_s"] is not None and self.wall_s() >= cfg["max_wall_s"]:
                say(f"wall-clock budget of {cfg['max_wall_s']:.0f} s reached at {self.num_timesteps} steps")
                return False
            if cfg.get("stop_at_steps") is not None and self.num_timesteps >= cfg["stop_at_steps"]:
                say(f"stopped at {self.num_timesteps} steps (stop_at_steps), as a wall-clock budget stops")
                return False
            return True

        def evaluate(self, final: bool = False) -> dict[str, Any]:
            """Evaluate now. The final evaluation replaces one made at the same step count
            during `learn` (SB3 calls callbacks before that step's gradient update)."""
            if final and self.rows and self.rows[-1]["timesteps"] == self.num_timesteps:
                self.rows.pop()
            wall = self.wall_s()
            t = time.perf_counter()
            if self.env is None:
                self.env = make_env(cfg["env_id"], cfg["env_kwargs"], cfg.get("env_wrapper"))
            records = run_episodes(self.model, cfg["env_id"], seeds=seeds, env=self.env)
            s = summarize(records)
            self.eval_s += time.perf_counter() - t
            row = {"timesteps": float(self.num_timesteps), "wall_s": round(wall, 1), "success_rate": s["success_rate"],
                   "marker_error_median_mm": s["marker_error_median_mm"], "marker_error_mean_mm": s["marker_error_mean_mm"],
                   "tip_error_mean_mm": s["tip_error_mean_mm"]}
            self.rows.append(row)
            _write_eval_csv(out / "eval.csv", self.rows)
            atomic_write_json(out / "progress.json", {"wall_s": wall, "timesteps": self.num_timesteps})
            for k in ("success_rate", "marker_error_median_mm", "tip_error_mean_mm"):
                self.logger.record(f"eval/{k}", row[k])
            key = (s["success_rate"], -s["marker_error_median_mm"])
            if self.best is None or key > self.best:
                self.best = key
                _save_model(self.model, out / "best_model.zip")
            if on_eval is not None:
                on_eval(dict(row))
            say(f"{self.num_timesteps} steps, {wall:.0f} s: success {s['success_rate']:.0%}, "
                f"median final marker error {s['marker_error_median_mm']:.2f} mm")
            return s

        def _on_training_end(self) -> None:
            atomic_write_json(out / "progress.json", {"wall_s": self.wall_s(), "timesteps": self.num_timesteps})

        def close(self) -> None:
            if self.env is not None:
                self.env.close()
                self.env = None

    class AtomicCheckpoint(BaseCallback):
        """`CheckpointCallback`'s files (rl_model_<steps>_steps.zip and the replay
        buffer beside it), each written atomically, and only the newest kept: a
        replay buffer is tens of MB. Saved at the end of the rollout that passes each
        multiple of `checkpoint_freq` steps (the buffer then holds every transition)."""

        def _on_training_start(self) -> None:
            self.next = _next_multiple(self.num_timesteps, cfg["checkpoint_freq"])

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            # At a rollout's end SB3 has stored its transitions (on_step comes before that).
            if self.num_timesteps >= self.next:
                save_checkpoint(self.model, out / "checkpoints")
                self.next = _next_multiple(self.num_timesteps, cfg["checkpoint_freq"])

    return [AtomicCheckpoint(), HeldOutEval()]


def _next_multiple(steps: int, every: int) -> int:
    """The first multiple of `every` after `steps`."""
    return (steps // every + 1) * every


def config_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """Keys whose values differ between two run configurations (JSON forms; a missing key is None)."""
    old, new = json.loads(json.dumps(old)), json.loads(json.dumps(new))
    return {k: (old.get(k), new.get(k)) for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)}


def save_checkpoint(model: Any, folder: Path) -> Path:
    """Model and replay buffer at `model.num_timesteps`, atomically; older ones removed.
    The buffer is kept as its arrays (`agents.policy_files.save_replay_buffer`), not as
    SB3's pickle, so that resuming a run folder runs nothing from it."""
    steps = int(model.num_timesteps)
    folder.mkdir(parents=True, exist_ok=True)
    from .policy_files import save_replay_buffer

    remove_stale_temporaries(folder, "rl_model_*_steps.*")  # left by a run killed mid-write
    if getattr(model, "replay_buffer", None) is not None:  # the buffer first: a zip is complete only with it
        save_replay_buffer(model.replay_buffer, folder / f"rl_model_replay_buffer_{steps}_steps.npz")
    path = _save_model(model, folder / f"rl_model_{steps}_steps.zip")
    for old in folder.glob("rl_model_*_steps.*"):
        if not old.name.endswith((f"_{steps}_steps.zip", f"_{steps}_steps.npz")):
            old.unlink(missing_ok=True)
    return path


def _save_model(model: Any, path: Path) -> Path:
    """SB3's save, atomically (a zip written in memory, then renamed into place)."""
    buf = io.BytesIO()
    model.save(buf)
    return atomic_write_bytes(path, buf.getvalue())


# Larger than any checkpoint of this project's policies (a 256 x 256 SAC is 3.4 MB).
MAX_CHECKPOINT_BYTES = 512 * 2**20


def _check_run_folder(out: Path) -> None:
    """Refuse a run folder whose parts a resumed run writes into or reads (checkpoints/,
    tb/, the checkpoint files) are links or lie outside it: a folder someone sent you
    could otherwise have the run write, and delete old checkpoints, elsewhere."""
    root = out.resolve()
    for part in (out / "checkpoints", out / "tb"):
        if part.is_symlink() or (part.exists() and root not in part.resolve().parents):
            raise ValueError(f"{part} is a link or lies outside the run folder {out}; a run writes its "
                             "checkpoints and logs there, so it must be a plain folder inside it")
    folder = out / "checkpoints"
    if folder.is_dir():
        for p in folder.glob("rl_model_*_steps.*"):
            if p.is_symlink() or not p.is_file():
                raise ValueError(f"{p} is a link or not a plain file; a checkpoint must be a file the run wrote")
            if p.stat().st_size > MAX_CHECKPOINT_BYTES * (64 if p.suffix == ".npz" else 1):
                raise ValueError(f"{p} takes {p.stat().st_size} bytes, more than a checkpoint of this project "
                                 f"({MAX_CHECKPOINT_BYTES} for a model, 64 times that for a replay buffer)")


def _latest_checkpoint(out: Path, off_policy: bool, say: Callable[[str], None] = print) -> tuple[Path, Path | None, int] | None:
    """The newest checkpoint (zip, replay buffer or None, steps). An off-policy run's
    checkpoint counts only with its buffer (save_checkpoint writes it first): an .npz,
    or the .pkl SB3 pickled before 0.16.0."""
    folder = out / "checkpoints"
    found = []
    for p in folder.glob("rl_model_*_steps.zip"):
        m = re.fullmatch(r"rl_model_(\d+)_steps\.zip", p.name)
        if m:
            found.append((int(m.group(1)), p))
    for steps, p in sorted(found, reverse=True):
        if not off_policy:  # an on-policy algorithm keeps no buffer: a file named like one is not read
            return p, None, steps
        found_buffers = [b for b in (folder / f"rl_model_replay_buffer_{steps}_steps.{ext}" for ext in ("npz", "pkl"))
                         if b.is_file()]
        if found_buffers:
            return p, found_buffers[0], steps
        say(f"{out}: skipping {p.name}: its replay buffer is missing")
    return None


def _perception_extractor_kwargs(policy_kwargs: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """A copy of the features_extractor_kwargs of policy keywords whose extractor is a
    `PerceptionExtractor`; None for any other policy."""
    from .features import PerceptionExtractor

    cls = (policy_kwargs or {}).get("features_extractor_class")
    if not (isinstance(cls, type) and issubclass(cls, PerceptionExtractor)):
        return None
    return dict((policy_kwargs or {}).get("features_extractor_kwargs") or {})


def _bind_extractor_max_kpa(kw: dict[str, Any], env: Any) -> None:
    """A `PerceptionExtractor` reads obs["pressure"] as a fraction of the training envs'
    maximum pressure: give it theirs, or refuse a `max_kpa` the hyperparameters set
    that differs from it (the extractor would scale every pressure wrongly). Its
    `mirror_average` is resolved too (None: the model's own), so the saved policy
    records how it read its images."""
    policy_kwargs = kw.get("policy_kwargs") or {}
    extractor_kwargs = _perception_extractor_kwargs(policy_kwargs)
    if extractor_kwargs is None:
        return
    from softfinger_env.envs.perceived import sub_env_max_kpa

    envs_kpa = sub_env_max_kpa(env.get_attr("max_kpa"), "train-agent")
    given = extractor_kwargs.get("max_kpa")
    if given is not None and given != envs_kpa:
        raise ValueError(f"features_extractor_kwargs max_kpa is {given!r} kPa, but the training envs' maximum "
                         f"pressure is {envs_kpa:g} kPa: remove it (train-agent passes the envs' own) or make them agree")
    extractor_kwargs["max_kpa"] = envs_kpa
    if extractor_kwargs.get("mirror_average") is None:  # recorded, so that the saved policy reads as it trained
        from softfinger_env.envs.perceived import resolve_mirror_average

        from .features import DEFAULT_BACKBONE

        extractor_kwargs["mirror_average"] = resolve_mirror_average(
            extractor_kwargs.get("perception_model", DEFAULT_BACKBONE), None)
    kw["policy_kwargs"] = {**policy_kwargs, "features_extractor_kwargs": extractor_kwargs}


def train_agent(out: str | os.PathLike[str], algo: str = "sac", env_id: str = "SoftFingerReach-v0", *,
                progress_bar: bool = True, threads: int = 1, say: Callable[[str], None] = print,
                on_eval: Callable[[dict[str, float]], None] | None = None, trust_code: bool = False,
                **config: Any) -> Path:
    """Train (or resume, or find finished) the run in `out`; returns its model.zip.
    `config`: `resolve_config`'s keywords (obs_mode, env_kwargs, n_timesteps, n_envs,
    seed, overrides, conf_file, eval_freq, eval_episodes, checkpoint_freq, max_wall_s, stop_at_steps).
    `on_eval` is called with each held-out evaluation's row of eval.csv (sweeps report it).
    A resumed checkpoint is read as `load_agent` reads a policy, running nothing from
    it; `trust_code=True` lets SB3 unpickle it (and a replay buffer pickled before
    0.16.0), for a run folder that is your own."""
    import torch

    from .policy_files import PolicyFileError, check_buffer_kind, checked_zip, load_replay_buffer

    out = Path(out)
    cfg = resolve_config(algo, env_id, **config)
    run_json = out / "run.json"
    finished = (out / "model.json").is_file() and (out / "model.zip").is_file()
    if run_json.is_file():
        old = json.loads(run_json.read_text())
        recorded = dict(old.get("env_kwargs") or {})
        old["env_kwargs"] = with_legacy_perception(recorded)  # a run of an earlier version
        diff = config_diff(old, cfg)
        # Keys the run's version did not record yet, which today's defaults set otherwise.
        unrecorded = {k: v for k, v in old["env_kwargs"].items() if k not in recorded}
        was, now = (d or {} for d in diff.get("env_kwargs", ({}, {})))
        differing = {k for k in set(was) | set(now) if was.get(k) != now.get(k)}
        earlier = {**unrecorded, **_earlier_default_perception(recorded, cfg["env_kwargs"],
                                                               _given_env_keys(algo, env_id, config))}
        only_new_defaults = bool(diff) and set(diff) == {"env_kwargs"} and differing <= set(earlier)
        if diff and not (finished and only_new_defaults):
            why = ("it was made before these keys were recorded" if differing <= set(unrecorded)
                   else "it was made under earlier defaults")
            hint = (f"; {why}: to resume it, give its values ("
                    + ", ".join(f"--env-kwarg {k}={json.dumps(earlier[k])}" for k in sorted(differing)) + ")"
                    if only_new_defaults else "; choose another --out")
            raise ValueError(f"{out} holds a different run (was vs now: {diff}){hint}")
    if finished:
        final = json.loads((out / "model.json").read_text())["final_eval"]
        say(f"{out}: already finished ({final['success_rate']:.0%} success, median final marker error "
            f"{final['marker_error_median_mm']:.2f} mm on held-out seeds); nothing to do")
        return out / "model.zip"
    if threads:
        torch.set_num_threads(threads)
    cls = _algo_class(algo)
    _check_run_folder(out)
    latest = _latest_checkpoint(out, algo in ("sac", "td3"), say)
    steps = latest[2] if latest is not None else 0
    if latest is None:  # a start (or a run killed before its first checkpoint): no earlier evaluation stands
        for name in ("eval.csv", "best_model.zip", "progress.json"):
            (out / name).unlink(missing_ok=True)
    # A resumed run draws new episodes: its env and its sampling are seeded past the steps done.
    env = make_train_env(cfg, seed_offset=steps)
    callbacks: list[Any] = []
    try:
        kw = algo_kwargs(algo, cfg["hyperparams"], n_actions=int(np.prod(env.action_space.shape)))
        _bind_extractor_max_kpa(kw, env)
        policy = cfg["hyperparams"].get("policy", "MultiInputPolicy")
        try:
            import tensorboard  # noqa: F401

            tb: str | None = str(out / "tb")
        except ImportError:
            tb = None
        wall_before = 0.0
        if latest is not None:
            path, buffer, steps = latest
            if buffer is not None and buffer.suffix == ".pkl" and not trust_code:
                raise PolicyFileError(
                    f"{out}: the replay buffer of its checkpoint ({buffer.name}) is SB3's pickle, as softfinger wrote it "
                    "before 0.16.0, and unpickling it would run whatever it names: resume with --trust-code "
                    "(train_agent(..., trust_code=True)) if this run is your own, or start another --out")
            blob = path.read_bytes()  # read once: SB3 loads the very bytes that were checked
            custom = checked_zip(blob, algo, str(path), trust_code=trust_code)
            saved_kw = custom.get("policy_kwargs") if not trust_code else _saved_policy_kwargs(blob, algo, path)
            custom.update(_legacy_policy_kwargs(saved_kw) or {})
            custom.update({k: kw[k] for k in ("action_noise",) if k in kw})
            model = cls.load(io.BytesIO(blob), env=env, device="cpu", tensorboard_log=tb, custom_objects=custom)
            model.set_random_seed(cfg["seed"] + steps)
            if buffer is not None:
                if buffer.suffix == ".npz":
                    load_replay_buffer(model.replay_buffer, buffer)
                else:
                    model.load_replay_buffer(buffer)
                say(f"{out}: replay buffer of {model.replay_buffer.size() * model.n_envs} transitions restored")
            best = out / "best_model.zip"
            if best.is_file() and best.stat().st_mtime > path.stat().st_mtime:
                best.unlink()  # from an evaluation after the checkpoint, which is redone
            if (out / "progress.json").is_file():
                wall_s, done = _read_progress(out / "progress.json")
                wall_before = wall_s * steps / max(done, 1)
            # Evaluations after the checkpoint are redone by the resumed run.
            rows = [r for r in _read_eval_csv(out / "eval.csv") if r["timesteps"] <= steps]
            _write_eval_csv(out / "eval.csv", rows) if rows else (out / "eval.csv").unlink(missing_ok=True)
            wall_before = _wall_at(steps, rows, wall_before)
            say(f"{out}: resuming from {path.name} ({steps} of {cfg['n_timesteps']} steps)")
        else:
            model = cls(policy, env, seed=cfg["seed"], device="cpu", tensorboard_log=tb, verbose=0, **kw)
        if getattr(model, "replay_buffer", None) is not None:
            check_buffer_kind(model.replay_buffer, str(out))
        atomic_write_json(run_json, cfg)  # the run exists once its model does
        callbacks = _callbacks(cfg, out, wall_before, say, on_eval)
        remaining = cfg["n_timesteps"] - steps
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=callbacks, progress_bar=progress_bar,
                        reset_num_timesteps=steps == 0, tb_log_name=algo)
        else:  # interrupted after its last checkpoint: set up the logger and callbacks, take no step
            model.learn(total_timesteps=0, callback=callbacks, progress_bar=False, reset_num_timesteps=False,
                        tb_log_name=algo)
        final = callbacks[1].evaluate(final=True)
        _save_model(model, out / "model.zip")
        meta = {"algo": algo, "env_id": env_id, "env_kwargs": cfg["env_kwargs"], "env_wrapper": cfg.get("env_wrapper"),
                "timesteps": int(model.num_timesteps),
                "wall_s": round(callbacks[1].wall_s(), 1), "seed": cfg["seed"], "final_eval": final,
                "eval_seeds": [TRAINING_EVAL_SEEDS_FROM, TRAINING_EVAL_SEEDS_FROM + cfg["eval_episodes"]]}
        atomic_write_json(out / "model.json", meta)
        say(f"{out}: finished: {final['success_rate']:.0%} success on {cfg['eval_episodes']} held-out seeds")
    finally:
        env.close()
        if callbacks:
            callbacks[1].close()
    return out / "model.zip"


def _read_progress(path: Path) -> tuple[float, int]:
    """(training wall-clock seconds, steps) from a run's progress.json, or a ValueError
    naming the file: a resumed run's clock continues from it."""
    try:
        progress = json.loads(path.read_text())
        wall_s, steps = progress["wall_s"], progress["timesteps"]
        if isinstance(wall_s, bool) or not isinstance(wall_s, (int, float)):
            raise TypeError(f"wall_s is {wall_s!r}, not a number of seconds")
        if isinstance(steps, bool) or not isinstance(steps, int):
            raise TypeError(f"timesteps is {steps!r}, not a whole number of steps")
        wall_s = float(wall_s)
    except (ValueError, TypeError, KeyError, OSError) as exc:
        raise ValueError(f"{path} must hold {{'wall_s': seconds, 'timesteps': steps}} as train-agent writes it "
                         f"({exc.__class__.__name__}: {exc})") from exc
    if not (np.isfinite(wall_s) and wall_s >= 0 and steps >= 0):
        raise ValueError(f"{path}: wall_s must be finite seconds >= 0 and timesteps >= 0, got {wall_s!r} and {steps!r}")
    return wall_s, steps


def _saved_policy_kwargs(blob: bytes, algo: str, path: Path) -> Any:
    """A model file's saved policy keywords read without running anything, for the
    legacy-extractor check where SB3 itself unpickles the file (trust_code); None if
    they cannot be read that way."""
    from .policy_files import PolicyFileError, checked_zip

    try:
        return checked_zip(blob, algo, str(path)).get("policy_kwargs")
    except PolicyFileError:
        return None


def _wall_at(steps: int, rows: list[dict[str, float]], fallback: float) -> float:
    """The run's training seconds at the checkpoint it resumes from: the last kept
    evaluation's, plus the steps after it at the run's average rate (the exact figure
    died with the interrupted process)."""
    if not rows:
        return fallback
    last = rows[-1]
    rate = last["wall_s"] / max(last["timesteps"], 1.0)
    return last["wall_s"] + max(0.0, steps - last["timesteps"]) * rate


# The environments' perception model before 0.12.0, when a run's metadata did not record it.
LEGACY_PERCEPTION_MODEL = "loop-A"


def _given_env_keys(algo: str, env_id: str, config: Mapping[str, Any]) -> set[str]:
    """The env keywords a train-agent call names itself (its YAML entry, overrides and
    --env-kwarg), as opposed to those `resolve_config` fills in from today's defaults."""
    hp = load_hyperparams(algo, env_id, config.get("conf_file"))
    hp.update(dict(config.get("overrides") or {}))
    return set(dict(hp.get("env_kwargs") or {})) | set(dict(config.get("env_kwargs") or {}))


def _earlier_default_perception(recorded: Mapping[str, Any], now: Mapping[str, Any], given: set[str]) -> dict[str, Any]:
    """The recorded perception keywords of a run made under an earlier version's default
    model (`EARLIER_DEFAULT_PERCEPTION_MODELS`) that today's default replaces, when this
    call names neither: its model and the mirror setting resolved for it then; {} otherwise."""
    model = recorded.get("perception_model")
    if ("perception_model" in given or model not in EARLIER_DEFAULT_PERCEPTION_MODELS
            or now.get("perception_model") != DEFAULT_PERCEPTION_MODEL):
        return {}
    out = {"perception_model": model}
    mirror = recorded.get("perception_mirror_average")
    if ("perception_mirror_average" not in given and mirror is not None
            and mirror == resolve_mirror_average(str(model), None)):
        out["perception_mirror_average"] = mirror
    return out


def with_legacy_perception(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Env keywords of a run's metadata or run.json, with what a run made before they
    were recorded used: `LEGACY_PERCEPTION_MODEL` before 0.12.0, each frame read once
    (no mirror averaging) before 0.14.0."""
    kw = dict(env_kwargs)
    if kw.get("obs_mode", "perception") == "perception":
        kw.setdefault("perception_model", LEGACY_PERCEPTION_MODEL)
        kw.setdefault("perception_mirror_average", False)
    return kw


def trained_env_kwargs(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The env keywords a trained agent saw, less its randomisation: those of its metadata,
    with the perception of its time where the metadata is older than the keyword
    (`with_legacy_perception`)."""
    return with_legacy_perception({k: v for k, v in dict(meta.get("env_kwargs") or {}).items() if k != "randomize"})


def resolve_agent(name_or_path: str | os.PathLike[str]) -> tuple[Path, dict[str, Any]]:
    """A shipped policy name ("sac-reach-perception"), a run folder or a model .zip ->
    (the .zip, its metadata, whose env keywords name the perception of the run's time
    where it is older than them: `with_legacy_perception`)."""
    path, meta = _find_agent(name_or_path)
    if meta.get("env_kwargs") is not None:
        meta = {**meta, "env_kwargs": with_legacy_perception(meta["env_kwargs"])}
    return path, meta


def _find_agent(name_or_path: str | os.PathLike[str]) -> tuple[Path, dict[str, Any]]:
    p = Path(name_or_path)
    shipped = POLICIES_DIR / (str(name_or_path).replace("-", "_") + ".zip")
    if not p.exists() and shipped.is_file():
        p = shipped
    if p.is_dir():
        p = p / "model.zip"
    if p.suffix != ".zip" or not p.is_file():
        names = sorted(q.stem.replace("_", "-") for q in POLICIES_DIR.glob("*.zip"))
        raise ValueError(f"no agent at {str(name_or_path)!r}: expected a shipped name {names}, a run folder "
                         "holding model.zip, or a model .zip")
    meta_path = p.with_suffix(".json") if p.name != "model.zip" else p.with_name("model.json")
    if meta_path.is_file():
        return p, json.loads(meta_path.read_text())
    # best_model.zip or a checkpoint: its run folder's configuration says what it is.
    for run_json in (p.parent / "run.json", p.parent.parent / "run.json"):
        if run_json.is_file():
            cfg = json.loads(run_json.read_text())
            return p, {k: cfg.get(k) for k in ("algo", "env_id", "env_kwargs", "env_wrapper", "seed")} | {
                "timesteps": None, "wall_s": None}
    raise ValueError(f"{p} has no metadata beside it ({meta_path.name}) nor a run.json of a train-agent run above it")


def load_agent(name_or_path: str | os.PathLike[str], trust_code: bool = False) -> Any:
    """An SB3 model from a shipped name, a run folder or a .zip (with its metadata
    beside it); `model.softfinger` holds that metadata (env id and keywords it was trained on).
    Nothing in the file is unpickled (`agents.policy_files.checked_zip`: its pickled
    attributes are parsed, not run, and remade from the shapes SB3 writes; a file with
    anything else is refused); `trust_code=True` lets SB3 unpickle it as it normally does,
    for a file you trust that holds code (a lambda schedule)."""
    from .evaluation import check_wrapper_spec
    from .policy_files import checked_zip

    path, meta = resolve_agent(name_or_path)
    if not trust_code:
        check_wrapper_spec(meta.get("env_wrapper"), str(path))
    blob = path.read_bytes()  # read once: SB3 loads the very bytes that were checked
    custom = checked_zip(blob, str(meta["algo"]), str(path), trust_code=trust_code)
    # Where SB3 reads the file itself (trust_code), the keywords are read the safe way for the legacy check alone.
    saved_kw = custom.get("policy_kwargs") if not trust_code else _saved_policy_kwargs(blob, str(meta["algo"]), path)
    custom.update(_legacy_policy_kwargs(saved_kw) or {})
    model = _algo_class(meta["algo"]).load(io.BytesIO(blob), device="cpu", custom_objects=custom)
    model.softfinger = meta
    return model


# PerceptionExtractor's max_kpa before 0.14.0 defaulted to this (FingerConfig's P_max, kPa),
# so a policy saved then without it was trained on that scale.
LEGACY_EXTRACTOR_MAX_KPA = 100.0


def _legacy_policy_kwargs(policy_kwargs: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """SB3 `custom_objects` for a policy whose `PerceptionExtractor` was saved before it
    took a keyword it now has, from its saved policy keywords: without `max_kpa` (before
    0.14.0) the scale it then assumed, without `mirror_average` (before 0.16.0) False,
    since it read each image once (today's None would switch a `loop-AP48k` or
    `loop-AP72k` backbone to mirror averaging it was never trained on); None for every
    other policy (and for keywords not read)."""
    if not isinstance(policy_kwargs, Mapping):
        return None
    policy_kwargs = dict(policy_kwargs)
    extractor = _perception_extractor_kwargs(policy_kwargs)
    if extractor is None or (extractor.get("max_kpa") is not None and "mirror_average" in extractor):
        return None
    if extractor.get("max_kpa") is None:
        extractor["max_kpa"] = LEGACY_EXTRACTOR_MAX_KPA
    extractor.setdefault("mirror_average", False)
    return {"policy_kwargs": {**policy_kwargs, "features_extractor_kwargs": extractor}}
