"""Evaluating controllers on held-out seeds: anything with Stable-Baselines3's
`predict(obs, state, episode_start, deterministic)` (a trained SB3 model, a scripted
controller of `agents.scripted`), episode by episode, with what each episode measured.

    records = run_episodes(model, "SoftFingerReach-v0", {"obs_mode": "perception"}, seeds=range(100_000, 100_100))
    summary = summarize(records)       # success rate, final marker / tip / shape error, ...

Success is `info["is_success"]` at the episode's last step (mean marker error <= 2 mm,
the environment's threshold). Errors are true errors (the simulator's markers against
the target) whatever the controller observed; `perception_error_mm` is the sensor's
own error along the episode where the observation is perceived.
"""

from __future__ import annotations

import functools
import importlib
from typing import Any, Callable, Iterable, Mapping, Protocol

import gymnasium as gym
import numpy as np

import softfinger_env  # noqa: F401  (registers the environments)

# Held-out seeds: the perception datasets and rollouts use 0-99,999; the benchmark and
# `softfinger eval-agent` draw episodes from BENCHMARK_SEEDS_FROM, the evaluations during
# training from TRAINING_EVAL_SEEDS_FROM, so a policy is never selected on its benchmark.
BENCHMARK_SEEDS_FROM = 100_000
TRAINING_EVAL_SEEDS_FROM = 200_000

# The benchmark's conditions: environment keywords on top of the controller's own.
CONDITIONS: dict[str, dict[str, Any]] = {
    "nominal": {},
    # 20 g at the tip, about twice the finger's own 11.2 g (softfinger_env/models/softfinger/README.md).
    "payload_20g": {"tip_payload_g": 20.0},
    # A 30 % softer finger (a worn or warmer elastomer): the calibrated map's finger no longer.
    "stiffness_-30%": {"stiffness_scale": 0.7},
    "dark": {"lighting": "dark"},
    "bright": {"lighting": "bright"},
    # A lateral push at the tip from 1 s on, held to the episode's end (0.05 N, the weight of
    # 5 g; the top of the randomised range): the disturbance must be rejected, not waited out.
    "push": {"push": {"force_n": (0.05, 0.0), "start_s": 1.0, "duration_s": 60.0}},
    # Per-episode payload, stiffness, push and light, drawn from the episode's seed.
    "randomized": {"randomize": True},
}


WrapperSpec = Any  # rl-zoo3's env_wrapper: "module.Class", {"module.Class": {kwargs}} or None


def _chain(env: gym.Env, wrappers: list[Callable[[gym.Env], gym.Env]]) -> gym.Env:
    for w in wrappers:
        env = w(env)
    return env


def _wrapper_entry(spec: Any, where: str = "") -> tuple[Any, Any]:
    """One `env_wrapper` entry -> (its "module.Class" path, its keywords as given)."""
    if isinstance(spec, str):
        return spec, {}
    if isinstance(spec, Mapping) and len(spec) == 1:
        return next(iter(spec.items()))
    raise ValueError(f"{where}env_wrapper must be 'module.Class' or {{'module.Class': {{kwargs}}}}, got {spec!r}")


def wrapper_from_spec(spec: WrapperSpec) -> Callable[[gym.Env], gym.Env] | None:
    """rl-zoo3's `env_wrapper` entry (one, or a list applied in order) -> a picklable
    callable that wraps an env (None: none)."""
    if spec is None:
        return None
    if isinstance(spec, list):
        return functools.partial(_chain, wrappers=[w for w in map(wrapper_from_spec, spec) if w is not None])
    path, kwargs = _wrapper_entry(spec)
    kwargs = dict(kwargs or {})
    module, _, name = str(path).rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ValueError(f"env_wrapper {path!r} cannot be imported: {exc}") from exc
    return functools.partial(cls, **kwargs)


# Where a wrapper named by a file someone sent (a policy's metadata) may come from: importing
# a module runs it, and calling anything but a wrapper class could run anything.
TRUSTED_WRAPPER_MODULES = ("agents.wrappers", "gymnasium.wrappers")


def check_wrapper_spec(spec: WrapperSpec, where: str) -> None:
    """Refuse an `env_wrapper` from a loaded file (`where`) unless each entry is a
    `gymnasium.Wrapper` subclass defined in `TRUSTED_WRAPPER_MODULES` (or a submodule)
    with plain keyword values; nothing is imported that is not already one of those."""
    import sys

    def plain(v: Any) -> bool:
        if isinstance(v, (str, int, float, bool, type(None))):
            return True
        if isinstance(v, (list, tuple)):
            return all(plain(x) for x in v)
        return isinstance(v, Mapping) and all(isinstance(k, str) and plain(x) for k, x in v.items())

    if spec is None:
        return
    for m in TRUSTED_WRAPPER_MODULES:
        importlib.import_module(m)
    for one in spec if isinstance(spec, list) else [spec]:
        path, kwargs = _wrapper_entry(one, f"{where}: ")
        module, _, name = str(path).rpartition(".")
        ok_module = any(module == m or module.startswith(m + ".") for m in TRUSTED_WRAPPER_MODULES)
        cls = getattr(sys.modules.get(module), name, None) if ok_module else None
        home = getattr(cls, "__module__", "") or ""
        if not (isinstance(cls, type) and gym.Wrapper in cls.__mro__
                and any(home == m or home.startswith(m + ".") for m in TRUSTED_WRAPPER_MODULES)
                and (kwargs is None or (isinstance(kwargs, Mapping) and plain(kwargs)))):
            raise ValueError(f"{where}: its env_wrapper names {path!r}, which is not a gymnasium.Wrapper of "
                             f"{' or '.join(TRUSTED_WRAPPER_MODULES)} with plain keywords; a wrapper of your own "
                             "loads only with load_agent(..., trust_code=True) (eval-agent --trust-code), "
                             "since applying it imports and calls what the file names")


def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None, env_wrapper: WrapperSpec = None) -> gym.Env:
    """`gym.make(env_id, **env_kwargs)`, wrapped as the agent was trained."""
    env = gym.make(env_id, **dict(env_kwargs or {}))
    wrap = wrapper_from_spec(env_wrapper)
    return wrap(env) if wrap is not None else env


class Policy(Protocol):
    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]: ...


def run_episodes(
    policy: Policy,
    env_id: str = "SoftFingerReach-v0",
    env_kwargs: Mapping[str, Any] | None = None,
    seeds: Iterable[int] = range(BENCHMARK_SEEDS_FROM, BENCHMARK_SEEDS_FROM + 10),
    deterministic: bool = True,
    record_paths: bool = False,
    env: gym.Env | None = None,
    env_wrapper: WrapperSpec = None,
) -> list[dict[str, Any]]:
    """One episode per seed; per episode: `is_success`, final `marker_error_mm`,
    `tip_error_mm`, `shape_error_mm`, the RMS and mean tip error over the episode, the
    mean perception error (perceived observations) and, with `record_paths`, the true
    and target tip paths (T, 3) in mm. Pass `env` to reuse an open environment (it is
    then neither made nor closed here); `env_wrapper` (rl-zoo3's format) wraps the one
    made here as the policy was trained."""
    own = env is None
    if env is None:
        env = make_env(env_id, env_kwargs, env_wrapper)
    records = []
    try:
        for seed in seeds:
            obs, info = env.reset(seed=int(seed))
            state, start = None, np.ones((1,), bool)
            tip, perception, tips_true, tips_target = [], [], [], []
            done = False
            while not done:
                action, state = policy.predict(obs, state=state, episode_start=start, deterministic=deterministic)
                start = np.zeros((1,), bool)
                action = np.asarray(action, np.float32).reshape(env.action_space.shape)
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
                tip.append(info["tip_error_mm"])
                if "perception_error_mm" in info:
                    perception.append(info["perception_error_mm"])
                if record_paths:
                    tips_true.append(info["markers_true_mm"][-1].copy())
                    tips_target.append(info["target_markers_mm"][-1].copy())
            tip_arr = np.asarray(tip)
            rec: dict[str, Any] = {
                "seed": int(seed),
                "is_success": bool(info["is_success"]),
                "marker_error_mm": float(info["marker_error_mm"]),
                "tip_error_mm": float(info["tip_error_mm"]),
                "shape_error_mm": float(info["shape_error_mm"]),
                "tip_rms_mm": float(np.sqrt(np.mean(tip_arr**2))),
                "tip_mean_mm": float(tip_arr.mean()),
                "steps": len(tip),
                "physics_diverged": bool(info.get("physics_diverged", False)),
            }
            if perception:
                rec["perception_error_mm"] = float(np.mean(perception))
            if record_paths:
                rec["tip_path_mm"] = np.asarray(tips_true)
                rec["target_tip_path_mm"] = np.asarray(tips_target)
            records.append(rec)
    finally:
        if own:
            env.close()
    return records


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate and error statistics over episodes (JSON-able)."""
    if not records:
        raise ValueError("no episodes to summarize")

    def col(key: str) -> np.ndarray:
        return np.asarray([r[key] for r in records if key in r], float)

    m = col("marker_error_mm")
    out: dict[str, Any] = {
        "episodes": len(records),
        "success_rate": float(np.mean([r["is_success"] for r in records])),
        "marker_error_mean_mm": float(m.mean()),
        "marker_error_median_mm": float(np.median(m)),
        "marker_error_p95_mm": float(np.percentile(m, 95)),
        "tip_error_mean_mm": float(col("tip_error_mm").mean()),
        "shape_error_mean_mm": float(col("shape_error_mm").mean()),
        "tip_rms_mm": float(np.sqrt(np.mean(col("tip_rms_mm") ** 2))),
        "diverged": int(sum(r["physics_diverged"] for r in records)),
    }
    p = col("perception_error_mm")
    if len(p):
        out["perception_error_mean_mm"] = float(p.mean())
    return out


def held_out_seeds(n: int, start: int = BENCHMARK_SEEDS_FROM) -> range:
    if n < 1:
        raise ValueError(f"the number of episodes must be >= 1, got {n!r}")
    return range(start, start + n)


def plot_final_errors(records: list[dict[str, Any]], path: Any, title: str, threshold_mm: float = 2.0) -> Any:
    """Histogram of the episodes' final marker errors (log scale) with the success threshold: PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from perception.files import save_figure

    m = np.asarray([r["marker_error_mm"] for r in records], float)
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    lo = max(1e-3, float(np.nanmin(m)) / 1.5) if np.isfinite(m).any() else 1e-3
    hi = max(threshold_mm * 2, float(np.nanmax(m)) * 1.5) if np.isfinite(m).any() else 10.0
    ax.hist(m[np.isfinite(m)], bins=np.geomspace(lo, hi, 30), color="#3b7dd8")
    ax.axvline(threshold_mm, color="#e07000", lw=2, label=f"success: <= {threshold_mm:g} mm")
    ax.set_xscale("log")
    ax.set_xlabel("final mean marker error (mm)")
    ax.set_ylabel("episodes")
    ax.set_title(f"{title}: {np.mean([r['is_success'] for r in records]):.0%} success of {len(m)}", fontsize=10)
    ax.legend(frameon=False)
    return save_figure(fig, path, dpi=100)
